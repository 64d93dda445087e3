import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from anc_core import paths, pathsets, plant
from anc_core.plant import FrameError, Plant, StreamingFIR


def _split(n, cuts):
    edges = sorted({0, n, *[c % n for c in cuts]})
    return list(zip(edges[:-1], edges[1:], strict=True))


@settings(max_examples=25, deadline=None)
@given(cuts=st.lists(st.integers(0, 10_000), max_size=12), seed=st.integers(0, 1000))
def test_plant_framewise_equals_whole_signal_exactly(room, cuts, seed):
    rng = np.random.default_rng(seed)
    n = 3000
    x = rng.standard_normal((1, n))
    u = rng.standard_normal((2, n))
    whole = Plant(room)
    d_all = whole.disturbance(x)
    e_all = whole.error(u, d_all)
    framed = Plant(room)
    d_parts, e_parts = [], []
    for a, b in _split(n, cuts + [5000]):  # includes a frame longer than the buffer
        d = framed.disturbance(x[:, a:b])
        d_parts.append(d)
        e_parts.append(framed.error(u[:, a:b], d))
    np.testing.assert_array_equal(np.hstack(d_parts), d_all)
    np.testing.assert_array_equal(np.hstack(e_parts), e_all)


def test_fir_agrees_with_scipy(room):
    rng = np.random.default_rng(3)
    u = rng.standard_normal((2, 4000))
    y = StreamingFIR(room.secondary)(u)
    for k in range(2):
        ref = sum(signal.lfilter(room.secondary[k, l], [1.0], u[l]) for l in range(2))
        np.testing.assert_allclose(y[k], ref, atol=1e-12)


def test_background_noise_level(room):
    sig = plant.make_signals(room, 'white', 40_000, seed=1, eta_db=-40.0)
    ratio_db = 10 * np.log10(np.mean(sig.eta ** 2, axis=1) / np.mean(sig.d ** 2, axis=1))
    np.testing.assert_allclose(ratio_db, -40.0, atol=0.2)
    none = plant.make_signals(room, 'white', 1000, seed=1, eta_db=-np.inf)
    assert not np.any(none.eta)


def test_signals_deterministic_per_seed(room):
    a = plant.make_signals(room, 'car', 2000, seed=5)
    b = plant.make_signals(room, 'car', 2000, seed=5)
    c = plant.make_signals(room, 'car', 2000, seed=6)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.eta, b.eta)
    assert not np.allclose(a.x, c.x)


@pytest.mark.parametrize('frame, message', [
    (np.zeros((3, 8)), r'shape \(2, N>=1\)'),
    (np.zeros((2, 0)), r'shape \(2, N>=1\)'),
    (np.full((2, 4), np.nan), 'NaN or Inf'),
    (np.array([[1.0, np.inf], [0.0, 0.0]]), 'NaN or Inf'),
])
def test_bad_drive_frames_rejected(room, frame, message):
    p = Plant(room)
    d = p.disturbance(np.zeros((1, frame.shape[1] or 1)))
    with pytest.raises(FrameError, match=message):
        p.error(frame, d)


def test_signal_stream_blocks_join_without_a_break(room):
    from anc_core import noise
    st = plant.SignalStream(room, 'white', seed=3, block=1000)
    frames = [st.frame(b, 48) for b in range(0, 4800, 48)]  # frames straddle the blocks
    x, d, eta = (np.hstack([f[i] for f in frames]) for i in range(3))
    rng = np.random.default_rng(3)
    xs = []
    for _ in range(5):
        xs.append(noise.make('white', 1000, room.fs, rng))
        rng.standard_normal((2, 1000))
    ref = np.hstack(xs)[:, :4800]
    np.testing.assert_array_equal(x, ref)
    np.testing.assert_array_equal(d, StreamingFIR(room.primary)(ref))
    ratio = 10 * np.log10(np.mean(eta ** 2, axis=1) / np.mean(d ** 2, axis=1))
    np.testing.assert_allclose(ratio, -40, atol=1.0)


def test_path_switch_at_the_stated_sample(room):
    moved = pathsets.builtin('room-moved')
    sig = plant.make_signals(room, 'white', 4000, seed=1, switch=(moved, 2500))
    np.testing.assert_array_equal(sig.d[:, :2500], StreamingFIR(room.primary)(sig.x)[:, :2500])
    np.testing.assert_array_equal(sig.d[:, 2500:], StreamingFIR(moved.primary)(sig.x)[:, 2500:])
    with pytest.raises(ValueError, match='secondary paths differ'):
        other = paths.PathSet(moved.primary, moved.secondary * 2, moved.fs)
        plant.make_signals(room, 'white', 100, 0, switch=(other, 50))
    assert plant.parse_scenario('switch:room-moved@1.25', 2000)[1] == 2500
    with pytest.raises(ValueError, match="expected ''"):
        plant.parse_scenario('teleport', 2000)


@pytest.mark.parametrize('kind', ['white', 'car'])
def test_long_sessions_are_the_stream_and_short_ones_one_block(room, kind, monkeypatch):
    monkeypatch.setattr(plant, 'BLOCK_S', 0.5)  # 1000 samples at 2 kHz
    moved = pathsets.builtin('room-moved')
    short = plant.make_signals(room, kind, 1000, seed=4, switch=(moved, 600))
    one = plant.SignalStream(room, kind, 4, switch=(moved, 600), block=1000).frame(0, 1000)
    for a, b in zip((short.x, short.d, short.eta), one, strict=True):
        np.testing.assert_array_equal(a, b)
    long = plant.make_signals(room, kind, 3500, seed=4, switch=(moved, 2100))
    st = plant.SignalStream(room, kind, 4, switch=(moved, 2100))
    framed = [st.frame(a, 50) for a in range(0, 3500, 50)]
    for i, a in enumerate((long.x, long.d, long.eta)):
        np.testing.assert_array_equal(a, np.hstack([f[i] for f in framed]))
    # each block is at unit variance; the path change lands at its sample in block 3
    np.testing.assert_allclose(long.x[:, 1000:2000].std(), 1.0, rtol=1e-9)
    np.testing.assert_array_equal(long.d[:, 2100:3000],
                                  StreamingFIR(moved.primary)(long.x)[:, 2100:3000])


@pytest.mark.parametrize('kind', ['white', 'car'])
def test_a_prefetching_stream_gives_the_same_samples_drawn_off_the_callers_thread(room, kind):
    """Prefetch moves the block draws (30-50 ms each on `room`) into a worker thread: a
    wall-clock caller never draws at a block edge, and the samples are the same."""
    import threading
    moved = pathsets.builtin('room-moved')
    plain = plant.SignalStream(room, kind, 4, switch=(moved, 2100), block=1000)
    ahead = plant.SignalStream(room, kind, 4, switch=(moved, 2100), block=1000,
                               prefetch=True, total=4000)
    for a in range(0, 4000, 50):
        for p, q in zip(plain.frame(a, 50), ahead.frame(a, 50), strict=True):
            np.testing.assert_array_equal(p, q)
    me = threading.current_thread().name
    assert list(plain.drawn_by) == [me] * 4
    assert list(ahead.drawn_by)[0] == me  # the first block, at start-up
    assert all(t != me for t in list(ahead.drawn_by)[1:]) and len(ahead.drawn_by) == 4
    ahead.close()


@pytest.mark.parametrize('frame', [1, 32])
def test_secondary_switch_in_the_engine(room, frame):
    """A switch to the same S changes nothing (fused and frame loop alike); a switch to
    another S acts from its sample on, in both paths of the engine."""
    from anc_core import engine
    from anc_core.controllers import ControllerConfig
    sig = plant.make_signals(room, 'white', 4000, seed=2)
    cfg = ControllerConfig(L=32)
    ref = engine.run(room, 'c_fxlms', sig, cfg, frame_size=frame)
    same = engine.run(room, 'c_fxlms', sig, cfg, frame_size=frame,
                      secondary_switch=(room.secondary, 1920))
    np.testing.assert_array_equal(ref.e, same.e)
    S2 = room.secondary * 0.5
    runs = [engine.run(room, 'c_fxlms', sig, cfg, frame_size=frame, fused=f,
                       secondary_switch=(S2, 1920)) for f in (True, False)]
    np.testing.assert_array_equal(runs[0].e, runs[1].e)
    np.testing.assert_array_equal(runs[0].e[:, :1920], ref.e[:, :1920])
    assert not np.array_equal(runs[0].e[:, 1920:], ref.e[:, 1920:])
