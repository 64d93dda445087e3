"""Training in a process of its own: errors come back, and a training in flight can be
stopped at once (a node shutting down)."""

import multiprocessing
import threading
import time

import pytest

from anc_core import pathsets, procs
from anc_core.controllers import ControllerConfig, ControllerError


def test_a_training_error_comes_back_and_a_training_stops_at_once(tmp_path, monkeypatch):
    monkeypatch.setenv('ANC_CACHE_DIR', str(tmp_path / 'empty'))
    room = pathsets.builtin('room')
    with pytest.raises(ControllerError, match='unknown algorithm'):
        procs.prepare_in_subprocess('nope', ControllerConfig(), room)
    # an error raised in the child comes back as it was: a cache under a regular file
    (tmp_path / 'a-file').write_text('')
    monkeypatch.setenv('ANC_CACHE_DIR', str(tmp_path / 'a-file' / 'cache'))
    with pytest.raises(OSError):
        procs.prepare_in_subprocess('decnet_lms', ControllerConfig(), room)
    monkeypatch.setenv('ANC_CACHE_DIR', str(tmp_path / 'empty'))
    out = {}

    def train():
        try:
            procs.prepare_in_subprocess('decnet_lms', ControllerConfig(), room)
            out['result'] = 'trained'
        except ControllerError as exc:
            out['result'] = str(exc)
        out['end'] = time.monotonic()

    th = threading.Thread(target=train)
    th.start()
    t_end = time.monotonic() + 60
    while not multiprocessing.active_children() and time.monotonic() < t_end:
        time.sleep(0.05)
    assert multiprocessing.active_children(), 'the training process did not start'
    time.sleep(2.0)  # training (DecNet takes 15-30 s here)
    assert procs.stop_training() == 1
    th.join(30)
    assert not th.is_alive() and 'ended' in out['result'], out  # SIGTERM, or SIGKILL
    assert not multiprocessing.active_children()  # the training process is gone
