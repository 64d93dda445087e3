"""Studies at scale: ``anc sweep SPEC.yaml --out DIR`` over path sets, controllers, steps,
noises and seeds, on local worker processes or a Dask cluster.

Spec (YAML)::

    axes:              # the product of these lists is the set of cells
      paths: [room, freefield]
      algorithm: [dc_fxlms, c_fxlms]
      mu: [0.001, 0.002]
      seed: [0, 1, 2]
    fixed:             # the same for every cell
      noise: white
      seconds: 10
    record: [emse_curve]   # optional extras per row

Each cell is one offline engine run (``engine.run``, the code of ``anc run``), identified
by the SHA-256 of its full configuration and of its path set's content. Every finished cell
is journalled at once (``DIR/cells/ID.json``, written atomically), and
``DIR/results.parquet`` (one row per cell, tidy columns) is rewritten from the journal as
cells finish and at the end; ``DIR/sweep.json`` holds the spec and the versions. A sweep
run again on the same DIR skips every cell already journalled (resume), so an interrupted
sweep continues where it stopped and nothing done is lost. A failing cell is recorded
with its error and does not stop the sweep. Models (DecNet, Deep MANC) are prepared once
per path set before the cells that need them (in the model cache, which a cluster's
workers must share).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import pathlib
import time

import numpy as np

from . import controllers, engine, loudspeaker, metrics, noise, paths, pathsets, plant
from .controllers import ControllerConfig

AXES = {  # name: (type, check, default)
    'paths': (str, None, 'room'),
    'algorithm': (str, None, 'c_fxlms'),
    'mu': (float, lambda v: v is None or (math.isfinite(v) and v >= 0), None),
    'L': (int, lambda v: 1 <= v <= 4096, 160),
    'normalized': (bool, None, False),
    'leakage': (float, lambda v: v is None or 0 <= v < 1, None),
    'tau': (int, lambda v: v is None or 0 <= v <= 4096, None),
    'adapt_band': (str, None, ''),
    'noise': (str, None, 'white'),
    'eta_db': (float, lambda v: -200 <= v <= 0, -40.0),
    'seconds': (float, lambda v: 0 < v <= 86400, 10.0),
    'frame_size': (int, lambda v: 1 <= v <= 4096, 1),
    'seed': (int, lambda v: 0 <= v < 2 ** 32, 0),
    # the controller's secondary-path model (paths | identify | a path-set spec) and the
    # plant's secondary-path change (plant.CHANGE_FORMS): cells with either run the
    # graph's runtime (engine.run_guarded) at their frame size
    'secondary_model': (str, None, 'paths'),
    'secondary_change': (str, None, ''),
    # the plant's loudspeakers (anc_core.loudspeaker spec; '' = linear): known to the
    # controller with the secondary model 'paths'
    'loudspeaker': (str, None, ''),
    # decoupled controllers: the decoupler's target and the LMS update ('' = defaults)
    'decnet_target': (str, lambda v: v in ('', 'delay', 'crosstalk', 'allpass', 'equalize',
                                           'auto'), ''),
    'decnet_update': (str, lambda v: v in ('', 'delay', 'decoupled', 'diagonal'), ''),
}
# axes added after sweeps existed: at their default they stay out of the cell id, so that
# a sweep directory written before them resumes without recomputing its cells
LATER_AXES = ('secondary_model', 'secondary_change', 'loudspeaker', 'decnet_target',
              'decnet_update')
RECORD = ('emse_curve',)
CURVE_POINTS = 200  # decimated EMSE curve per row (record: [emse_curve])


class SweepError(ValueError):
    """A malformed spec or sweep directory."""


@dataclasses.dataclass(frozen=True)
class Spec:
    axes: dict
    fixed: dict
    record: tuple = ()

    @classmethod
    def load(cls, path) -> Spec:
        import yaml

        p = pathlib.Path(path)
        try:
            d = yaml.safe_load(p.read_text())
        except OSError as exc:
            raise SweepError(f'{p}: cannot read the spec ({exc.strerror})') from None
        except yaml.YAMLError as exc:
            raise SweepError(f'{p}: not valid YAML ({exc})') from None
        return cls.from_dict(d, str(p))

    @classmethod
    def from_dict(cls, d, where: str = 'spec') -> Spec:
        if not isinstance(d, dict):
            raise SweepError(f'{where}: must be a mapping with axes (and fixed, record)')
        unknown = set(d) - {'axes', 'fixed', 'record'}
        if unknown:
            raise SweepError(f'{where}: unknown key(s) {sorted(unknown)}; use axes, fixed, '
                             f'record')
        axes = d.get('axes') or {}
        fixed = d.get('fixed') or {}
        if not isinstance(axes, dict) or not isinstance(fixed, dict):
            raise SweepError(f'{where}: axes and fixed must be mappings')
        for name in (*axes, *fixed):
            if name not in AXES:
                raise SweepError(f'{where}: unknown axis {name!r}; known: '
                                 f'{", ".join(AXES)}')
        both = set(axes) & set(fixed)
        if both:
            raise SweepError(f'{where}: {sorted(both)} both an axis and fixed')
        clean_axes = {}
        for name, vals in axes.items():
            if not isinstance(vals, list):
                vals = [vals]
            if not vals:
                raise SweepError(f'{where}: axis {name!r} is empty: the product has no cell')
            clean_axes[name] = [_value(name, v, where) for v in vals]
        clean_fixed = {k: _value(k, v, where) for k, v in fixed.items()}
        record = d.get('record') or []
        if not isinstance(record, list) or any(r not in RECORD for r in record):
            raise SweepError(f'{where}: record must be a list of {", ".join(RECORD)}')
        spec = cls(clean_axes, clean_fixed, tuple(record))
        for alg in spec.values('algorithm'):
            if alg not in controllers.REGISTRY:
                raise SweepError(f'{where}: unknown algorithm {alg!r}; valid: '
                                 f'{", ".join(controllers.available())}')
        for kind in spec.values('noise'):
            if not (kind in ('white', 'car', 'tonal') or kind.startswith('wav:')):
                raise SweepError(f'{where}: unknown noise {kind!r}; use one of '
                                 f'{", ".join(noise.KINDS)}')
        for m in spec.values('secondary_model'):
            if m not in ('paths', 'identify'):
                try:
                    pathsets.resolve(m)
                except paths.PathSetError as exc:
                    raise SweepError(f'{where}: secondary_model {m!r}: paths, identify or a '
                                     f'path set ({exc})') from None
        for ls in spec.values('loudspeaker'):
            try:
                loudspeaker.parse(ls)
            except loudspeaker.LoudspeakerError as exc:
                raise SweepError(f'{where}: {exc}') from None
        for ch in spec.values('secondary_change'):
            for p in spec.values('paths'):
                try:
                    plant.parse_secondary_change(ch, pathsets.resolve(p))
                except ValueError as exc:
                    raise SweepError(f'{where}: {exc}') from None
        return spec

    def values(self, name: str) -> list:
        """Every value ``name`` takes in the cells (an axis, fixed, or the default)."""
        if name in self.axes:
            return list(self.axes[name])
        return [self.fixed.get(name, AXES[name][2])]

    def size(self) -> int:
        return math.prod(len(v) for v in self.axes.values())

    def cells(self):
        base = {k: v[2] for k, v in AXES.items()}
        base.update(self.fixed)
        names = list(self.axes)
        for combo in itertools.product(*(self.axes[n] for n in names)):
            yield {**base, **dict(zip(names, combo, strict=True))}

    def as_dict(self) -> dict:
        return {'axes': self.axes, 'fixed': self.fixed, 'record': list(self.record)}


def _value(name: str, v, where: str):
    typ, check, _ = AXES[name]
    if v is None and name in ('mu', 'leakage', 'tau'):
        return None
    try:
        if typ is bool:
            if not isinstance(v, bool):
                raise TypeError
            out = v
        elif typ is int:
            if isinstance(v, bool) or int(v) != v:
                raise TypeError
            out = int(v)
        elif typ is float:
            if isinstance(v, bool):
                raise TypeError
            out = float(v)
        else:
            if not isinstance(v, str):
                raise TypeError
            out = v
    except (TypeError, ValueError):
        raise SweepError(f'{where}: {name} = {v!r} is not a {typ.__name__}') from None
    if check is not None and not check(out):
        raise SweepError(f'{where}: {name} = {v!r} is out of range')
    return out


def cell_id(cell: dict, digest: str) -> str:
    cell = {k: v for k, v in cell.items()
            if not (k in LATER_AXES and v == AXES[k][2])}
    blob = json.dumps({**cell, 'paths_sha256': digest}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _cfg(cell: dict) -> ControllerConfig:
    return ControllerConfig(L=cell['L'], mu=cell['mu'], normalized=cell['normalized'],
                            leakage=cell['leakage'], tau=cell['tau'],
                            adapt_band=cell['adapt_band'],
                            decnet_target=cell.get('decnet_target', ''),
                            decnet_update=cell.get('decnet_update', ''))


def run_cell(cell: dict, record: tuple = ()) -> dict:
    """One cell: an offline engine run; returns its row (an error is a row too)."""
    t0 = time.perf_counter()
    row = {k: cell[k] for k in AXES}
    try:
        ps = pathsets.resolve(cell['paths'])
        n = int(round(cell['seconds'] * ps.fs))
        eta = -np.inf if cell['eta_db'] <= -200 else cell['eta_db']
        sig = plant.make_signals(ps, cell['noise'], n, cell['seed'], eta)
        with np.errstate(all='ignore'):
            if cell['secondary_model'] != 'paths' or cell['secondary_change']:
                res, _ = engine.run_guarded(ps, cell['algorithm'], sig, _cfg(cell),
                                            frame_size=cell['frame_size'],
                                            secondary_model=cell['secondary_model'],
                                            secondary_change=cell['secondary_change'],
                                            loudspeaker=cell['loudspeaker'])
            else:
                res = engine.run(ps, cell['algorithm'], sig, _cfg(cell),
                                 frame_size=cell['frame_size'],
                                 loudspeaker=cell['loudspeaker'])
        t, emse = metrics.emse_linear(res.e, res.eta, ps.fs)
        nr = metrics.nr_db(res.d, res.e)
        finite = bool(np.all(np.isfinite(res.e)))
        row.update({
            'paths_sha256': ps.digest(), 'K': ps.K,
            'nr_db': [float(v) for v in nr] if finite else [float('nan')] * ps.K,
            'nr_db_mean': float(np.mean(nr)) if finite else float('nan'),
            'steady_emse_db': float(metrics.steady_state_db(emse)) if finite else
            float('nan'),
            'convergence_time_s': float(metrics.convergence_time(t, emse)) if finite else
            float('nan'),
            'diverged': (not finite) or bool(np.any(nr < 0)),
            'mu_used': float(res.mu), 'leakage_used': float(res.leakage),
            'realtime_factor': float(res.realtime_factor),
            'macs_per_sample': int(res.macs_per_sample), 'error': None})
        if not res.loudspeaker.linear:  # where the drives sat against the curve
            row['loudspeaker_u_ref'] = res.loudspeaker.u_ref
            row.update(res.loudspeaker.drive_ratio(res.u))
        if 'emse_curve' in record:
            step = max(len(emse) // CURVE_POINTS, 1)
            k = len(emse) // step * step
            dec = emse[:k].reshape(-1, step).mean(axis=1)
            row['emse_curve_db'] = [float(v) for v in metrics.db(dec)]
    except Exception as exc:  # a failing cell is a row with its error, not a stop
        row.update({'error': f'{type(exc).__name__}: {exc}', 'diverged': None})
    row['wall_s'] = time.perf_counter() - t0
    return row


def known_curve(cell: dict, ps) -> loudspeaker.Loudspeaker | None:
    """The loudspeaker curve a cell's controller knows (its networks train through it):
    the cell's, at a unit reference, with the known-plant model; else None."""
    ls = loudspeaker.parse(cell.get('loudspeaker', ''))
    if ls.linear or cell.get('secondary_model', 'paths') != 'paths':
        return None
    return engine.resolve_loudspeaker(ls, ps)


def prepare(ps_name: str, algorithm: str, cell: dict) -> str:
    """Train (once, into the shared model cache) what ``algorithm`` needs on ``ps_name``
    (through the cell's loudspeaker curve where its controller knows it)."""
    ps = pathsets.resolve(ps_name)
    cls = controllers.REGISTRY[algorithm]
    cfg = _cfg(cell)
    curve = known_curve(cell, ps)
    if cls.needs_training(cfg, ps, curve):
        cls.prepare(cfg, ps, curve)
        return f'{algorithm} on {ps.name}: prepared'
    return f'{algorithm} on {ps.name}: ready'


def _local_cluster(n: int):
    """n single-threaded worker processes on this machine. The workers' statistical
    profiler is off: it samples every thread's stack every 10 ms, which halved the speed of
    the engine's Python frame loop (measured: decnet_lms at frame 32, 30x against 62-76x
    real time)."""
    import dask
    from dask.distributed import LocalCluster

    with dask.config.set({'distributed.worker.profile.enabled': False}):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                            dashboard_address=None, silence_logs=40,
                            env={'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1',
                                 'NUMBA_NUM_THREADS': '1',
                                 'DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED': 'False',
                                 'DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL': '1s',
                                 'DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL': '2s'})


def parallel_map(fn, items, workers: int | None = None, progress: bool = True,
                 desc: str = '') -> list:
    """[fn(*item) for item in items] on local Dask worker processes (the machinery of
    ``anc sweep``; ``workers`` defaults to the number of cores, 1 runs in this process), in
    the order of ``items``, with a progress bar."""
    from .progress import progress_bar

    items = list(items)
    workers = min(workers or os.cpu_count() or 1, max(len(items), 1))
    if workers <= 1:
        return [fn(*it) for it in progress_bar(items, desc=desc, disable=not progress)]
    from dask.distributed import Client, as_completed

    with _local_cluster(workers) as cluster, Client(cluster) as client:
        futs = [client.submit(fn, *it, pure=False) for it in items]
        where = {f.key: i for i, f in enumerate(futs)}
        out = [None] * len(items)
        for f in progress_bar(as_completed(futs), total=len(futs), desc=desc,
                              disable=not progress):
            out[where[f.key]] = f.result()
    return out


# -- the sweep directory --------------------------------------------------------------------
def _write_atomic(path: pathlib.Path, data: bytes):
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    tmp.write_bytes(data)
    os.replace(tmp, path)


def done_rows(out: pathlib.Path) -> dict[str, dict]:
    rows = {}
    for f in sorted((out / 'cells').glob('*.json')):
        try:
            r = json.loads(f.read_text())
        except (OSError, ValueError):
            continue  # a torn file cannot exist (atomic writes); anything else: redo
        rows[r['cell_id']] = r
    return rows


COLUMNS = [*AXES, 'cell_id', 'paths_sha256', 'K', 'nr_db', 'nr_db_mean', 'steady_emse_db',
           'convergence_time_s', 'diverged', 'mu_used', 'leakage_used', 'realtime_factor',
           'macs_per_sample', 'wall_s', 'error', 'emse_curve_db']


def write_parquet(out: pathlib.Path, rows: list[dict]):
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {c: [r.get(c) for r in rows] for c in COLUMNS}
    table = pa.table(cols)
    tmp = out / f'.results.parquet.{os.getpid()}.tmp'
    pq.write_table(table, tmp)
    os.replace(tmp, out / 'results.parquet')


def read_parquet(out) -> list[dict]:
    import pyarrow.parquet as pq

    f = pathlib.Path(out) / 'results.parquet'
    if not f.is_file():
        raise SweepError(f'{out}: no results.parquet (not a sweep directory?)')
    return pq.read_table(f).to_pylist()


def versions() -> dict:
    import importlib.metadata as md

    out = {}
    for p in ('anc_core', 'numpy', 'scipy', 'numba', 'dask', 'distributed', 'pyarrow'):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            out[p] = None
    return out


def run(spec: Spec, out, workers: int | None = None, scheduler: str | None = None,
        progress: bool = True, flush_s: float = 2.0) -> dict:
    """Run every cell of ``spec`` not yet journalled in ``out``; returns counts."""
    from dask.distributed import Client, as_completed

    from .progress import progress_bar

    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f'--out {out}: exists and is not a directory')
    (out / 'cells').mkdir(parents=True, exist_ok=True)
    meta_f = out / 'sweep.json'
    if meta_f.is_file():
        old = json.loads(meta_f.read_text()).get('spec')
        if old is not None and old != spec.as_dict():
            raise SweepError(f'{out}: holds a sweep of another spec; use another --out')
    _write_atomic(meta_f, json.dumps({'spec': spec.as_dict(), 'versions': versions(),
                                      'cells': spec.size()}, indent=1).encode())
    sets = {}  # each path set resolved once
    for name in spec.values('paths'):
        try:
            sets[name] = pathsets.resolve(name)
        except (paths.PathSetError, ValueError) as exc:
            raise SweepError(f'paths {name!r}: {exc}') from None
    digests = {name: ps.digest() for name, ps in sets.items()}
    todo = []
    done = done_rows(out)
    for c in spec.cells():
        cid = cell_id(c, digests[c['paths']])
        if cid not in done:
            todo.append((cid, c))
    if progress:
        print(f'anc sweep: {spec.size()} cells, {len(done)} done, {len(todo)} to run '
              f'-> {out}', flush=True)
    counts = {'cells': spec.size(), 'skipped': len(done), 'ran': 0, 'failed': 0}
    if not todo:
        write_parquet(out, list(done.values()))
        return counts
    cluster = None
    if scheduler:
        client = Client(scheduler, timeout='20s')
    else:
        n = workers or os.cpu_count() or 1
        cluster = _local_cluster(n)
        client = Client(cluster)
    try:
        need = {}  # (paths, algorithm, noise, tau) -> a cell: models once per path set
        for _, c in todo:
            if c['secondary_model'] == 'identify':
                continue  # its model is measured in the cell (and trained there)
            model = c['paths'] if c['secondary_model'] == 'paths' else c['secondary_model']
            k = (model, c['algorithm'], c['noise'], c['tau'], c.get('loudspeaker', ''))
            ps_model = pathsets.resolve(model)
            if k not in need and controllers.REGISTRY[c['algorithm']].needs_training(
                    _cfg(c), ps_model, known_curve(c, ps_model)):
                need[k] = dict(c, paths=model)
        if need:  # trained before the cells that use them, not once per worker
            prep = [client.submit(prepare, c['paths'], c['algorithm'], c, pure=False)
                    for c in need.values()]
            for msg in client.gather(prep):
                if progress:
                    print(f'anc sweep: {msg}', flush=True)
        futs = {client.submit(run_cell, c, spec.record, pure=False, key=f'cell-{cid}'): cid
                for cid, c in todo}
        bar = progress_bar(total=len(todo), desc='anc sweep', disable=not progress, unit='cell')
        last = time.monotonic()
        for fut in as_completed(futs):
            cid = futs[fut]
            try:
                row = fut.result()
            except Exception as exc:  # the worker died: the cell is a failed row
                row = {**dict(todo)[cid], 'error': f'{type(exc).__name__}: {exc}'}
            row['cell_id'] = cid
            _write_atomic(out / 'cells' / f'{cid}.json', json.dumps(row).encode())
            done[cid] = row
            counts['ran'] += 1
            counts['failed'] += row.get('error') is not None
            bar.update(1)
            bar.set_postfix(failed=counts['failed'],
                            running=sum(1 for f in futs if f.status == 'pending'),
                            refresh=False)
            if time.monotonic() - last > flush_s:
                write_parquet(out, list(done.values()))
                last = time.monotonic()
        bar.close()
        write_parquet(out, list(done.values()))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return counts


# -- the report -----------------------------------------------------------------------------
def report(out, progress: bool = True) -> str:
    """A summary table (mean and spread over seeds per other axes) and two plots."""
    out = pathlib.Path(out)
    rows = read_parquet(out)
    meta = json.loads((out / 'sweep.json').read_text())
    axes = [a for a in meta['spec']['axes'] if a != 'seed']
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[a] for a in axes), []).append(r)
    head = [*axes, 'runs', 'failed', 'diverged', 'NR mean dB', 'NR sd', 'EMSE dB',
            'EMSE sd', 't_conv s']
    lines = []
    for key in sorted(groups, key=lambda k: tuple(str(v) for v in k)):
        g = groups[key]
        ok = [r for r in g if r.get('error') is None and np.isfinite(r['nr_db_mean'])]
        nr = np.array([r['nr_db_mean'] for r in ok])
        em = np.array([r['steady_emse_db'] for r in ok])
        tc = np.array([r['convergence_time_s'] for r in ok])
        lines.append([*(str(v) for v in key), str(len(g)),
                      str(sum(r.get('error') is not None for r in g)),
                      str(sum(bool(r.get('diverged')) for r in g)), _mean(nr), _sd(nr),
                      _mean(em), _sd(em), _mean(tc)])
    widths = [max(len(h), *(len(r[i]) for r in lines)) for i, h in enumerate(head)]
    text = '\n'.join([' '.join(h.ljust(w) for h, w in zip(head, widths, strict=True)),
                      ' '.join('-' * w for w in widths)]
                     + [' '.join(v.ljust(w) for v, w in zip(r, widths, strict=True))
                        for r in lines])
    (out / 'report.txt').write_text(text + '\n')
    _plots(rows, axes, out)
    return text


def _mean(a) -> str:
    return f'{np.mean(a):.2f}' if len(a) else '-'


def _sd(a) -> str:
    return f'{np.std(a):.2f}' if len(a) else '-'


def _plots(rows, axes, out):
    from .plotting import pyplot
    plt = pyplot()

    ok = [r for r in rows if r.get('error') is None and np.isfinite(r['nr_db_mean'])]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    series: dict[tuple, dict[float, list]] = {}
    for r in ok:
        series.setdefault((r['algorithm'], r['paths']), {}).setdefault(
            r['mu_used'], []).append(r['nr_db_mean'])
    for (alg, ps), pts in sorted(series.items()):
        mus = sorted(pts)
        ax.errorbar(mus, [np.mean(pts[m]) for m in mus], [np.std(pts[m]) for m in mus],
                    marker='o', capsize=3, label=f'{alg} / {ps}')
    ax.set_xscale('log')
    ax.set_xlabel('step size mu (as used)')
    ax.set_ylabel('NR, mean over mics (dB)')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'nr_vs_mu.png', dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for alg in sorted({r['algorithm'] for r in ok}):
        sel = [r for r in ok if r['algorithm'] == alg]
        ax.scatter([r['steady_emse_db'] for r in sel], [r['convergence_time_s'] for r in sel],
                   label=alg, s=14)
    ax.set_xlabel('steady-state EMSE (dB)')
    ax.set_ylabel('convergence time (s)')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / 'convergence_vs_emse.png', dpi=110)
    plt.close(fig)


def describe(spec: Spec) -> str:
    dims = ' x '.join(f'{len(v)} {k}' for k, v in spec.axes.items()) or '1'
    return f'{spec.size()} cells ({dims})'

