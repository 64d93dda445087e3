"""Fig. 4: prefiltering modeling error eps / (p^T R_P p) against the controller length L,
theory (Eq. (10)) and simulation, for one channel (p_k, s_kk) of a reverberant path set
(the built-in room, channel 1, by default) and its free field: for ``room`` and
``room-moved`` the built-in ``freefield`` (the same layout as pure delays), for any other
set the same channel with every path replaced by a pure delay at its direct-path onset,
with the path's energy."""

from __future__ import annotations

import csv
import json
import pathlib

import numpy as np

from .. import paths, pathsets, theory
from ..metrics import db
from ..progress import progress_bar

COLUMNS = ['L', 'theory_reverberant_db', 'sim_reverberant_db', 'theory_freefield_db',
           'sim_freefield_db']


def free_field_of(ps: paths.PathSet, name: str) -> paths.PathSet:
    """The free-field counterpart of ``ps`` (see the module docstring)."""
    if name in ('room', 'room-moved'):
        return pathsets.builtin('freefield')
    onset = ps.direct_delays()
    prim, sec = np.zeros_like(ps.primary), np.zeros_like(ps.secondary)
    for arr, h, on in ((prim, ps.primary, onset['primary']),
                       (sec, ps.secondary, onset['secondary'])):
        for idx in np.ndindex(on.shape):
            arr[idx + (int(on[idx]),)] = np.sqrt(np.sum(h[idx] ** 2)) * np.sign(
                h[idx + (int(on[idx]),)])
    return paths.PathSet(prim, sec, ps.fs, dict(ps.meta, name=f'{ps.name} (free field)'))


def compute(lengths, n: int, seed: int = 0, progress: bool = True, paths_name: str = 'room',
            channel: int = 0) -> list[dict]:
    ps = pathsets.resolve(paths_name)
    if not 0 <= channel < ps.K:
        raise ValueError(f'fig4: channel {channel + 1} out of range 1..{ps.K} for path set '
                         f'{ps.name!r}')
    cases = {'reverberant': ps.channel(channel),
             'freefield': free_field_of(ps, str(paths_name)).channel(channel)}
    rows = []
    for L in progress_bar(lengths, desc='fig4: sweep of L', disable=not progress):
        row = {'L': int(L)}
        for case, ps in cases.items():
            eps, dpow = theory.eq10_modeling_error(ps.primary[0, 0], ps.secondary[0, 0], L)
            row[f'theory_{case}_db'] = float(db(eps / dpow))
            row[f'sim_{case}_db'] = float(db(theory.simulated_modeling_error(ps, L, n, seed)))
        rows.append(row)
    return rows


def run(out: str | pathlib.Path, quick: bool = False, seed: int = 0, paths_name: str = 'room',
        channel: int = 0) -> dict:
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lengths = [16, 64, 128, 256] if quick else list(range(16, 257, 16))
    n = 20_000 if quick else 120_000
    rows = compute(lengths, n, seed, paths_name=paths_name, channel=channel)
    with open(out / 'fig4.csv', 'w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (r[k] if k == 'L' else f'{r[k]:.3f}') for k in COLUMNS})
    _plot(rows, out / 'fig4.png', f'{paths_name}, channel {channel + 1}')
    gap = max(abs(r[f'theory_{c}_db'] - r[f'sim_{c}_db']) for r in rows
              for c in ('reverberant', 'freefield'))
    summary = {'rows': rows, 'max_theory_sim_gap_db': gap, 'samples_per_simulation': n,
               'seed': seed, 'db_floor': float(db(0.0)), 'paths': str(paths_name),
               'channel': channel + 1}
    (out / 'fig4_summary.json').write_text(json.dumps(summary, indent=2))
    return summary


def _plot(rows, png, what: str = ''):
    from ..plotting import pyplot
    plt = pyplot()

    L = [r['L'] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(L, [r['theory_reverberant_db'] for r in rows], 'b-', label='theory, reverberant')
    ax.plot(L, [r['sim_reverberant_db'] for r in rows], 'bo', mfc='none',
            label='simulation, reverberant')
    ax.plot(L, [r['theory_freefield_db'] for r in rows], 'r-', label='theory, free field')
    ax.plot(L, [r['sim_freefield_db'] for r in rows], 'rs', mfc='none',
            label='simulation, free field')
    ax.set_xlabel('controller length L (taps)')
    ax.set_ylabel('modeling error eps / (p^T R_P p) (dB)')
    ax.set_title('Fig. 4: prefiltering modeling error of the Fx Wiener solution'
                 + (f' ({what})' if what else ''), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
