"""Child processes: a child that dies with its parent, and model training in a process of
its own.

A controller that must train a model on first use (DecNet, Deep MANC) trains it in a
spawned process (:func:`prepare_in_subprocess`): the training loop and torch never share
the serving process's interpreter, so a session goes on at its speed while the model
trains, and the serving process never loads torch (its memory stays that of inference).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading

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


def _train(conn, algorithm: str, cfg: ControllerConfig, ps: PathSet, loudspeaker=None,
           reference_rms=None) -> None:
    """The training process: one thread at a lower priority (the session goes on meanwhile,
    and its frames come first); sends back None, or the exception it raised."""
    # SIGTERM (stop_training, or the parent's death) exits through Python, so that what
    # the child holds (its semaphores, a half-written cache entry) is cleaned up
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    exit_with_parent()
    os.environ['OPENBLAS_NUM_THREADS'] = '1'
    try:
        os.nice(10)  # below the session's processes: their frames come first
    except OSError:
        pass
    try:
        import torch

        torch.set_num_threads(1)
        REGISTRY[algorithm].prepare(cfg, ps, loudspeaker, reference_rms)
        conn.send(None)
    except Exception as exc:  # noqa: BLE001  (every failure goes back; SystemExit exits)
        try:
            conn.send(exc)
        except Exception:  # noqa: BLE001  (an exception that does not pickle)
            conn.send(ControllerError(f'{type(exc).__name__}: {exc}'))
    finally:
        conn.close()


_LIVE: set = set()  # training processes in flight
_LOCK = threading.Lock()


def prepare_in_subprocess(algorithm: str, cfg: ControllerConfig, ps: PathSet,
                          loudspeaker=None, reference_rms=None) -> None:
    """Train and cache the model that ``algorithm`` needs on ``ps`` (through the known
    ``loudspeaker`` curve at ``reference_rms``, see ``Controller.prepare``), in a spawned process
    (one torch thread) that dies with the caller; returns when the model is in the cache.
    An error of the training is raised here as it was raised there; a training stopped by
    :func:`stop_training` (or killed) raises ControllerError."""
    if algorithm not in REGISTRY:
        raise ControllerError(f'unknown algorithm {algorithm!r}')
    ctx = multiprocessing.get_context('spawn')
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_train, args=(child, algorithm, cfg, ps, loudspeaker,
                                            reference_rms), daemon=True,
                       name=f'anc-train-{algorithm}')
    with _LOCK:
        proc.start()
        _LIVE.add(proc)
    child.close()
    try:
        try:
            result = parent.recv()  # EOFError when the process ends without an answer
        except EOFError:
            proc.join()
            raise ControllerError(f'the process training the model for {algorithm} ended '
                                  f'without an answer (exit code {proc.exitcode})') from None
        proc.join()
        if result is not None:
            raise result
    finally:
        parent.close()
        with _LOCK:
            _LIVE.discard(proc)


def stop_training(grace_s: float = 2.0) -> int:
    """End every training process in flight (a node shutting down): SIGTERM, and SIGKILL
    for one still there after ``grace_s``. Returns how many there were."""
    with _LOCK:
        live = list(_LIVE)
    for proc in live:
        proc.terminate()
    for proc in live:
        proc.join(grace_s)
        if proc.exitcode is None:
            proc.kill()
            proc.join(grace_s)
    return len(live)
