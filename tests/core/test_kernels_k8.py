"""The compiled kernels at K = 8 (issue #22): the DecNet's batched and per-sample kernels
against a plain numpy evaluation and against each other (bit for bit, whatever the
framing and the phase of the per-sample kernel's blocks), and c_fxlms framed against
whole-signal processing on the 8-channel cabin."""

import numpy as np
import pytest

from anc_core import engine, kernels, pathsets, plant, reference
from anc_core.controllers import ControllerConfig
from anc_core.decnet.infer import BATCH_MIN

from . import test_decnet_frame1 as frame1


def random_net(K=8, D=32, H=16, seed=0):
    return frame1.random_net(K, D, H, seed=seed)


def numpy_net(net, y):
    """The network written out in numpy from the checkpoint tensors' meaning (sigmoid
    hidden layer, linear output), float64, no folded halvings: z = W1 . window + b1,
    u_i = sum_j W2[i, j] . sigmoid(z_ij) + b2[i, j]."""
    K, D, H = net.K, net.D, net.H
    W1 = np.transpose(2.0 * net.A[:, ::-1].reshape(K, D, K, H), (2, 0, 3, 1))  # (i, j, h, m)
    b1 = np.transpose(2.0 * net.c.reshape(K, K, H), (1, 0, 2))  # (i, j, h)
    W2 = 2.0 * net.W2.astype(np.float64)  # (i, j, h)
    b2sum = net.b_out.astype(np.float64) - 0.5 * W2.sum(axis=(1, 2))  # sum_j b2[i, j]
    s = y / net.scale
    hist = np.hstack([np.zeros((K, D - 1)), s])
    u = np.empty(y.shape)
    for n in range(y.shape[1]):
        win = hist[:, n + D - 1 - np.arange(D)]  # (j, m): y_j(n - m)
        z = np.einsum('ijhm,jm->ijh', W1, win) + b1
        u[:, n] = (np.einsum('ijh,ijh->i', W2, 1.0 / (1.0 + np.exp(-z))) + b2sum)
    return net.scale * u


def frames(net, y, frame):
    net.reset()
    return np.hstack([net(y[:, i:i + frame]) for i in range(0, y.shape[1], frame)])


def close(a, b, rel=2e-6):
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * np.max(np.abs(b)))


# the production shape's D with a small H; an odd D and H (tiles and row groups with
# remainders, D not a multiple of 8); D = 8 (one pass over the rows); H above the kernels'
# tile of hidden units
SHAPES = [(8, 32, 16), (8, 13, 37), (8, 8, 24), (4, 32, 2 * kernels._QT + 24)]


@pytest.mark.parametrize('K,D,H', SHAPES)
def test_kernels_equal_numpy_network(K, D, H):
    net = random_net(K, D, H)
    y = net.scale * np.random.default_rng(1).standard_normal((K, 70))
    ref = numpy_net(net, y)
    close(frames(net, y, 1), ref)
    close(frames(net, y, 70), ref)
    close(reference.decnet_numpy(net.A, net.c, net.B, net.b_out, net.scale, y), ref)


@pytest.mark.parametrize('K,D,H', SHAPES)
def test_every_framing_gives_the_same_bits(K, D, H):
    # the per-sample kernel (frames below BATCH_MIN) and the batched one (whole frames,
    # four samples at a time over tiles of hidden units) sum in the same order
    net = random_net(K, D, H, seed=2)
    y = net.scale * np.random.default_rng(3).standard_normal((K, 1200))
    whole = frames(net, y, 1200)
    for f in (1, 3, BATCH_MIN - 1, BATCH_MIN, 13, 32):
        np.testing.assert_array_equal(frames(net, y, f), whole)
    # frame sizes that change from call to call, across the history buffer's wrap
    net.reset()
    sizes = np.random.default_rng(4).integers(1, 40, size=200)
    parts, i = [], 0
    for s in sizes:
        if i >= y.shape[1]:
            break
        parts.append(net(y[:, i:i + s]))
        i += s
    np.testing.assert_array_equal(np.hstack(parts), whole[:, :i])


def test_state_restored_mid_stream():
    net = random_net(seed=5)
    y = net.scale * np.random.default_rng(6).standard_normal((8, 300))
    whole = frames(net, y, 300)
    for cut in (1, 11, 150):
        net.reset()
        first = np.hstack([net(y[:, i:i + 1]) for i in range(cut)])
        other = random_net(seed=5)
        other.load_state(net.state())
        rest = np.hstack([other(y[:, i:i + 1]) for i in range(cut, 300)])
        np.testing.assert_array_equal(np.hstack([first, rest]), whole)


@pytest.fixture(scope='module')
def cabin8():
    return pathsets.builtin('cabin8')


@pytest.mark.parametrize('frame', [1, 32])
@pytest.mark.parametrize('variant', [dict(), dict(normalized=True, mu=0.05, leakage=1e-3)])
def test_c_fxlms_k8_framewise_equals_whole_signal(cabin8, frame, variant):
    # the engine's fused loop over the whole signal against drive/adapt frame by frame
    sig = plant.make_signals(cabin8, 'white', 1500, seed=7)
    cfg = ControllerConfig(L=48, **variant)
    whole = engine.run(cabin8, 'c_fxlms', sig, cfg, frame_size=frame, fused=True)
    loop = engine.run(cabin8, 'c_fxlms', sig, cfg, frame_size=frame, fused=False)
    np.testing.assert_array_equal(whole.e, loop.e)
    np.testing.assert_array_equal(whole.u, loop.u)


def test_c_fxlms_k8_matches_textbook_numpy(cabin8):
    n, mu = 600, 1e-3
    sig = plant.make_signals(cabin8, 'white', n, seed=8)
    res = engine.run(cabin8, 'c_fxlms', sig, ControllerConfig(L=48, mu=mu), frame_size=1)
    e_ref, u_ref = reference.cfxlms_numpy(cabin8.primary, cabin8.secondary,
                                          cabin8.secondary, sig.x, sig.eta, 48, mu,
                                          decentralized=False, frame=1)
    assert np.max(np.abs(res.e - e_ref)) < 1e-9
    assert np.max(np.abs(res.u - u_ref)) < 1e-9
