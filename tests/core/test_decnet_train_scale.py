"""DecNet's hidden layer at scale (issue #22): the blocked autograd function computes the
same outputs and gradients as the dense einsum it replaced, training with it still lowers
the loss, and one training step no longer holds a (B, K, K, T, H) tensor."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from torch import nn

from anc_core.decnet import model as M
from anc_core.decnet import train
from anc_core.decnet.model import DecNet, DecNetConfig, SubnetLayer


def dense_forward(net: DecNet, y_w: torch.Tensor) -> torch.Tensor:
    """The former DecNet.forward: one einsum over (B, K, K, T, H)."""
    D = net.cfg.D
    y = y_w / net.cfg.scale
    win = nn.functional.pad(y, (D - 1, 0)).unfold(-1, D, 1).flip(-1)  # (B, K, T, D)
    z = torch.einsum('bjtm,ijhm->bijth', win, net.W1) + net.b1[None, :, :, None, :]
    u = torch.einsum('bijth,ijh->bit', torch.sigmoid(z), net.W2)
    return (u + net.b2.sum(dim=1)[None, :, None]) * net.cfg.scale


def _tiny(seed, K=3, N=7, D=4, H=5):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True)
            for shape in ((K, N, D), (K, K, H, D), (K, K, H), (K, K, H))]


# rows per block, hidden units kept for the backward pass (floats; K H = 15 per row)
@pytest.mark.parametrize('rows,keep', [(1, 0), (3, 0), (3, 50), (7, 0), (7, 10 ** 6),
                                       (50, 10 ** 6)])
def test_subnet_layer_gradients_pass_gradcheck(rows, keep):
    pool = M.BlockPool(10 ** 6)
    for seed in (rows, rows + 1):  # the second pass reuses the first one's blocks
        assert torch.autograd.gradcheck(
            lambda *a: SubnetLayer.apply(*a, rows, keep, pool), _tiny(seed))


def test_kept_hidden_units_are_bounded_and_a_second_backward_recomputes():
    X, W1, b1, W2 = _tiny(0)
    s = SubnetLayer.apply(X, W1, b1, W2, 3, 50)  # blocks of 3 rows (45 floats): one kept
    assert sum(h.numel() for h in s.grad_fn.kept.values()) == 45
    g = torch.randn_like(s)
    first = torch.autograd.grad(s, (X, W1, b1, W2), g, retain_graph=True)
    assert not s.grad_fn.kept  # handed back
    second = torch.autograd.grad(s, (X, W1, b1, W2), g)
    for a, b in zip(first, second, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)
    net = DecNet(DecNetConfig(K=2, D=4, H=8))
    with torch.no_grad():
        net(torch.randn(1, 2, 50))
    assert net.pool.held == 50 * 2 * 8  # only the working block: nothing kept
    net.release_memory()
    assert net.pool.held == 0 and not net.pool.free


# hidden units kept: none, two of the 9 blocks, all of them
@pytest.mark.parametrize('keep', [0, 2, 9])
@pytest.mark.parametrize('dtype,rtol', [(torch.float64, 1e-10), (torch.float32, 2e-5)])
def test_blocked_forward_and_gradients_equal_the_dense_einsum(monkeypatch, dtype, rtol,
                                                              keep):
    torch.manual_seed(0)
    K, H = 3, 64
    # blocks of 120 samples: 3 per channel (the last one short), one across two sequences
    monkeypatch.setattr(M, 'BLOCK_FLOATS', 120 * K * H)
    monkeypatch.setattr(M, 'KEEP_FLOATS', keep * 120 * K * H)
    net = DecNet(DecNetConfig(K=K, D=32, H=H, scale=0.2)).to(dtype)
    with torch.no_grad():
        net.b2.normal_()
    y = (0.2 * torch.randn(2, K, 150, dtype=dtype)).requires_grad_()
    target = torch.randn(2, K, 150, dtype=dtype)
    grads = []
    for f in (dense_forward, DecNet.forward, DecNet.forward):  # twice: the pool reused
        net.zero_grad()
        y.grad = None
        u = f(net, y)
        ((u - target) ** 2).mean().backward()
        grads.append([u.detach(), y.grad, *(p.grad for p in net.parameters())])
    names = ['u', 'dy', *(n for n, _ in net.named_parameters())]
    for blocked in grads[1:]:
        for name, a, b in zip(names, grads[0], blocked, strict=True):
            scale = float(a.abs().max())
            assert scale > 0, name
            torch.testing.assert_close(b, a, rtol=0, atol=rtol * scale, msg=name)


def test_forward_is_causal_with_zero_history():
    torch.manual_seed(1)
    net = DecNet(DecNetConfig(K=2, D=8, H=16, scale=0.5))
    y = torch.randn(3, 2, 40)
    with torch.no_grad():
        u = net(y)
        y2 = y.clone()
        y2[..., 25:] += 1.0
        u2 = net(y2)
        u0 = net(torch.zeros(1, 2, 5))
    torch.testing.assert_close(u2[..., :25], u[..., :25], rtol=0, atol=0)
    assert not torch.allclose(u2[..., 25:], u[..., 25:])
    torch.testing.assert_close(u[..., :1], dense_forward(net, y)[..., :1])
    # zero input: every output is the constant sum_j (W2_ij . sigmoid(b1_ij) + b2_ij)
    const = (net.W2 * torch.sigmoid(net.b1)).sum(dim=(1, 2)) + net.b2.sum(dim=1)
    torch.testing.assert_close(u0[0], (const * 0.5)[:, None].expand(2, 5))


def _free_field_k3():
    """Three channels of pure delays: s_kk 2 samples, crosstalk 4 samples at 0.3."""
    from anc_core.paths import PathSet

    prim = np.zeros((3, 1, 64))
    prim[:, 0, 20] = 1.0
    sec = np.zeros((3, 3, 16))
    sec[:, :, 4] = 0.3
    sec[np.arange(3), np.arange(3), 4] = 0.0
    sec[np.arange(3), np.arange(3), 2] = 1.0
    return PathSet(prim, sec, 2000, {'name': 'freefield-k3'})


def test_short_training_at_k3_lowers_the_loss():
    ps = _free_field_k3()
    cfg = train.default_config(ps, D=16, H=32)
    tc = train.TrainConfig(epochs=4, steps_per_epoch=10, batch=8, T=128, lr=1e-2, seed=2)
    _, info = train.train(ps, cfg, tc, progress=False, init='random')
    assert info['best_val_db'] < info['init_val_db'] - 3
    assert info['epochs_run'] >= 1


_STEP = textwrap.dedent('''
    import json
    import torch
    from anc_core.decnet import train
    from anc_core.decnet import model as M
    from anc_core.decnet.model import DecNet, DecNetConfig

    def hwm():  # the process's peak resident memory so far (MB)
        for line in open('/proc/self/status'):
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024

    K, B, T = 4, 16, 1024
    M.BLOCK_FLOATS, M.KEEP_FLOATS = 1 << 22, 1 << 24  # 16 MB blocks, 64 MB kept
    torch.manual_seed(0)
    net = DecNet(DecNetConfig(K=K, D=32, H=512, tau=8, scale=1.0))
    S = 0.1 * torch.randn(K, K, 64)
    opt = torch.optim.Adam(net.parameters(), lr=1e-5)
    for b in (1, B):  # a small warm-up step (allocator, kernels), then the measured one
        before = hwm()
        loss = train._loss(net, S, torch.randn(b, K, T), 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    print(json.dumps({'before_mb': before, 'after_mb': hwm()}))
''')


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='reads /proc/self/status')
def test_one_training_step_holds_no_dense_hidden_tensor():
    # At K = 4, B = 16, T = 1024 the former forward's z (B, K, K, T, H) alone was 512 MB,
    # and autograd kept z, sigmoid(z) and their gradients; the blocked layer holds
    # KEEP_FLOATS of sigmoids and a block or two of BLOCK_FLOATS whatever B and T.
    z_mb = 16 * 4 * 4 * 1024 * 512 * 4 / 2 ** 20
    out = subprocess.run([sys.executable, '-c', _STEP], capture_output=True, text=True,
                         timeout=120, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r['after_mb'] - r['before_mb'] < 0.5 * z_mb, r
