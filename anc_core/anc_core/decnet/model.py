"""DecNet (Sec. III-A): K x K fully connected sub-networks nn_ij.

nn_ij takes the last D samples of the LMS output y_wj, has one hidden layer of H sigmoid
units and one output; the drive of speaker i is u_i(n) = sum_j nn_ij(y_wj(n..n-D+1)).
Inputs are divided by ``scale`` and outputs multiplied by it, so that the sigmoids see
signals of order one whatever the plant's level.

Parameter layout (shared with the numpy inference in :mod:`.infer`):
  W1 (K, K, H, D): W1[i, j, h, m] multiplies y_wj(n - m)
  b1 (K, K, H), W2 (K, K, H), b2 (K, K)

The hidden layer is one autograd function (:class:`SubnetLayer`) that goes through the
input channels j and blocks of samples, so that no (B, K, K, T, H) pre-activation tensor
and no gradient of that size is ever held: the forward pass keeps the sigmoids h of a
training batch up to ``KEEP_FLOATS`` (the whole batch of TrainConfig at K = 8) and the
backward pass recomputes any others from the input windows (D = 32 taps: a small GEMM).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import DecNetConfig  # noqa: F401  (the model's config, torch-free)

# The hidden units of one block, rows * K * H floats (64 MB): one working buffer, reused.
BLOCK_FLOATS = 1 << 24
# The most hidden units a forward pass with gradients keeps for the backward one (floats,
# 512 MB: B 16 x T 256 x K 8 x K 8 x H 512); blocks beyond it are recomputed there.
KEEP_FLOATS = 1 << 27


def block_rows(K: int, H: int, block_floats: int | None = None) -> int:
    """The samples per block of :class:`SubnetLayer` (at least one)."""
    return max(1, (block_floats or BLOCK_FLOATS) // (K * H))


class SubnetLayer(torch.autograd.Function):
    """s[n, i] = sum_j sum_h W2[i, j, h] sigmoid(X[j, n] . W1[i, j, h] + b1[i, j, h]).

    X (K, N, D): the input windows of each channel j (X[j, n, m] multiplies W1[:, j, :, m]);
    returns s (N, K). Computed per input channel j and per block of ``rows`` samples, the
    K * H hidden units of all i at once: z = [X_j, 1] [W1_j, b1_j]^T is one
    (rows, D + 1) x (D + 1, K H) GEMM. Keeps the sigmoids h of the blocks that fit in
    ``keep`` floats for the backward pass and recomputes the others there; sigmoid'(z) =
    h (1 - h), and the gradients of W1 and b1 are one GEMM per block again.
    """

    @staticmethod
    def forward(ctx, X, W1, b1, W2, rows: int, keep: int = 0, pool: BlockPool | None = None):
        K, N, _ = X.shape
        H = W1.shape[2]
        X1, A1 = _augmented(X, W1, b1)
        s = X.new_zeros(N, K)
        buf = _working(pool, X, min(rows, N), K * H)  # one block's hidden units
        kept = {}
        for j in range(K):
            w = W2[:, j]  # (K, H)
            for a in range(0, N, rows):
                e = min(a + rows, N)
                n = e - a
                if n * K * H <= keep:  # a block kept for the backward pass
                    keep -= n * K * H
                    h = pool.take((n, K * H), X.dtype, X.device) if pool is not None else None
                    h = kept[j, a] = torch.mm(X1[j, a:e], A1[j], out=h).sigmoid_()
                    hw = torch.mul(h.view(n, K, H), w, out=buf[:n].view(n, K, H))
                else:
                    h = torch.mm(X1[j, a:e], A1[j], out=buf[:n]).sigmoid_()
                    hw = h.view(n, K, H).mul_(w)
                s[a:e] += hw.sum(dim=2)
        ctx.save_for_backward(X, W1, b1, W2)
        ctx.rows, ctx.kept, ctx.pool = rows, kept, pool
        if pool is not None:
            pool.give(buf)
        return s

    @staticmethod
    def backward(ctx, g):
        X, W1, b1, W2 = ctx.saved_tensors
        rows, kept, pool = ctx.rows, ctx.kept, ctx.pool
        K, N, D = X.shape
        H = W1.shape[2]
        g = g.contiguous()  # (N, K)
        X1, A1 = _augmented(X, W1, b1)
        need_x = ctx.needs_input_grad[0]
        dX = torch.zeros_like(X) if need_x else None
        # dL/dz[n, i, h] = g[n, i] W2[i, j, h] h'[n, i, h]: the factor W2 is applied once at
        # the end. acc1[j] = [X_j, 1]^T (g h'): rows :D give dW1, row D gives db1;
        # acc2[j] = g^T h, whose diagonal blocks are dW2.
        acc1 = X.new_zeros(K, D + 1, K * H)
        acc2 = X.new_zeros(K, K, K * H)
        buf = _working(pool, X, min(rows, N), K * H)
        for j in range(K):
            for a in range(0, N, rows):
                e = min(a + rows, N)
                n = e - a
                gb = g[a:e]  # (n, K)
                h = kept.pop((j, a), None)  # (a second backward pass recomputes)
                if h is not None:
                    acc2[j].addmm_(gb.t(), h)
                    dz = torch.addcmul(h, h, h, value=-1, out=buf[:n])  # h (1 - h)
                    if pool is not None:
                        pool.give(h)
                else:
                    h = torch.mm(X1[j, a:e], A1[j], out=buf[:n]).sigmoid_()  # recomputed
                    acc2[j].addmm_(gb.t(), h)
                    dz = h.addcmul_(h, h, value=-1)  # sigmoid'(z) = h (1 - h), in place
                dz.view(n, K, H).mul_(gb[:, :, None])
                acc1[j].addmm_(X1[j, a:e].t(), dz)
                if need_x:
                    dz.view(n, K, H).mul_(W2[:, j])
                    dX[j, a:e] += torch.mm(dz, A1[j, :D].t())
        if pool is not None:
            pool.give(buf)
        W2t = W2.transpose(0, 1)[:, None]  # (K_j, 1, K_i, H)
        acc1 = acc1.view(K, D + 1, K, H).mul_(W2t).permute(2, 0, 3, 1)  # (K_i, K_j, H, D+1)
        diag = torch.arange(K, device=X.device)
        dW2 = acc2.view(K, K, K, H)[:, diag, diag].transpose(0, 1)
        return (dX, acc1[..., :D].contiguous(), acc1[..., D].contiguous(), dW2.contiguous(),
                None, None, None)


class BlockPool:
    """Kept hidden-unit blocks handed back by the backward pass for the next forward pass
    (at most ``limit`` floats): a training step then writes into memory already mapped
    instead of faulting in its hundreds of MB anew."""

    def __init__(self, limit: int):
        self.limit, self.held, self.free = limit, 0, []

    def take(self, shape, dtype, device=None) -> torch.Tensor | None:
        device = torch.device('cpu') if device is None else device
        for k, t in enumerate(self.free):
            if t.shape == shape and t.dtype == dtype and t.device == device:
                self.held -= t.numel()
                return self.free.pop(k)
        return None

    def give(self, t: torch.Tensor):
        if self.held + t.numel() <= self.limit:
            self.free.append(t)
            self.held += t.numel()

    def clear(self):
        self.free, self.held = [], 0


def _working(pool: BlockPool | None, like: torch.Tensor, rows: int, cols: int):
    """A (rows, cols) working block: from the pool when it holds one, else new."""
    t = pool.take((rows, cols), like.dtype, like.device) if pool is not None else None
    return t if t is not None else like.new_empty(rows, cols)


def _augmented(X, W1, b1):
    """[X_j, 1] (K, N, D + 1) and [W1[:, j], b1[:, j]]^T (K, D + 1, K H) for every input
    channel j: the hidden layer's bias inside its GEMM."""
    K, N, D = X.shape
    X1 = torch.cat([X, X.new_ones(K, N, 1)], dim=2)
    A1 = torch.cat([W1, b1[..., None]], dim=3).permute(1, 3, 0, 2).reshape(K, D + 1, -1)
    return X1, A1


class DecNet(nn.Module):
    def __init__(self, cfg: DecNetConfig):
        super().__init__()
        self.cfg = cfg
        K, D, H = cfg.K, cfg.D, cfg.H
        g = 1.0 / D ** 0.5
        self.W1 = nn.Parameter(torch.empty(K, K, H, D).uniform_(-g, g))
        self.b1 = nn.Parameter(torch.empty(K, K, H).uniform_(-g, g))
        self.W2 = nn.Parameter(torch.empty(K, K, H).uniform_(-1 / H ** 0.5, 1 / H ** 0.5))
        self.b2 = nn.Parameter(torch.zeros(K, K))
        self.pool = BlockPool(KEEP_FLOATS + BLOCK_FLOATS)  # (not state: release_memory)

    def release_memory(self):
        """Frees the hidden-unit blocks kept between training steps."""
        self.pool.clear()

    def forward(self, y_w: torch.Tensor) -> torch.Tensor:
        """y_w (B, K, T) -> u (B, K, T), causal, zero history before the first sample."""
        K, D, H = self.cfg.K, self.cfg.D, self.cfg.H
        B, _, T = y_w.shape
        y = y_w / self.cfg.scale
        win = nn.functional.pad(y, (D - 1, 0)).unfold(-1, D, 1).flip(-1)  # (B, K, T, D)
        X = win.transpose(0, 1).reshape(K, B * T, D)
        grad = torch.is_grad_enabled() and (X.requires_grad or any(
            p.requires_grad for p in (self.W1, self.b1, self.W2)))
        keep = KEEP_FLOATS if grad else 0  # hidden units kept for the backward pass
        s = SubnetLayer.apply(X, self.W1, self.b1, self.W2, block_rows(K, H), keep,
                              self.pool)  # (B T, K)
        u = s.view(B, T, K).transpose(1, 2) + self.b2.sum(dim=1)[None, :, None]
        return u * self.cfg.scale  # (B, K, T)


def secondary_conv(u: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    """y_k = sum_l s_kl * u_l, causal: u (B, K, T), S (K, K, Ls) -> (B, K, T)."""
    Ls = S.shape[-1]
    return nn.functional.conv1d(nn.functional.pad(u, (Ls - 1, 0)), S.flip(-1))
