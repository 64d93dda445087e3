"""Acoustic path sets: the format, validation, the rooms' acoustics and diagnostics.

A path set is one ``.npz`` file with
  ``primary``   (K, R, Lp) or (K, Lp): reference r -> error mic k,
  ``secondary`` (K, K, Ls): ``secondary[k, l]`` = speaker l -> error mic k,
  ``fs``        sampling rate in Hz (scalar),
  ``meta``      JSON text (source, geometry, licence, measured or simulated).

The built-in sets (``room``, ``freefield``, the cabins) and the names a session gives a
set by are :mod:`anc_core.pathsets`'s; :func:`image_source_rirs` is the shoebox model
they are simulated with.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
from typing import Any

import numpy as np

SPEED_OF_SOUND = 343.0
ROOM_HPF_HZ = 80.0  # the rooms' causal high-pass (a loudspeaker/microphone roll-off)


class PathSetError(ValueError):
    """A path set that is malformed, inconsistent or cannot be read."""


@dataclasses.dataclass(frozen=True)
class PathSet:
    """Primary (K, R, Lp) and secondary (K, K, Ls) impulse responses at ``fs``."""

    primary: np.ndarray
    secondary: np.ndarray
    fs: int
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        p = _as_float_array(self.primary, 'primary')
        if p.ndim == 2:
            p = p[:, None, :]
        s = _as_float_array(self.secondary, 'secondary')
        if p.ndim != 3:
            raise PathSetError(f'primary must have shape (K, Lp) or (K, R, Lp), got {p.shape}')
        if s.ndim != 3:
            raise PathSetError(f'secondary must have shape (K, K, Ls), got {s.shape}')
        K = p.shape[0]
        if s.shape[0] != K or s.shape[1] != K:
            raise PathSetError(
                f'secondary must be (K, K, Ls) with K = {K} microphones (from primary), '
                f'got {s.shape}')
        if K < 1 or p.shape[1] < 1 or p.shape[2] < 1 or s.shape[2] < 1:
            raise PathSetError(
                f'path lengths and channel counts must be positive: primary {p.shape}, '
                f'secondary {s.shape}')
        try:
            fs = int(self.fs)
        except (TypeError, ValueError):
            raise PathSetError(f'fs must be a positive integer in Hz, got {self.fs!r}') from None
        if fs <= 0 or fs != float(self.fs):
            raise PathSetError(f'fs must be a positive integer in Hz, got {self.fs!r}')
        if not np.any(s[np.arange(K), np.arange(K)]):
            raise PathSetError('secondary paths s_kk are all zero: the speakers cannot reach '
                               'their microphones')
        p.setflags(write=False)
        s.setflags(write=False)
        object.__setattr__(self, 'primary', p)
        object.__setattr__(self, 'secondary', s)
        object.__setattr__(self, 'fs', fs)
        object.__setattr__(self, 'meta', dict(self.meta))

    @property
    def K(self) -> int:
        return self.primary.shape[0]

    @property
    def R(self) -> int:
        return self.primary.shape[1]

    @property
    def Lp(self) -> int:
        return self.primary.shape[2]

    @property
    def Ls(self) -> int:
        return self.secondary.shape[2]

    @property
    def name(self) -> str:
        return str(self.meta.get('name', 'custom'))

    def digest(self) -> str:
        """SHA-256 of fs and the path arrays (float64, C order): the path set's identity."""
        h = hashlib.sha256()
        h.update(str(self.fs).encode())
        for a in (self.primary, self.secondary):
            h.update(str(a.shape).encode())
            h.update(np.ascontiguousarray(a, dtype='<f8').tobytes())
        return h.hexdigest()

    def channel(self, k: int) -> PathSet:
        """The single-channel set (p_k, s_kk) of microphone/speaker k."""
        if not 0 <= k < self.K:
            raise PathSetError(f'channel {k} out of range 0..{self.K - 1}')
        meta = dict(self.meta, name=f'{self.name}[ch{k + 1}]')
        return PathSet(self.primary[k:k + 1], self.secondary[k:k + 1, k:k + 1], self.fs, meta)

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, 'wb') as f:
            np.savez(f, primary=self.primary, secondary=self.secondary,
                     fs=np.int64(self.fs), meta=np.array(json.dumps(self.meta)))
        return path

    def delayed(self, n: int) -> PathSet:
        """This set with ``n`` samples of silence before every secondary path (a device's
        or a graph's latency in the loop); the primary paths as they are."""
        if n == 0:
            return self
        S = np.concatenate([np.zeros(self.secondary.shape[:2] + (int(n),)), self.secondary],
                           axis=2)
        return dataclasses.replace(self, secondary=S,
                                   meta={**self.meta, 'name': f'{self.name}+{int(n)}'})

    def direct_delays(self) -> dict[str, np.ndarray]:
        """Direct-path delay (samples) of every path: the first tap above -20 dB of its peak."""
        return {'primary': onset(self.primary), 'secondary': onset(self.secondary)}

    def energies_db(self) -> dict[str, np.ndarray]:
        return {'primary': _db(np.sum(self.primary ** 2, axis=-1)),
                'secondary': _db(np.sum(self.secondary ** 2, axis=-1))}


def _as_float_array(a: Any, what: str) -> np.ndarray:
    if np.iscomplexobj(a):
        raise PathSetError(f'{what} holds complex values: impulse responses must be real '
                           f'(take the real part, or the inverse FFT of a spectrum, first)')
    try:
        arr = np.array(a, dtype=np.float64, order='C')  # (numba kernels: one layout)
    except (TypeError, ValueError) as exc:
        raise PathSetError(f'{what} is not a numeric array: {exc}') from None
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise PathSetError(f'{what} contains {bad} non-finite values (NaN or Inf)')
    return arr


def _db(v: np.ndarray, floor: float = 1e-30) -> np.ndarray:
    return 10.0 * np.log10(np.maximum(v, floor))


def onset(h: np.ndarray, rel_db: float = -20.0) -> np.ndarray:
    mag = np.abs(h)
    thresh = mag.max(axis=-1, keepdims=True) * 10.0 ** (rel_db / 20.0)
    return np.argmax(mag >= thresh, axis=-1)


def load(path: str | pathlib.Path, fs: int | None = None) -> PathSet:
    """Read and validate a path-set ``.npz``; ``fs`` (if given) must match the file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise PathSetError(f'path set file not found: {path}')
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            missing = {'primary', 'secondary', 'fs'} - files
            if missing:
                raise PathSetError(f'{path}: missing arrays {sorted(missing)} '
                                   f'(has {sorted(files)})')
            primary, secondary, fs_arr = z['primary'], z['secondary'], z['fs']
            meta_txt = str(z['meta']) if 'meta' in files else '{}'
    except PathSetError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError ...
        raise PathSetError(f'{path}: not a readable .npz path set ({exc})') from None
    if fs_arr.size != 1:
        raise PathSetError(f'{path}: fs must be a scalar, got shape {fs_arr.shape}')
    try:
        meta = json.loads(meta_txt)
    except json.JSONDecodeError as exc:
        raise PathSetError(f'{path}: meta is not valid JSON ({exc})') from None
    if not isinstance(meta, dict):
        raise PathSetError(f'{path}: meta must be a JSON object')
    meta.setdefault('name', path.stem)
    try:
        ps = PathSet(primary, secondary, fs_arr.item(), meta)
    except PathSetError as exc:
        raise PathSetError(f'{path}: {exc}') from None
    if fs is not None and int(fs) != ps.fs:
        raise PathSetError(f'{path}: fs mismatch: file has {ps.fs} Hz, expected {int(fs)} Hz')
    return ps


def image_source_rirs(dim, rt60: float, fs: int, sources, mics) -> tuple[list, dict]:
    """Image-source responses of a shoebox ``dim`` (Sabine ``rt60``) at ``fs``, with
    pyroomacoustics' pitfalls handled: ``rirs[k][s]`` (float64, full length) from source s
    to microphone k, and the model's ``info`` (absorption, max_order, offset, version).

    pyroomacoustics (0.10) delays every RIR by frac_delay_length // 2 = 40 samples (the
    centre of its fractional-delay filters): that offset is removed. It also high-passes
    RIRs with a zero-phase filter by default, which smears energy before the direct sound
    and makes a primary path non-causal: that filter is switched off (and the library's
    settings restored), and a causal 2nd-order Butterworth high-pass at ROOM_HPF_HZ (a
    loudspeaker/microphone roll-off) removes the image model's DC build-up instead."""
    import pyroomacoustics as pra
    from scipy import signal

    e_abs, max_order = pra.inverse_sabine(rt60, dim)
    saved = {k: pra.constants.get(k) for k in ('rir_hpf_enable', 'frac_delay_length')}
    pra.constants.set('rir_hpf_enable', False)
    try:
        room = pra.ShoeBox(dim, fs=fs, materials=pra.Material(e_abs), max_order=max_order,
                           air_absorption=False)
        for s in sources:
            room.add_source(s)
        room.add_microphone_array(np.asarray(mics).T)
        room.compute_rir()
        offset = pra.constants.get('frac_delay_length') // 2
    finally:
        for k, v in saved.items():
            pra.constants.set(k, v)
    sos = signal.butter(2, ROOM_HPF_HZ, btype='highpass', fs=fs, output='sos')
    rirs = [[signal.sosfilt(sos, np.asarray(room.rir[k][s], dtype=np.float64)[offset:])
             for s in range(len(sources))] for k in range(len(mics))]
    info = {'absorption': float(e_abs), 'max_order': int(max_order), 'offset': int(offset),
            'version': pra.__version__}
    return rirs, info


def stability_margin(ps: PathSet, nfft: int = 1024) -> dict[str, float]:
    """Decentralized-control stability margin.

    Minimum over frequency of the real parts of the eigenvalues of diag(S)^H S (S(f) is the
    K x K secondary-path matrix). Negative means decentralized FxLMS cannot converge on the
    set. Returned raw and normalized by the largest |eigenvalue| over frequency.
    """
    S = np.fft.rfft(ps.secondary, n=nfft, axis=-1)  # (K, K, F)
    S = np.moveaxis(S, -1, 0)  # (F, K, K)
    D = np.zeros_like(S)
    idx = np.arange(ps.K)
    D[:, idx, idx] = S[:, idx, idx]
    M = np.conj(np.transpose(D, (0, 2, 1))) @ S
    lam = np.linalg.eigvals(M)  # (F, K)
    worst_f = lam.real.min(axis=1)
    worst = float(np.min(worst_f))
    f_worst = float(np.argmin(worst_f) * ps.fs / nfft)
    # In band: frequencies where every |s_kk| is within 20 dB of its peak.
    diag = np.abs(S[:, idx, idx])
    band = np.all(diag >= diag.max(axis=0) * 0.1, axis=1)
    in_band = float(np.min(worst_f[band])) if np.any(band) else worst
    scale = float(np.max(np.abs(lam)))
    return {'min_real_eig': worst, 'normalized': worst / scale,
            'worst_freq_hz': f_worst, 'in_band_normalized': in_band / scale}


def precursor_energy_db(ps: PathSet, guard: int = 4) -> np.ndarray:
    """Energy of each primary path more than ``guard`` taps before its direct sound,
    relative to the path's energy (dB): the causality check of a built set."""
    first = onset(ps.primary)
    out = np.empty(first.shape)
    for idx in np.ndindex(first.shape):
        h = ps.primary[idx]
        n0 = max(int(first[idx]) - guard, 0)
        out[idx] = _db(np.sum(h[:n0] ** 2) / np.sum(h ** 2))
    return out


def describe(ps: PathSet) -> str:
    """Human-readable summary: shapes, fs, direct-path delays, energies, stability margin."""
    dl = ps.direct_delays()
    en = ps.energies_db()
    sm = stability_margin(ps)
    lines = [f'path set {ps.name!r}  sha256 {ps.digest()[:16]}',
             f'  fs {ps.fs} Hz, K = {ps.K} mics/speakers, R = {ps.R} reference(s)',
             f'  primary {ps.primary.shape} (Lp = {ps.Lp}), secondary {ps.secondary.shape} '
             f'(Ls = {ps.Ls})']
    for k in range(ps.K):
        lines.append(f'  mic {k + 1}: primary delay {dl["primary"][k].tolist()} samples, '
                     f'energy {np.round(en["primary"][k], 1).tolist()} dB')
        for l in range(ps.K):
            lines.append(f'    speaker {l + 1} -> mic {k + 1}: delay {int(dl["secondary"][k, l])}'
                         f' samples, energy {en["secondary"][k, l]:.1f} dB')
    lines.append(f'  decentralized stability margin: min Re eig(diag(S)^H S) = '
                 f'{sm["min_real_eig"]:.3g} (normalized {sm["normalized"]:.3f}, at '
                 f'{sm["worst_freq_hz"]:.0f} Hz; in band {sm["in_band_normalized"]:.3f}) -> '
                 + ('DCFxLMS can converge' if sm['min_real_eig'] > 0 else
                    f'DCFxLMS has an unstable mode at {sm["worst_freq_hz"]:.0f} Hz (it '
                    f'diverges there, slowly where the paths have little gain)'))
    causal = int(dl['primary'].min()) > int(dl['secondary'].max())
    margin = int(dl['primary'].min()) - int(dl['secondary'].max())
    lines.append(f'  causality: primary direct sound {"after" if causal else "NOT after"} '
                 f'every secondary one ({int(dl["primary"].min())} vs '
                 f'{int(dl["secondary"].max())} samples: margin {margin} samples)')
    if ps.meta:
        # Scalars in one line; nested records (an import's sources, energies) by name only.
        flat = {k: v for k, v in ps.meta.items() if not isinstance(v, (dict, list))}
        nested = [k for k, v in ps.meta.items() if isinstance(v, (dict, list))]
        lines.append('  meta: ' + json.dumps(flat)
                     + (f' (+ {", ".join(nested)})' if nested else ''))
    return '\n'.join(lines)


def plot(ps: PathSet, out: str | pathlib.Path) -> pathlib.Path:
    """Impulse and magnitude responses of every path, and (where the set records its
    geometry) the layout seen from above and from the side, as a PNG."""
    from .plotting import pyplot
    plt = pyplot()

    out = pathlib.Path(out)
    geo = all(k in ps.meta for k in ('mics', 'speakers', 'room_dim'))
    fig, ax = plt.subplots(2, 3 if geo else 2, figsize=(16 if geo else 11, 7), squeeze=False)
    t_p = np.arange(ps.Lp)
    t_s = np.arange(ps.Ls)
    f = np.fft.rfftfreq(1024, 1 / ps.fs)
    few = ps.K * ps.K <= 4  # a legend entry per path only where it stays readable
    for k in range(ps.K):
        for r in range(ps.R):
            h = ps.primary[k, r]
            ax[0, 0].plot(t_p, h, lw=0.8,
                          label=f'p mic{k + 1}' + (f' ref{r + 1}' if ps.R > 1 else ''))
            ax[1, 0].plot(f, 20 * np.log10(np.abs(np.fft.rfft(h, 1024)) + 1e-12), lw=0.8)
        for l in range(ps.K):
            h = ps.secondary[k, l]
            style = dict(lw=1.0 if k == l else 0.6, alpha=1.0 if k == l else 0.5)
            ax[0, 1].plot(t_s, h, label=f's{k + 1}{l + 1}', **style)
            ax[1, 1].plot(f, 20 * np.log10(np.abs(np.fft.rfft(h, 1024)) + 1e-12),
                          label=f's{k + 1}{l + 1}', **style)
    ax[0, 0].set_title('primary impulse responses')
    ax[0, 1].set_title('secondary impulse responses (s_kl: speaker l -> mic k)'
                       + ('' if few else '; bold: s_kk'))
    for a in ax[0, :2]:
        a.set_xlabel('sample')
        if few or a is ax[0, 0] and ps.K * ps.R <= 8:
            a.legend(fontsize=8)
    for a in ax[1, :2]:
        a.set_xlabel('frequency (Hz)')
        a.set_ylabel('magnitude (dB)')
        a.grid(alpha=0.3)
    if few:
        ax[1, 1].legend(fontsize=8)
    if geo:
        plot_layout(ps, ax[0, 2], ax[1, 2])
    fig.suptitle(f'path set {ps.name} (fs {ps.fs} Hz, K = {ps.K}, R = {ps.R})')
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_layout(ps: PathSet, top, side):
    """The recorded geometry of ``ps``: microphones, loudspeakers and primary sources in
    the room's outline, from above (x-y) and from the side (x-z)."""
    from matplotlib.patches import Rectangle

    dim = ps.meta['room_dim']
    mics, spk = np.array(ps.meta['mics']), np.array(ps.meta['speakers'])
    src = ps.meta.get('primary_sources')
    if src is None:
        src = [ps.meta['primary_source']] if 'primary_source' in ps.meta else []
    src = np.array(src, dtype=float).reshape(-1, 3)
    for a, (i, j), title in ((top, (0, 1), 'layout from above'),
                             (side, (0, 2), 'layout from the side')):
        a.add_patch(Rectangle((0, 0), dim[i], dim[j], fill=False, lw=1.5))
        a.scatter(spk[:, i], spk[:, j], marker='s', c='tab:blue', label='loudspeaker')
        a.scatter(mics[:, i], mics[:, j], marker='o', c='tab:red', label='error mic')
        for k, m in enumerate(mics):
            a.annotate(str(k + 1), (m[i], m[j]), fontsize=7, xytext=(3, 3),
                       textcoords='offset points')
        if len(src):
            a.scatter(src[:, i], src[:, j], marker='*', s=140, c='k', label='primary source')
        a.set_aspect('equal')
        a.set_xlim(-0.1, dim[i] + 0.1)
        a.set_ylim(-0.1, dim[j] + 0.1)
        a.set_xlabel('x (m)')
        a.set_ylabel('y (m)' if j == 1 else 'z (m)')
        a.set_title(title)
    top.legend(fontsize=8, loc='center')
