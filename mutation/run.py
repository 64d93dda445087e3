"""``make mutate``: a mutation campaign (cosmic-ray) over the modules whose bugs hurt most.

Each module is a cosmic-ray session of its own (its fast test selection in ``MODULES``),
run in a copy of the tree (cosmic-ray edits the file it mutates in place; the copy's
packages come first on PYTHONPATH, so the tree and its editable install are never
touched). Operators: the ones that make a plausible bug (``KEEP``: + and -, * and /
swapped, comparison boundaries and negations, constants, booleans, and/or, a negated
condition, a unary sign, a loop that never runs). With more mutants than the time allows,
a seeded sample per module runs (``--per-module``), and each module gets an equal share
of the time budget (``--minutes``); the report says how many of how many ran.

Shards: the modules are split over ``--jobs`` workers (one core each), each in its own
copy, so two cores give two at once. The report (``--out``, default
results/mutate/report.md) lists per module: mutants, sampled, killed, survived, and every
survivor with its diff, marked equivalent where ``mutation/equivalent.toml`` says why.

    python mutation/run.py [--jobs 2] [--per-module 40] [--minutes 45] [--only kernels,...]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import pathlib
import random
import re
import shutil
import subprocess
import sys
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PY = sys.executable

# name: (module file, fast tests that should catch its bugs)
MODULES = {
    'kernels': ('anc_core/anc_core/kernels.py',
                ['tests/core/test_controllers.py', 'tests/core/test_plant.py',
                 '-k', 'not wiener_is_the_bound and not reaches_wiener']),
    'runtime': ('anc_core/anc_core/runtime.py',
                ['tests/core/test_runtime.py',
                 'tests/core/test_identify.py::test_a_swap_keeps_the_identified_model']),
    'simruntime': ('anc_core/anc_core/simruntime.py',
                   ['tests/core/test_simruntime.py',
                    'tests/core/test_identify.py::test_every_secondary_change_form']),
    'session': ('anc_core/anc_core/session.py',
                ['tests/core/test_runtime.py', 'tests/core/test_simruntime.py']),
    'codec': ('anc_bringup/anc_bringup/codec.py', ['tests/fuzz/test_fuzz_readers.py']),
    'bagmcap': ('anc_bringup/anc_bringup/bag/checks.py',
                ['tests/core/test_bag_integrity.py', 'tests/fuzz/test_fuzz_bag.py']),
    'bagread': ('anc_bringup/anc_bringup/bag/read.py',
                ['tests/core/test_bag_integrity.py', 'tests/fuzz/test_fuzz_bag.py']),
    'bagrepair': ('anc_bringup/anc_bringup/bag/repair.py',
                  ['tests/core/test_bag_integrity.py', 'tests/fuzz/test_fuzz_bag.py']),
    'bagwrite': ('anc_bringup/anc_bringup/bag/write.py',
                 ['tests/core/test_bag_integrity.py', 'tests/fuzz/test_fuzz_bag.py']),
    'paths': ('anc_core/anc_core/paths.py',
              ['tests/core/test_paths.py', 'tests/core/test_import.py']),
    'checkpoint': ('anc_core/anc_core/checkpoint.py',
                   ['tests/core/test_checkpoint_config.py', 'tests/core/test_decnet.py', '-k',
                    'checkpoint or load or corrupt or config or bounds or scale or fit']),
    'decnet_checkpoint': ('anc_core/anc_core/decnet/checkpoint.py',
                          ['tests/core/test_checkpoint_config.py', 'tests/core/test_decnet.py',
                           '-k', 'checkpoint or load or corrupt or config or bounds or scale '
                                 'or fit']),
    'identify': ('anc_core/anc_core/identify.py',
                 ['tests/core/test_identify.py', '-k',
                  'not decnet_lms and not reaches_the_known and not stale']),
    'estimator': ('anc_core/anc_core/estimator.py',
                  ['tests/core/test_identify.py', '-k',
                   'joint_ls or jointls or lagged or prediction or off_the_frame_path']),
    'pathsets': ('anc_core/anc_core/pathsets.py',
                 ['tests/core/test_paths.py', 'tests/core/test_import.py']),
}

KEEP = re.compile(r'core/(ReplaceBinaryOperator_(Add_Sub|Sub_Add|Mul_Div|Div_Mul)'
                  r'|ReplaceComparisonOperator_(Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Eq_NotEq|NotEq_Eq'
                  r'|Is_IsNot|IsNot_Is|Lt_Gt|Gt_Lt)'
                  r'|NumberReplacer|ReplaceTrueWithFalse|ReplaceFalseWithTrue'
                  r'|ReplaceAndWithOr|ReplaceOrWithAnd|AddNot|ReplaceUnaryOperator_USub_UAdd'
                  r'|ReplaceUnaryOperator_Delete_Not|ZeroIterationForLoop'
                  r'|ReplaceBreakWithContinue)$')


def _copy_tree(dst: pathlib.Path):
    """The tracked files of the working tree (as they are now), with the packages'
    compiled caches (numba's stay valid for every file that is not mutated)."""
    if dst.exists():
        shutil.rmtree(dst)
    files = subprocess.run(['git', 'ls-files', '-co', '--exclude-standard'], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()
    for rel in files:
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)
    for cache in ROOT.glob('anc_*/anc_*/**/__pycache__'):
        shutil.copytree(cache, dst / cache.relative_to(ROOT), dirs_exist_ok=True)


def _env(tree: pathlib.Path) -> dict:
    pkgs = [str(tree / p) for p in ('anc_core', 'anc_bringup', 'anc_sim_node',
                                    'anc_controller_node')]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(pkgs), OMP_NUM_THREADS='1',
               MKL_NUM_THREADS='1', OPENBLAS_NUM_THREADS='1', NUMBA_NUM_THREADS='1')
    env.pop('NUMBA_CACHE_DIR', None)
    return env


def _sample(db: pathlib.Path, per_module: int, seed: int) -> tuple[int, int]:
    """Skip the operators outside KEEP and all but a seeded sample of the rest."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    skip = WorkResult(output=None, test_outcome=None, diff=None,
                      worker_outcome=WorkerOutcome.SKIPPED)
    with use_db(str(db), WorkDB.Mode.open) as wdb:
        items = list(wdb.work_items)
        kept = [it for it in items if all(KEEP.match(m.operator_name) for m in it.mutations)]
        rng = random.Random(seed)
        chosen = set(it.job_id for it in (rng.sample(kept, per_module)
                                          if per_module and len(kept) > per_module else kept))
        drop = [it.job_id for it in items if it.job_id not in chosen]
        if drop:
            wdb.set_multiple_results(drop, skip)
    return len(kept), len(chosen)


def run_module(name: str, tree: pathlib.Path, work: pathlib.Path, per_module: int,
               seed: int, deadline: float) -> dict:
    path, tests = MODULES[name]
    cmd = ' '.join([PY, '-m', 'pytest', '-x', '-q', '-p', 'no:cacheprovider',
                    *[f"'{t}'" if ' ' in t else t for t in tests]])
    # the unmutated tests must pass, and their time sets the mutants' timeout
    t0 = time.monotonic()
    base = subprocess.run(cmd, shell=True, cwd=tree, env=_env(tree), capture_output=True,
                          text=True)
    base_s = time.monotonic() - t0
    row = {'module': name, 'file': path, 'tests': ' '.join(tests), 'baseline_s': round(base_s, 1)}
    if base.returncode != 0:
        return dict(row, error='the tests fail unmutated:\n' + (base.stdout + base.stderr)[-2000:])
    cfg = work / f'{name}.toml'
    db = work / f'{name}.sqlite'
    cfg.write_text(f'[cosmic-ray]\nmodule-path = "{path}"\ntimeout = {max(30.0, 4 * base_s):.0f}\n'
                   f'excluded-modules = []\ntest-command = "{cmd}"\n\n'
                   f'[cosmic-ray.distributor]\nname = "local"\n')
    db.unlink(missing_ok=True)
    subprocess.run([shutil.which('cosmic-ray') or 'cosmic-ray', 'init', str(cfg), str(db)],
                   cwd=tree, env=_env(tree), check=True, capture_output=True)
    total, chosen = _sample(db, per_module, seed)
    row.update(mutants=total, sampled=chosen)
    left = deadline - time.monotonic()
    pristine = (tree / path).read_bytes()
    if left > 0:
        proc = subprocess.Popen([shutil.which('cosmic-ray') or 'cosmic-ray', 'exec', str(cfg),
                                 str(db)], cwd=tree, env=_env(tree), start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            proc.wait(timeout=left)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)  # cosmic-ray and the test run of its current mutant
            proc.wait()
            row['stopped'] = 'time budget spent'
        finally:
            # a run stopped mid-mutant leaves the mutant in the file: never in the next
            # module's tree
            (tree / path).write_bytes(pristine)
    row.update(_results(db))
    return row


def _results(db: pathlib.Path) -> dict:
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    killed, survivors, ran, incompetent = 0, [], 0, 0
    with use_db(str(db), WorkDB.Mode.open) as wdb:
        for item, res in wdb.completed_work_items:
            if res.worker_outcome == WorkerOutcome.SKIPPED:
                continue
            ran += 1
            m = item.mutations[0]
            if res.test_outcome == TestOutcome.SURVIVED:
                survivors.append({'line': m.start_pos[0], 'operator': m.operator_name,
                                  'occurrence': m.occurrence, 'diff': res.diff or ''})
            elif res.test_outcome == TestOutcome.INCOMPETENT:
                incompetent += 1  # the mutant does not even import: counts as killed
                killed += 1
            else:
                killed += 1  # failed tests, or a timeout
    return {'ran': ran, 'killed': killed, 'survived': len(survivors),
            'incompetent': incompetent, 'survivors': survivors}


def _equivalents() -> dict:
    f = ROOT / 'mutation' / 'equivalent.toml'
    if not f.exists():
        return {}
    return tomllib.loads(f.read_text()).get('equivalent', {})


def _key(module: str, s: dict) -> str:
    return f"{module}:{s['line']}:{s['operator']}:{s['occurrence']}"


def report(rows: list[dict], out: pathlib.Path, elapsed_s: float, args) -> float:
    eq = _equivalents()
    lines = ['# Mutation testing report', '',
             f'`python mutation/run.py --jobs {args.jobs} --per-module {args.per_module} '
             f'--minutes {args.minutes:g} --seed {args.seed}` (cosmic-ray), '
             f'{elapsed_s / 60:.1f} min.', '',
             '| module | tests | mutants (kept operators) | ran | killed | equivalent | '
             'survived | killed % (of non-equivalent) |', '|---|---|---|---|---|---|---|---|']
    tk = tn = 0
    detail = []
    for r in rows:
        if 'error' in r:
            lines.append(f"| {r['module']} | `{r['tests']}` | - | - | - | - | - | error |")
            detail += [f"## {r['module']}: error", '', '```', r['error'], '```', '']
            continue
        equiv = [s for s in r['survivors'] if _key(r['module'], s) in eq]
        live = [s for s in r['survivors'] if _key(r['module'], s) not in eq]
        n = r['ran'] - len(equiv)
        pct = 100.0 * r['killed'] / n if n else float('nan')
        stop = f" ({r['stopped']})" if 'stopped' in r else ''
        tk += r['killed']
        tn += n
        lines.append(f"| {r['module']} | `{r['tests']}` | {r['mutants']} (sampled "
                     f"{r['sampled']}) | {r['ran']} | {r['killed']} | {len(equiv)} | "
                     f"{len(live)} | {pct:.0f} %{stop} |")
        if r['survivors']:
            detail += [f"## {r['module']} ({r['file']}): survivors", '']
            for s in r['survivors']:
                why = eq.get(_key(r['module'], s))
                detail += [f"- `{_key(r['module'], s)}`" +
                           (f' — equivalent: {why}' if why else ' — **live**'),
                           '', '```diff', s['diff'].strip(), '```', '']
    total = 100.0 * tk / tn if tn else float('nan')
    lines += ['', f'**Killed: {tk} of {tn} non-equivalent mutants run ({total:.1f} %).**', '']
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text('\n'.join(lines + detail) + '\n')
    (out.with_suffix('.json')).write_text(json.dumps(rows, indent=1))
    return total


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--jobs', type=int, default=2)
    p.add_argument('--per-module', type=int, default=40,
                   help='mutants sampled per module (0 = all)')
    p.add_argument('--minutes', type=float, default=45.0, help='time budget, all shards')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--only', default='', help='comma-separated modules (default: all)')
    p.add_argument('--out', default=str(ROOT / 'results' / 'mutate' / 'report.md'))
    a = p.parse_args(argv)
    names = [n for n in (a.only.split(',') if a.only else MODULES) if n]
    bad = [n for n in names if n not in MODULES]
    if bad:
        p.error(f'unknown module(s) {bad}; valid: {", ".join(MODULES)}')
    work = ROOT / '.mutate'
    work.mkdir(exist_ok=True)
    t0 = time.monotonic()
    deadline = t0 + 60 * a.minutes
    shards = [names[i::a.jobs] for i in range(a.jobs)]
    trees = []
    for i in range(len(shards)):
        trees.append(work / f'tree{i}')
        _copy_tree(trees[-1])

    def shard(i):
        out = []
        for j, name in enumerate(shards[i]):
            # the shard's time left, shared equally among its modules still to run
            now = time.monotonic()
            until = now + (deadline - now) / (len(shards[i]) - j)
            print(f'mutate: {name} ...', file=sys.stderr, flush=True)
            out.append(run_module(name, trees[i], work, a.per_module, a.seed, until))
            r = out[-1]
            err = ' ' + r['error'][:200] if 'error' in r else ''
            print(f"mutate: {name}: {r.get('killed', '-')} killed of {r.get('ran', '-')} run, "
                  f"{r.get('survived', '-')} survived{err}", file=sys.stderr, flush=True)
        return out

    with cf.ThreadPoolExecutor(a.jobs) as ex:
        rows = [r for part in ex.map(shard, range(len(shards))) for r in part]
    rows.sort(key=lambda r: names.index(r['module']))
    total = report(rows, pathlib.Path(a.out), time.monotonic() - t0, a)
    print(f'mutate: report in {a.out}: {total:.1f} % killed', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
