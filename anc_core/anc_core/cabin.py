"""The built-in car cabin: four seats, headrest loudspeakers, error microphones at the ears.

A car-sized shoebox (CABIN_DIM, 2.60 x 1.50 x 1.20 m: length from the firewall x, width
y, height z) with the high absorption of an upholstered cabin (Sabine RT60 CABIN_RT60,
0.08 s), simulated with pyroomacoustics' image-source model like ``room``. Four seats
(front row at x 1.05 m, rear at 1.85 m; left at y 0.38 m, right at 1.12 m), heads at
z 0.90 m, headrest loudspeakers 0.12 m behind the ears.

``cabin4``   K = 4: one loudspeaker and one microphone per seat, centred behind the head.
``cabin8``   K = 8: two of each per seat, one per ear (crosstalk within a seat as well as
             between seats).
``cabin8-r2`` cabin8 with R = 2 references: engine and road noise.
``cabin4-moved`` / ``cabin8-moved``: the engine noise radiating from another place (a
             change of the primary paths, like ``room-moved``).

Primary sources: the engine through the firewall (low, front centre) and, with R = 2,
road noise through the floor at the rear left wheel arch. Each reference is taken
upstream of its source (an accelerometer on the engine mount or the suspension), so the
noise reaches the cabin REFERENCE_LEAD samples after the reference sees it.

Lengths: CABIN_LS = 64 taps keep all but -16 dB of the energy of the farthest secondary
path's full response (-30 dB or less of a loudspeaker's own microphone's); CABIN_LP = 256
keeps everything above -100 dB of a primary path. The set's ``meta`` records the energy
left out of each path (``tail_db``): the set is the truncated paths, the same in the
simulator and in every model of it.
"""

from __future__ import annotations

import numpy as np

CABIN_DIM = (2.60, 1.50, 1.20)
CABIN_RT60 = 0.08
CABIN_FS = 2000
CABIN_LP = 256
CABIN_LS = 64
REFERENCE_LEAD = 8
HEAD_Z = 0.90
ROWS_X = (1.05, 1.85)  # head centres, front and rear row
SEATS_Y = (0.38, 1.12)  # head centres, left and right
EAR = 0.08  # half the distance between the ears
SPEAKER_BEHIND = 0.12  # headrest loudspeaker behind the ear
MIC_BEHIND = 0.03  # error microphone in the headrest, at the ear
ENGINE = (0.15, 0.75, 0.35)
ENGINE_MOVED = (0.20, 0.30, 0.70)  # another order radiating from the gearbox tunnel, higher
ROAD = (2.10, 0.10, 0.10)
SEAT_NAMES = ('front left', 'front right', 'rear left', 'rear right')
NAMES = ('cabin4', 'cabin4-moved', 'cabin8', 'cabin8-moved', 'cabin8-r2')


def heads() -> np.ndarray:
    """(4, 3) head centres in SEAT_NAMES order."""
    return np.array([(x, y, HEAD_Z) for x in ROWS_X for y in SEATS_Y])


def layout(name: str) -> dict:
    """Microphones (K, 3), loudspeakers (K, 3), primary sources (R, 3) and seat of each
    channel for the built-in cabin set ``name``."""
    if name not in NAMES:
        raise ValueError(f'unknown cabin set {name!r}: one of {", ".join(NAMES)}')
    h = heads()
    if name.startswith('cabin4'):
        mics = h + (MIC_BEHIND + 0.05, 0.0, 0.0)
        spk = h + (SPEAKER_BEHIND + 0.05, 0.0, 0.0)
        seat = list(range(4))
    else:  # two per seat: left ear then right ear
        ears = np.array([[0.0, -EAR, 0.0], [0.0, EAR, 0.0]])
        mics = np.concatenate([c + ears + (MIC_BEHIND, 0.0, 0.0) for c in h])
        spk = np.concatenate([c + ears * 1.25 + (SPEAKER_BEHIND, 0.0, 0.0) for c in h])
        seat = [s for s in range(4) for _ in range(2)]
    src = [ENGINE_MOVED if name.endswith('-moved') else ENGINE]
    if name.endswith('-r2'):
        src.append(ROAD)
    return {'mics': mics, 'speakers': spk, 'sources': np.array(src), 'seat': seat}


def jitter(lay: dict, seed: int) -> dict:
    """Every position moved by up to 5 cm (seed ``seed``): another passenger and seat."""
    rng = np.random.default_rng(seed)
    out = dict(lay)
    for k in ('mics', 'speakers', 'sources'):
        out[k] = lay[k] + rng.uniform(-0.05, 0.05, lay[k].shape)
    return out


def build(name: str, seed: int | None = None, fs: int = CABIN_FS):
    """The cabin path set ``name`` (pyroomacoustics), as a :class:`anc_core.paths.PathSet`;
    at another ``fs`` the paths and the reference's lead keep their lengths in time."""
    from .paths import ROOM_HPF_HZ, PathSet, image_source_rirs

    lay = layout(name)
    if seed is not None:
        lay = jitter(lay, seed)
    mics, spk, src = lay['mics'], lay['speakers'], lay['sources']
    K, R, fs = len(mics), len(src), int(fs)
    Lp, Ls, lead = (round(v * fs / CABIN_FS) for v in (CABIN_LP, CABIN_LS, REFERENCE_LEAD))
    full, info = image_source_rirs(CABIN_DIM, CABIN_RT60, fs, [*src, *spk], mics)

    def cut(h, n, lead=0):
        h = np.pad(h, (lead, 0))[:n]
        return np.pad(h, (0, n - len(h)))

    def tail_db(h, n):
        e = float(np.sum(h ** 2))
        return 10 * np.log10(max(float(np.sum(h[n:] ** 2)) / e, 1e-30)) if e > 0 else -300.0

    prim = np.array([[cut(full[k][r], Lp, lead) for r in range(R)] for k in range(K)])
    sec = np.array([[cut(full[k][R + l], Ls) for l in range(K)] for k in range(K)])
    gain = 1.0 / np.sqrt(np.mean(np.sum(sec[np.arange(K), np.arange(K)] ** 2, axis=-1)))
    tails_p = [[tail_db(full[k][r], Lp - lead) for r in range(R)] for k in range(K)]
    tails_s = [[tail_db(full[k][R + l], Ls) for l in range(K)] for k in range(K)]
    meta = {'name': name, 'seed': seed,
            'source': f'pyroomacoustics {info["version"]} image-source model (car cabin)',
            'kind': 'simulated', 'rt60_s': CABIN_RT60, 'max_order': info['max_order'],
            'absorption': info['absorption'], 'fractional_delay_offset_removed': info['offset'],
            'highpass': f'causal butterworth order 2 at {ROOM_HPF_HZ} Hz',
            'common_gain': float(gain), 'licence': 'CC0-1.0',
            'reference_lead_samples': lead,
            'references': ['engine', 'road'][:R],
            'seats': [SEAT_NAMES[s] for s in lay['seat']],
            'tail_db': {'primary_max': round(float(np.max(tails_p)), 1),
                        'secondary_max': round(float(np.max(tails_s)), 1),
                        'secondary_own_max': round(float(np.max(np.diagonal(
                            np.array(tails_s)))), 1)},
            'mics': np.round(mics, 4).tolist(), 'speakers': np.round(spk, 4).tolist(),
            'primary_source': np.round(src[0], 4).tolist(),
            'primary_sources': np.round(src, 4).tolist(), 'room_dim': list(CABIN_DIM)}
    return PathSet(prim * gain, sec * gain, fs, meta)
