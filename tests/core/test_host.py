"""anc_core.host: what the controller node decides around its runtime (the parameters'
meaning, the session's model, builds and swaps), without DDS."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from anc_bringup import graphparams
from anc_core import host
from anc_core.controllers import ControllerError
from anc_core.session import SessionConfig


def params(**kw) -> dict:
    return {**{k: v[0] for k, v in graphparams.CONTROLLER.items()}, **kw}


def session(ps, **kw) -> SessionConfig:
    return SessionConfig.for_paths(ps, 32, source='s', reference_rms=[1.0], **kw)


def test_bad_values_are_refused_with_what_is_valid(tmp_path):
    with pytest.raises(ControllerError, match="did you mean 'c_fxlms'.*valid ones are"):
        host.ControllerHost(params(algorithm='c_fxlsm'))
    with pytest.raises(ControllerError, match='offline oracle'):
        host.ControllerHost(params(algorithm='wiener'))
    with pytest.raises(ControllerError, match='no DecNet or Deep MANC checkpoint'):
        host.ControllerHost(params(model_dir=str(tmp_path)))
    with pytest.raises(ControllerError, match='secondary_model'):
        host.ControllerHost(params(secondary_model=str(tmp_path / 'none.npz')))
    assert host.graph_algorithms() and 'wiener' not in host.graph_algorithms()


def test_a_session_builds_its_controller_and_fixes_its_model_settings(freefield):
    h = host.ControllerHost(params())
    assert h.start(session(freefield)) and h.mode == 'paths' and h.ps is freefield
    assert h.state == 'running' and h.rt is not None
    assert not h.start(session(freefield))  # a repeated announcement changes nothing
    with pytest.raises(ControllerError, match='secondary_model is fixed'):
        h.check(params(secondary_model='identify'))
    h.check(params(mu=0.5, normalized=True))  # a step can change


def test_a_step_change_rebuilds_warm_and_an_algorithm_change_cold(freefield):
    h = host.ControllerHost(params())
    h.start(session(freefield))
    swaps = []
    h.rt.request_swap = lambda ctrl, changed, warm, *a: swaps.append((ctrl.name, changed,
                                                                      warm))
    h.apply({'mu': 0.5, 'normalized': True})
    h.apply({'algorithm': 'dc_fxlms'})
    h.apply({'guard_db': 12.0})  # the guard's level only: no rebuild
    assert swaps == [('c_fxlms', {'mu', 'normalized'}, True),
                     ('dc_fxlms', {'algorithm'}, False)]
    assert h.rt.guard.guard_db == 12.0


def test_an_announced_set_that_differs_here_is_identified_or_refused(freefield):
    moved = dataclasses.replace(freefield, secondary=freefield.secondary * 1.01)
    cfg = dataclasses.replace(session(freefield), paths_sha256=moved.digest())
    h = host.ControllerHost(params())
    log = []
    h.log = type('L', (), {'info': log.append, 'warn': log.append, 'error': log.append})
    assert h.start(cfg) and h.mode == 'identify' and h.ps is None
    assert any('identifies its secondary paths' in t for t in log)
    with pytest.raises(ValueError, match='differs from the simulator'):
        host.ControllerHost(params(secondary_model='paths')).start(cfg)


def test_a_model_file_must_fit_the_session(freefield, room, tmp_path):
    f = room.save(tmp_path / 'room.npz')
    fast = dataclasses.replace(freefield, fs=2 * freefield.fs)
    with pytest.raises(ValueError, match='do not fit the session'):
        host.ControllerHost(params(secondary_model=str(f))).start(session(fast))
    h = host.ControllerHost(params(secondary_model=str(f)))
    assert h.start(session(room)) and h.mode == 'file'
    assert np.array_equal(h.ps.secondary, room.secondary)


def test_an_inline_build_that_must_train_lands_when_its_measured_time_ends(freefield,
                                                                           monkeypatch):
    """The offline engine's host (``HostSetup.inline``): a controller that must train is
    built in the caller's thread, and takes over at the first drive after its measured
    build time has passed in session time, not at once; before the first frame it is due
    at once (the session has not started)."""
    import time as _time

    from anc_core import controllers

    slow = {'on': False}
    cls = controllers.REGISTRY['dc_fxlms']
    monkeypatch.setattr(cls, 'needs_training', classmethod(lambda c, *a, **k: slow['on']))
    h = host.ControllerHost(params(algorithm='dc_fxlms'), setup=host.HostSetup(inline=True))
    h.start(session(freefield))
    assert h.building is None and h.rt.pending is not None  # due at once: frame 0
    h.rt.next_drive = 10  # mid-session
    swaps = []
    h.rt.request_swap = lambda ctrl, *a: swaps.append(ctrl.name)
    make = h.make_from

    def timed(*a, **k):
        _time.sleep(3.5 * h.session.period_s)
        return make(*a, **k)

    monkeypatch.setattr(h, 'make_from', timed)
    slow['on'] = True
    h.apply({'L': 64})
    due = h.building.due
    assert due is not None and due >= 10 + 4 and not swaps
    h.rt.next_drive = due - 1
    h.poll()
    assert not swaps and h.building is not None
    h.rt.next_drive = due
    h.poll()
    assert swaps == ['dc_fxlms'] and h.building is None


def test_an_inactive_host_plays_nothing_not_even_the_identification_noise(freefield):
    """The lifecycle gate: while inactive every drive is exactly zero, the auxiliary noise
    of a self-calibration included (it plays once active); an active one plays it."""
    h = host.ControllerHost(params(secondary_model='identify'))
    h.active = False
    h.start(session(freefield))
    rt, N, rng = h.rt, h.session.N, np.random.default_rng(0)
    drives = []

    def frames(b0, n):
        for b in range(b0, b0 + n):
            rt.reference(b, rng.standard_normal((1, N)), 's')
            for _bb, u in rt.step(0.0):
                drives.append(u)
            rt.error(b, rng.standard_normal((2, N)), 's')
            rt.step(0.0)

    frames(0, 40)  # past the quiet phase: the identification's noise is due
    assert len(drives) == 40 and not np.any(drives)
    h.set_active(True)
    drives.clear()
    frames(40, 10)
    assert np.any(drives)  # the aux noise plays (no model yet: nothing else does)
    h.set_active(False)  # (fades over fade_frames) then silence again
    drives.clear()
    frames(50, h.p.fade_frames + 5)
    assert not np.any(drives[-4:])
