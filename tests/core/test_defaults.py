"""Defaults that work on any path set: the default step is normalized, DecNet and Deep MANC
follow the reference level, the output limit scales with the drive the set needs, and
models are trained on first use for any set (not only the built-ins)."""

import numpy as np
import pytest

from anc_core import checkpoint, controllers, engine, metrics, pathsets, plant, structure
from anc_core.controllers import ControllerConfig
from anc_core.decnet import train
from anc_core.paths import PathSet

ADAPTIVE = ['dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'decnet_lms']
SMALL = train.TrainConfig(epochs=3, steps_per_epoch=5, batch=4, T=128, seed=3)
SCALES = [('S', 1e-3), ('S', 1e3), ('P', 1e-3), ('P', 1e3), ('x', 1e-3), ('x', 1e3),
          ('S and x', 1e-3)]


def _scaled(ps, sig, what, c):
    """The set and signals with the secondary paths, the primary paths or the reference
    (and so d and eta) multiplied by c."""
    S = ps.secondary * c if 'S' in what else ps.secondary
    P = ps.primary * c if what == 'P' else ps.primary
    g = c if what in ('P', 'x', 'S and x') else 1.0
    return (PathSet(P, S, ps.fs, dict(ps.meta, name=f'{ps.name}-{what}-{c:g}')),
            plant.Signals(sig.x * (c if 'x' in what else 1.0), sig.d * g, sig.eta * g))


def _nr(ps, alg, sig):
    kw = {}
    if alg == 'decnet_lms':  # a small DecNet trained for this very set (its own SHA-256)
        kw['model_dir'] = str(train.ensure(ps, train.default_config(ps, D=16, H=32), SMALL,
                                           progress=False))
    res = engine.run(ps, alg, sig, ControllerConfig(**kw))
    assert res.normalized
    return float(np.mean(metrics.nr_db(res.d, res.e)))


@pytest.mark.parametrize('alg', ADAPTIVE)
def test_default_nr_does_not_depend_on_gains_or_reference_level(room, alg):
    sig = plant.make_signals(room, 'white', 40_000, seed=5)
    ref = _nr(room, alg, sig)
    assert ref > 10  # the default converges on the unscaled set
    for what, c in SCALES:
        ps, s = _scaled(room, sig, what, c)
        assert _nr(ps, alg, s) == pytest.approx(ref, abs=0.5), (what, c)


def test_absolute_step_is_still_honoured(room):
    sig = plant.make_signals(room, 'white', 4000, seed=1)
    res = engine.run(room, 'c_fxlms', sig, ControllerConfig(mu=1e-3))
    assert res.mu == 1e-3 and not res.normalized
    # ... and it does depend on the gains (that is what an absolute step means)
    ps, s = _scaled(room, sig, 'S', 1e-2)
    weak = engine.run(ps, 'c_fxlms', s, ControllerConfig(mu=1e-3))
    assert np.mean(metrics.nr_db(weak.d, weak.e)) < 1.0
    res = engine.run(room, 'c_fxlms', sig, ControllerConfig(mu=0.3, normalized=True))
    assert res.normalized and res.mu == 0.3


@pytest.mark.parametrize('alg, old_mu', [('dc_fxlms', 2e-3), ('c_fxlms', 2e-3),
                                         ('inverse_fxlms', 2.5e-4)])
def test_new_defaults_on_the_room_as_good_as_the_old_absolute_steps(room, alg, old_mu):
    sig = plant.make_signals(room, 'white', 40_000, seed=2)
    new = engine.run(room, alg, sig, ControllerConfig())
    old = engine.run(room, alg, sig, ControllerConfig(mu=old_mu))
    assert np.mean(metrics.nr_db(new.d, new.e)) >= np.mean(metrics.nr_db(old.d, old.e)) - 1.0


def test_normalized_step_survives_a_silent_reference(room):
    # The reference nearly stops for 30 s while the error microphones still hear noise,
    # then comes back: the regularization, relative to the regressors' long-term power,
    # keeps the weights from growing on the silence (which would burst on the return).
    n1, n2, n3 = 16_000, 60_000, 16_000
    sig = plant.make_signals(room, 'white', n1 + n2 + n3, seed=4)
    x = sig.x.copy()
    x[:, n1:n1 + n2] *= 1e-6
    d = sig.d.copy()
    d[:, n1:n1 + n2] *= 1e-6
    eta = sig.eta.copy()
    eta[:, n1:n1 + n2] = 0.05 * np.random.default_rng(0).standard_normal((2, n2))
    res = engine.run(room, 'c_fxlms', plant.Signals(x, d, eta), ControllerConfig())
    assert np.all(np.isfinite(res.e))
    before = np.max(np.abs(res.u[:, n1 - 4000:n1]))
    assert np.max(np.abs(res.u[:, n1 + n2:])) < 3 * before
    tail = slice(n1 + n2 + n3 // 2, None)
    assert np.mean(metrics.nr_db(res.d[:, tail], res.e[:, tail])) > 15


def test_output_limit_scales_with_the_drive_the_set_needs(room):
    lim = controllers.default_output_limit(room)
    assert lim == pytest.approx(10.0, rel=0.05)  # room with a unit-variance reference
    for what, c in SCALES:
        ps, _ = _scaled(room, plant.make_signals(room, 'white', 10, 0), what, c)
        g = (c if 'x' in what else 1.0) * (c if what == 'P' else 1.0) / (
            c if 'S' in what else 1.0)
        assert controllers.default_output_limit(
            ps, c if 'x' in what else None) == pytest.approx(lim * g, rel=1e-9)
    # a converged controller's drive stays far below the limit, at any gain
    for what, c in [('-', 1.0), ('S', 1e-3), ('x', 1e3)]:
        sig = plant.make_signals(room, 'white', 12_000, seed=6)
        ps, s = _scaled(room, sig, what, c) if what != '-' else (room, sig)
        res = engine.run(ps, 'c_fxlms', s, ControllerConfig())
        level = np.sqrt(np.mean(s.x ** 2))
        assert np.max(np.abs(res.u)) < 0.2 * controllers.default_output_limit(ps, level)


def test_decnet_trains_on_first_use_for_a_file_set(tmp_path, capsys):
    # A set no one has trained for: room-far with its speakers 6 dB weaker, from a file.
    base = pathsets.builtin('room-far')
    f = PathSet(base.primary, 0.5 * base.secondary, base.fs,
                dict(base.meta, name='seat3')).save(tmp_path / 'seat3.npz')
    ps = pathsets.resolve(str(f))
    ctrl = controllers.make('decnet_lms', ControllerConfig(), ps)
    out = capsys.readouterr().out
    assert "training DecNet for path set 'seat3'" in out
    meta = checkpoint.load_raw(ctrl.model_dir)[1]
    assert meta['paths_sha256'] == ps.digest()
    assert ps.digest()[:12] in ctrl.model_dir
    # the equalizing decoupler at the delay of its highest structure bound on this set
    choice = structure.target_tau(ps, 'equalize')
    assert (ctrl.target, ctrl.tau) == ('equalize', choice['tau'])
    again = controllers.make('decnet_lms', ControllerConfig(), pathsets.resolve(str(f)))
    assert again.model_dir == ctrl.model_dir
    assert 'training' not in capsys.readouterr().out  # cached by the set's SHA-256
    sig = plant.make_signals(ps, 'white', 30_000, seed=0)
    res = engine.run(ps, 'decnet_lms', sig, ControllerConfig(), controller=again)
    assert np.mean(metrics.nr_db(res.d, res.e)) > 10


@pytest.mark.parametrize('alg', ['dc_fxlms', 'c_fxlms'])
@pytest.mark.parametrize('D', [16, 32])
def test_default_steps_hold_when_the_loop_adds_latency(room, alg, D):
    """A frame of latency (D samples more on every secondary path, in the plant and in its
    model): the default step shrinks with the delay, so car noise still converges, to
    within 3 dB of the Wiener bound of that delayed plant, frame by frame as in the graph."""
    S = np.concatenate([np.zeros(room.secondary.shape[:2] + (D,)), room.secondary], axis=2)
    late = PathSet(room.primary, S, room.fs, dict(room.meta, name=f'room-late-{D}'))
    sig = plant.make_signals(late, 'car', 30 * room.fs, seed=0)
    res = engine.run(late, alg, sig, ControllerConfig(), frame_size=32)
    nr = metrics.nr_db(res.d, res.e)
    bound = metrics.nr_db(*(lambda r: (r.d, r.e))(engine.run(late, 'wiener', sig)))
    assert np.all(np.isfinite(nr)) and np.all(nr > 0), nr
    assert np.all(nr > bound - 3.0), (nr, bound)
