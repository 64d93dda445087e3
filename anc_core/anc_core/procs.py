"""Child processes: a child that dies with its parent, and model training in a process of
its own.

A controller that must train a model on first use (DecNet, Deep MANC) trains it in a
spawned process (:func:`prepare_in_subprocess`): the training loop and torch never share
the serving process's interpreter, so a session goes on at its speed while the model
trains, and the serving process never loads torch (its memory stays that of inference).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import signal
import sys

from .controllers import REGISTRY, ControllerConfig, ControllerError
from .paths import PathSet


def exit_with_parent(sig: int = signal.SIGTERM):
    """Ask the kernel to send ``sig`` to this process when its parent (a launcher) dies,
    however it dies (Linux PR_SET_PDEATHSIG); exit at once if it is already gone."""
    if not sys.platform.startswith('linux'):
        return
    import ctypes

    parent = os.getppid()
    try:
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, int(sig), 0, 0, 0)  # 1 = PDEATHSIG
    except OSError:
        return
    if os.getppid() != parent:
        os.kill(os.getpid(), sig)


def _trainer_init():
    exit_with_parent()
    # one thread: the other core stays with the session that goes on meanwhile
    os.environ['OPENBLAS_NUM_THREADS'] = '1'
    import torch

    torch.set_num_threads(1)


def _prepare(algorithm: str, cfg: ControllerConfig, ps: PathSet) -> None:
    REGISTRY[algorithm].prepare(cfg, ps)


def prepare_in_subprocess(algorithm: str, cfg: ControllerConfig, ps: PathSet) -> None:
    """Train and cache the model that ``algorithm`` needs on ``ps``, in a spawned process
    (one torch thread) that dies with the caller; returns when the model is in the cache.
    Errors of the training come back as they were raised there."""
    if algorithm not in REGISTRY:
        raise ControllerError(f'unknown algorithm {algorithm!r}')
    ctx = multiprocessing.get_context('spawn')
    try:
        with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx,
                                                    initializer=_trainer_init) as pool:
            pool.submit(_prepare, algorithm, cfg, ps).result()
    except concurrent.futures.process.BrokenProcessPool as exc:
        raise ControllerError(f'the process training the model for {algorithm} died '
                              f'({exc})') from None
