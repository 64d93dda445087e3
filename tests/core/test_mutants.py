"""Named mutants: deliberate bugs that the suite once let through (or nearly), kept as
regression cases. Each is put into a copy of its package (never the tree under test),
and the tests that must catch it run on that copy in a subprocess: they must fail.

A mutant whose original text is no longer in its file fails here too: whoever changes
that code moves the mutant with it (``make mutate`` is the broad campaign; these are the
cases that must stay killed)."""

from __future__ import annotations

import concurrent.futures
import os
import pathlib
import shutil
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]

# name: (file, original, mutated, the tests that must fail on it)
MUTANTS = {
    'c_fxlms cross-microphone term sign': (
        'anc_core/anc_core/kernels.py',
        'm * e[k + 1, off + n], ((k + 1) * K + l) * R + r, jf, L)',
        '-m * e[k + 1, off + n], ((k + 1) * K + l) * R + r, jf, L)',
        ['tests/core/test_controllers.py::test_matches_textbook_numpy_loop'
         '[0.0-32-c_fxlms]']),
    'leakage grows the weights': (
        'anc_core/anc_core/kernels.py',
        'scale = 1.0 - m * leak * (power[K, l, 0] if normalized else 1.0)',
        'scale = 1.0 + m * leak * (power[K, l, 0] if normalized else 1.0)',
        ['tests/core/test_controllers.py::test_leakage_decays_the_weights_where_the_error_is_'
         'zero']),
    'runtime NaN/Inf drive check off': (
        'anc_core/anc_core/runtime.py',
        '        if not np.all(np.isfinite(u)):\n            reason = \'controller output',
        '        if False:\n            reason = \'controller output',
        ['tests/core/test_runtime.py::test_guard_trip_on_nan_output_does_not_crash']),
    'guard slow criterion off': (
        'anc_core/anc_core/runtime.py',
        'if self.louder_frames * self.s.period_s >= self.guard.louder_s:',
        'if False:',
        ['tests/core/test_runtime.py::test_guard_slow_criterion_catches_a_steady_6_db_too_'
         'loud']),
    'bag chunk CRC check skipped': (
        'anc_bringup/anc_bringup/bag/checks.py',
        'records = breakup_chunk(plain, validate_crc=True)',
        'records = breakup_chunk(plain, validate_crc=False)',
        ['tests/core/test_bag_integrity.py::test_a_chunk_whose_stored_crc_is_wrong_is_refused_'
         'when_read']),
    'bag data-section CRC check at open skipped': (
        'anc_bringup/anc_bringup/bag/read.py',
        'if self.data_crc and crc_up_to(self._fh, self.data_end) != self.data_crc:',
        'if False:',
        ['tests/core/test_bag_integrity.py::test_a_wrong_data_section_crc_is_refused_at_open']),
}


def _mutated_copy(tmp: pathlib.Path, rel: str, old: str, new: str) -> pathlib.Path:
    """A copy of the package holding ``rel`` with the one change; returns the path entry."""
    rel_path = pathlib.Path(rel)
    pkg = ROOT / rel_path.parts[0] / rel_path.parts[1]  # e.g. anc_core/anc_core
    dst = tmp / 'site' / pkg.name
    # with the compiled caches (numba's are valid while a source file's stamp is
    # unchanged: only the mutated file's kernels compile again)
    shutil.copytree(pkg, dst)
    f = dst / pathlib.Path(*rel_path.parts[2:])
    text = f.read_text()
    assert text.count(old) == 1, f'{rel}: the mutant\'s original text is not there once: ' \
        f'{old!r} (move the mutant with the code)'
    f.write_text(text.replace(old, new))
    return tmp / 'site'


def _survives(name: str, tmp: pathlib.Path) -> str:
    """'' if the mutant is killed, else why not."""
    rel, old, new, tests = MUTANTS[name]
    site = _mutated_copy(tmp, rel, old, new)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(site), os.environ.get('PYTHONPATH', '')]))
    env.pop('NUMBA_CACHE_DIR', None)  # the copy's own caches
    pkg = pathlib.Path(rel).parts[1]
    where = subprocess.run([sys.executable, '-c', f'import {pkg}; print({pkg}.__file__)'],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    if not where.stdout.strip().startswith(str(site)):
        return f'{name}: the copy was not the one imported: {where.stdout + where.stderr}'
    run = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-x', '-p', 'no:cacheprovider',
                          *tests], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    out = run.stdout + run.stderr
    # 1: tests ran and failed (2-5: interrupted, internal error, usage, none collected)
    if run.returncode != 1 or ' failed' not in out:
        return f'mutant {name!r} survived (rc {run.returncode}):\n{out[-3000:]}'
    return ''


def test_every_named_mutant_is_killed(tmp_path):
    # two at a time: each is mostly a subprocess compiling and testing on one core
    names = list(MUTANTS)
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        why = list(ex.map(lambda i: _survives(names[i], tmp_path / f'm{i}'),
                          range(len(names))))
    assert not any(why), '\n\n'.join(w for w in why if w)
