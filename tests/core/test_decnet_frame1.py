"""DecNet at frame size 1: the compiled per-sample kernel against the plain numpy loop
(``reference.decnet_numpy``) and against the batched (BLAS) path, to float32 rounding."""

import numpy as np
import pytest

from anc_core import kernels, reference
from anc_core.decnet.infer import BATCH_MIN, DecNetInference


def random_net(K=2, D=16, H=32, scale=0.7, seed=0):
    """A DecNet of random weights, large enough that the hidden units span tanh's range
    (saturated ones included)."""
    rng = np.random.default_rng(seed)
    tensors = {'W1': rng.standard_normal((K, K, H, D)) / np.sqrt(D) * 3,
               'b1': rng.standard_normal((K, K, H)),
               'W2': rng.standard_normal((K, K, H)) / np.sqrt(H),
               'b2': 0.1 * rng.standard_normal((K, K))}
    return DecNetInference(tensors, {'K': K, 'D': D, 'H': H, 'tau': 4, 'scale': scale})


def frames(net, y, frame):
    net.reset()
    return np.hstack([net(y[:, i:i + frame]) for i in range(0, y.shape[1], frame)])


def close(a, b, rel=2e-6):
    """Equal to float32 rounding: relative to the output's range."""
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * np.max(np.abs(b)))


SHAPES = [(2, 16, 32), (2, 13, 37), (2, 32, 512), (3, 9, 24), (1, 5, 8)]


@pytest.mark.parametrize('K,D,H', SHAPES)
def test_numpy_reference_equals_decnet_inference(K, D, H):
    net = random_net(K, D, H)
    y = net.scale * np.random.default_rng(1).standard_normal((K, 240))
    ref = reference.decnet_numpy(net.A, net.c, net.B, net.b_out, net.scale, y)
    net.reset()
    close(net(y), ref)  # the batched path
    close(frames(net, y, 1), ref)  # the per-sample kernel


@pytest.mark.parametrize('K,D,H', SHAPES)
def test_per_sample_path_equals_batched_path(K, D, H):
    net = random_net(K, D, H, seed=2)
    y = net.scale * np.random.default_rng(3).standard_normal((K, 300))
    net.reset()
    batched = net(y)
    for f in (1, 3, BATCH_MIN - 1):
        close(frames(net, y, f), batched)
    for f in (BATCH_MIN, 64):  # batched frames among themselves
        close(frames(net, y, f), batched)


def test_per_sample_path_is_framing_independent_and_keeps_history():
    # Any frame below BATCH_MIN runs the same per-sample arithmetic: bit for bit, also
    # across a history-buffer wrap (frames of up to 1024 samples share one buffer).
    net = random_net(seed=4)
    y = net.scale * np.random.default_rng(5).standard_normal((2, 2600))
    a = frames(net, y, 1)
    for f in (2, 5, BATCH_MIN - 1):
        np.testing.assert_array_equal(frames(net, y, f), a)
    st_net = random_net(seed=4)
    st_net.reset()
    first = np.hstack([st_net(y[:, i:i + 1]) for i in range(1300)])
    st = st_net.state()
    other = random_net(seed=4)
    other.load_state(st)
    rest = np.hstack([other(y[:, i:i + 3]) for i in range(1300, 2600, 3)])
    np.testing.assert_array_equal(np.hstack([first, rest]), a)


def test_scale_and_level():
    net = random_net(scale=0.05)
    y = 0.05 * np.random.default_rng(6).standard_normal((2, 200))
    net.set_level(2.0)
    ref = reference.decnet_numpy(net.A, net.c, net.B, net.b_out, net.scale, y)
    close(frames(net, y, 1), ref)


def test_tanh32_is_tanh_to_float32_rounding():
    x = np.linspace(-12, 12, 240_001).astype(np.float32)
    t = np.array([kernels.tanh32(v) for v in x[::97]], dtype=np.float64)
    exact = np.tanh(x[::97].astype(np.float64))
    assert np.max(np.abs(t - exact)) < 5e-7
    small = x[np.abs(x) < 0.1][::97]
    ts = np.array([kernels.tanh32(v) for v in small], dtype=np.float64)
    nz = small != 0
    assert np.max(np.abs(ts[nz] / np.tanh(small[nz].astype(np.float64)) - 1)) < 1e-6
    assert kernels.tanh32(np.float32(0.0)) == 0.0
    assert kernels.tanh32(np.float32(50.0)) == pytest.approx(1.0, abs=5e-7)
