"""DecNet inference in numpy (no torch import): streaming, frame by frame.

The weights come from a safetensors checkpoint (:mod:`.checkpoint`). The compiled
kernels of :mod:`anc_core.kernels` evaluate it: a frame of BATCH_MIN samples or more at
once (``decnet_batch``), shorter frames sample by sample (``decnet_forward``). Both sum in
the same order, so any framing gives the same numbers bit for bit; the output at sample n
depends only on y_w up to n (causal).
"""

from __future__ import annotations

import numpy as np

from .. import kernels

# Frames shorter than this run the compiled per-sample kernel (``kernels.decnet_forward``,
# also the fused closed loop's), longer ones the batched kernel (``kernels.decnet_batch``):
# the same numbers bit for bit (float32; tanh a rational approximation, 3e-7 absolute). A
# given frame size always takes the same path, so the engine and the graph compute the
# same numbers.
BATCH_MIN = 8


class DecNetInference:
    """Streaming DecNet: ``__call__(y_w (K, N)) -> u (K, N)`` with history kept inside."""

    def __init__(self, tensors: dict[str, np.ndarray], config: dict):
        self.config = dict(config)
        K, D, H = int(config['K']), int(config['D']), int(config['H'])
        self.K, self.D, self.H = K, D, H
        self.tau = int(config['tau'])
        self.target = str(config.get('target', 'delay'))  # what S * DecNet was trained to be
        self.scale = float(config['scale'])
        if not np.isfinite(self.scale) or self.scale <= 0:
            raise ValueError(f'DecNet scale must be a finite number > 0, got {self.scale!r}')
        W1 = np.asarray(tensors['W1'], dtype=np.float32)  # (K, K, H, D)
        b1 = np.asarray(tensors['b1'], dtype=np.float32)  # (K, K, H)
        W2 = np.asarray(tensors['W2'], dtype=np.float32)  # (K, K, H)
        b2 = np.asarray(tensors['b2'], dtype=np.float32)  # (K, K)
        for name, arr, shape in (('W1', W1, (K, K, H, D)), ('b1', b1, (K, K, H)),
                                 ('W2', W2, (K, K, H)), ('b2', b2, (K, K))):
            if arr.shape != shape:
                raise ValueError(f'DecNet tensor {name} has shape {arr.shape}, config says '
                                 f'{shape}')
            if not np.all(np.isfinite(arr)):
                raise ValueError(f'DecNet tensor {name} contains NaN or Inf')
        # sigmoid(z) = 0.5 tanh(z / 2) + 0.5: the halvings are folded into the weights, so
        # a frame costs one tanh per hidden unit.
        # A[j] (D, K*H): column i*H + h holds W1[i, j, h, :] / 2; row r multiplies
        # y_j(n - (D - 1) + r) (the oldest sample first, the kernels' order).
        self.A = np.ascontiguousarray(
            0.5 * np.transpose(W1, (1, 3, 0, 2)).reshape(K, D, K * H)[:, ::-1])
        self.c = np.ascontiguousarray(0.5 * np.transpose(b1, (1, 0, 2)).reshape(K, K * H))
        # B (K, K*H, K): the output weights as dense matrices, for the numpy reference
        # (anc_core.reference.decnet_numpy) and the BLAS ceiling of anc_core.bench
        Bm = np.zeros((K, K * H, K), dtype=np.float32)
        for i in range(K):
            Bm[:, i * H:(i + 1) * H, i] = 0.5 * W2[i]  # (j, h) for output i
        self.B = Bm
        self.W2 = np.ascontiguousarray(0.5 * W2)
        # the kernels' output weights: w2[j, i*H + h] = W2[i, j, h] / 2 (those of input j)
        self.w2 = np.ascontiguousarray(np.transpose(self.W2, (1, 0, 2)).reshape(K, K * H))
        self.b_out = (b2.sum(axis=1) + 0.5 * W2.sum(axis=(1, 2))).astype(np.float32)  # (K,)
        self.reset()

    def set_level(self, reference_rms: float):
        """Scale the input level for a reference of this RMS (the checkpoint's ``scale`` is
        for a unit-variance reference): inputs are divided by, outputs multiplied by
        ``scale * reference_rms``."""
        if not np.isfinite(reference_rms) or reference_rms <= 0:
            raise ValueError(f'reference_rms must be a finite number > 0, got '
                             f'{reference_rms!r}')
        self.scale = float(self.config['scale']) * float(reference_rms)

    def reset(self, frame: int = 1024):
        keep = self.D - 1
        self.buf = np.zeros((self.K, kernels.buffer_size(keep, frame)), dtype=np.float32)
        self.pos = np.array([keep, keep, keep], dtype=np.int64)

    def _ensure(self, n: int):
        if n > self.buf.shape[1] - (self.D - 1):
            st = self.state()
            self.reset(n)
            self.load_state(st)

    def kernel_args(self):
        return (self.A, self.c, self.w2, self.b_out, self.buf, self.pos, 1.0 / self.scale,
                self.scale)

    def macs_per_sample(self) -> int:
        K, D, H = self.K, self.D, self.H
        return K * K * (D * H + H + H)

    def __call__(self, y_w: np.ndarray) -> np.ndarray:
        K = self.K
        y_w = np.ascontiguousarray(y_w, dtype=np.float64)
        N = y_w.shape[1]
        self._ensure(N)
        u = np.empty((K, N))
        if N < BATCH_MIN:
            kernels.decnet_forward(*self.kernel_args()[:6], y_w, u, 0, N, 1.0 / self.scale,
                                   self.scale)
        else:
            kernels.decnet_batch(*self.kernel_args()[:6], y_w, u, 0, N, 1.0 / self.scale,
                                 self.scale)
        return u

    batch_min = BATCH_MIN

    def closed_loop(self, lms_args, plant_s, x, d, eta, frame, u, e, inverse=None):
        """The fused compiled DecNet-LMS loop (frames below BATCH_MIN); ``inverse``: the
        curve whose inverse the output passes before it plays (kind 0: none)."""
        self._ensure(frame)
        kernels.decnet_closed_loop(*lms_args, *self.kernel_args(), plant_s.hr, plant_s.buf,
                                   plant_s.pos, *plant_s.speaker,
                                   *(inverse or (0, np.ones(4))), x, d, eta, frame, u, e)

    def state(self) -> dict[str, np.ndarray]:
        p = self.pos[0]
        return {'decnet_history': self.buf[:, p - (self.D - 1):p].copy()}

    def load_state(self, st: dict[str, np.ndarray]):
        self.buf[:, :self.D - 1] = st['decnet_history']
        self.pos[:] = self.D - 1
