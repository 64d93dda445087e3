"""Cost against the channel count: every controller at K = 2, 4 and 8, frames 1 and 32,
fs 2 and 4 kHz, measured side by side in one run (part of ``make bench``).

The sets are the built-in car cabin: ``cabin8`` (K = 8), ``cabin4`` (K = 4) and its
front row (K = 2: the two front seats of cabin4), built at each rate with the same
lengths in time (Lp 128 ms, Ls 32 ms, the controller's L 80 ms: 256 / 64 / 160 taps at
2 kHz, twice that at 4 kHz). DecNet keeps its default D = 32 and H = 512 at both rates.
Each figure is ``engine.run`` over white noise with the controller built beforehand: the
closed loop, the plant's secondary paths included (simulated s per wall s, median of 3,
one BLAS thread). The networks' weights do not change their cost: DecNet is its linear
initialization (no training epochs) and Deep MANC a one-step training, so the table
builds in minutes.
"""

from __future__ import annotations

import os

# One BLAS thread, as in the controller node and anc_core.bench; set before numpy loads.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import contextlib  # noqa: E402
import pathlib  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402

import numpy as np  # noqa: E402

from .. import engine, paths, plant  # noqa: E402
from ..controllers import ControllerConfig  # noqa: E402

ALGORITHMS = ('dc_fxlms', 'c_fxlms', 'inverse_fxlms', 'decnet_lms', 'deep_manc', 'wiener')
KS = (2, 4, 8)
FRAMES = (1, 32)
RATES = (2000, 4000)
# Issue #22's targets at K = 8, fs 2 kHz: (algorithm, frame) -> x real time.
TARGETS = {('decnet_lms', 32): 8.0, ('decnet_lms', 1): 5.0, ('c_fxlms', 1): 150.0}


def cabin_set(K: int, fs: int) -> paths.PathSet:
    """The cabin set with K channels at ``fs``: cabin8, cabin4 or cabin4's front row."""
    from .. import cabin

    if K == 2:
        c4 = cabin.build('cabin4', fs=fs)
        return paths.PathSet(c4.primary[:2], c4.secondary[:2, :2], fs,
                             dict(c4.meta, name='cabin4-front'))
    ps = cabin.build({4: 'cabin4', 8: 'cabin8'}[K], fs=fs)
    return ps


@contextlib.contextmanager
def _untrained_decnet():
    from ..decnet.config import EPOCHS_ENV
    old = os.environ.get(EPOCHS_ENV)
    os.environ[EPOCHS_ENV] = '0'
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(EPOCHS_ENV, None)
        else:
            os.environ[EPOCHS_ENV] = old


def _deep_manc_dir(ps, root: pathlib.Path) -> str:
    from ..deep_manc import train
    tc = train.TrainConfig(epochs=1, steps_per_epoch=1, batch=2, T=256, ctx=256,
                           train_seconds=2.0, val_seconds=1.0, val_batch=2)
    model, info = train.train(ps, train.default_config(ps), tc, noise_kind='white',
                              progress=False)
    return str(train.save(model, info, ps, root / f'dm-{ps.K}-{ps.fs}'))


def measure(ps, alg: str, cfg: ControllerConfig, frame: int, sig_seconds: float,
            repeats: int = 3) -> dict:
    n = int(sig_seconds * ps.fs) // frame * frame
    sig = plant.make_signals(ps, 'white', n, seed=0)
    ctrl = engine.make_controller(alg, ps, cfg, sig.x)
    warm = plant.Signals(sig.x[:, :256], sig.d[:, :256], sig.eta[:, :256])
    engine.run(ps, alg, warm, cfg, frame_size=frame, controller=ctrl)  # compile, warm caches
    walls = []
    for _ in range(repeats):
        ctrl = engine.make_controller(alg, ps, cfg, sig.x)
        walls.append(engine.run(ps, alg, sig, cfg, frame_size=frame, controller=ctrl).wall_s)
    wall = statistics.median(walls)
    return {'rtf': sig_seconds / wall, 'macs': int(ctrl.macs_per_sample()),
            'seconds': sig_seconds}


def run(report: dict, out_dir: str | pathlib.Path = 'results', seconds: float = 2.0,
        algorithms=ALGORITHMS, ks=KS, frames=FRAMES, rates=RATES) -> bool:
    """Measure the table, print it with the targets, plot it; ``report['scale']``."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp, _untrained_decnet():
        for fs in rates:
            for K in ks:
                ps = cabin_set(K, fs)
                L = 160 * fs // 2000
                dm = _deep_manc_dir(ps, pathlib.Path(tmp)) if 'deep_manc' in algorithms \
                    else None
                for alg in algorithms:
                    cfg = ControllerConfig(L=L, model_dir=dm if alg == 'deep_manc' else None)
                    for frame in frames:
                        # A first estimate, then a signal of about 1 s of wall time each
                        # (rtf seconds), within seconds / 4 .. 8 x seconds.
                        r = measure(ps, alg, cfg, frame, seconds / 4)
                        secs = float(np.clip(r['rtf'], seconds / 4, 8 * seconds))
                        if secs > seconds / 4:
                            r = measure(ps, alg, cfg, frame, secs)
                        rows.append({'algorithm': alg, 'K': K, 'fs': fs, 'frame': frame,
                                     'L': L, 'Ls': ps.Ls, 'Lp': ps.Lp, **r})
                        print(f'  {alg:<14} K={K} fs={fs} frame={frame:<2} '
                              f'{r["rtf"]:9.1f}x real time, {r["macs"]:>9} MAC/sample',
                              flush=True)
    ok = _print_table(rows)
    report['scale'] = {'rows': rows, 'targets': {f'{a}@frame{f}': t
                                                  for (a, f), t in TARGETS.items()}}
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot(rows, out / 'bench_scale.png')
    print(f'-> {out / "bench_scale.png"}')
    return ok


def _print_table(rows) -> bool:
    print('cost against K (x real time | MAC per sample), cabin sets, white noise:')
    rates = sorted({r['fs'] for r in rows})
    ks = sorted({r['K'] for r in rows})
    head = ''.join(f'{f"K={k} {fs // 1000} kHz":>13}' for fs in rates for k in ks)
    for frame in sorted({r['frame'] for r in rows}):
        print(f'  {f"frame {frame}":<14}{head}')
        for alg in dict.fromkeys(r['algorithm'] for r in rows):
            cells = []
            for fs in rates:
                for k in ks:
                    m = [r for r in rows if (r['algorithm'], r['K'], r['fs'], r['frame'])
                         == (alg, k, fs, frame)]
                    cells.append(f'{m[0]["rtf"]:>13.1f}' if m else f'{"-":>13}')
            print(f'  {alg:<14}' + ''.join(cells))
    ok = True
    for (alg, frame), target in TARGETS.items():
        m = [r for r in rows if (r['algorithm'], r['K'], r['fs'], r['frame'])
             == (alg, 8, 2000, frame)]
        if not m:
            continue
        met = m[0]['rtf'] >= target
        ok &= met
        print(f'target {alg} K=8 frame {frame} fs 2 kHz >= {target:g}x real time: '
              f'{m[0]["rtf"]:.1f}x ({"met" if met else "NOT met"})')
    return ok


def plot(rows, out: pathlib.Path) -> pathlib.Path:
    from ..plotting import pyplot
    plt = pyplot()
    frames = sorted({r['frame'] for r in rows})
    fig, ax = plt.subplots(1, len(frames) + 1, figsize=(5 * (len(frames) + 1), 4.2))
    for a, frame in zip(ax, frames, strict=False):
        for alg in dict.fromkeys(r['algorithm'] for r in rows):
            for fs, style in ((2000, '-o'), (4000, '--s')):
                m = sorted((r for r in rows if (r['algorithm'], r['fs'], r['frame'])
                            == (alg, fs, frame)), key=lambda r: r['K'])
                if m:
                    a.plot([r['K'] for r in m], [r['rtf'] for r in m], style,
                           label=f'{alg} {fs // 1000} kHz', color=_color(alg))
        a.axhline(1.0, color='k', lw=0.8)
        a.set_yscale('log')
        a.set_xscale('log', base=2)
        a.set_xticks([2, 4, 8], ['2', '4', '8'])
        a.set_xlabel('channels K')
        a.set_ylabel('x real time (one thread)')
        a.set_title(f'frame {frame}')
        a.grid(alpha=0.3, which='both')
    m = {}
    for r in rows:
        if r['fs'] == 2000 and r['frame'] == frames[0]:
            m.setdefault(r['algorithm'], []).append((r['K'], r['macs']))
    for alg, v in m.items():
        v.sort()
        ax[-1].plot([k for k, _ in v], [c for _, c in v], '-o', label=alg, color=_color(alg))
    ax[-1].set_yscale('log')
    ax[-1].set_xscale('log', base=2)
    ax[-1].set_xticks([2, 4, 8], ['2', '4', '8'])
    ax[-1].set_xlabel('channels K')
    ax[-1].set_ylabel('multiply-adds per sample (2 kHz)')
    ax[-1].set_title('arithmetic per sample')
    ax[-1].grid(alpha=0.3, which='both')
    ax[-1].legend(fontsize=7)
    ax[0].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _color(alg: str) -> str:
    return {'dc_fxlms': 'tab:blue', 'c_fxlms': 'tab:orange', 'inverse_fxlms': 'tab:green',
            'decnet_lms': 'tab:red', 'deep_manc': 'tab:purple', 'wiener': 'tab:gray'}.get(
                alg, 'k')


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m anc_core.bench.scale')
    ap.add_argument('--seconds', type=float, default=2.0)
    ap.add_argument('--out', default='results')
    a = ap.parse_args(argv)
    from ..jsonio import write_json
    report = {}
    ok = run(report, a.out, a.seconds)
    write_json(pathlib.Path(a.out) / 'bench_scale.json', report)
    return 0 if ok else 1


if __name__ == '__main__':
    raise SystemExit(main())
