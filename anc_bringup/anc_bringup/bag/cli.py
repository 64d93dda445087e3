"""The bag commands of ``anc``: ``bag info``, ``bag repair``, ``replay``, ``rerun``, ``analyze``
(parsed by anc_bringup.cli, run here because they need the ROS message types).

Every one of them opens the bag through ``bag.BagReader``, which verifies it (CRCs, summary,
metadata.yaml): a damaged bag is refused with one line naming the file, the place and
``anc bag repair`` (exit 2, no traceback); a tolerated deviation prints ``anc: warning:``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import warnings

import yaml

from .. import bag


def _replay(a, ros_args) -> int:
    params = {'bag': a.bag, 'rate': float(a.rate), 'pace': a.pace, 'loop': bool(a.loop)}
    if a.topics:
        params['topics'] = list(a.topics)
    bag.BagReader(a.bag).close()  # a damaged bag is refused here, before any node starts
    with tempfile.NamedTemporaryFile('w', suffix='.yaml', delete=False) as f:
        yaml.safe_dump({'anc_replay': {'ros__parameters': params}}, f)
    try:
        return subprocess.call([sys.executable, '-m', 'anc_bringup.replay', '--ros-args',
                                '--params-file', f.name, *ros_args])
    except KeyboardInterrupt:
        return 130
    finally:
        os.unlink(f.name)


def _analyze(a) -> int:
    from anc_core import analysis, pathsets
    from anc_core.argtypes import check_out_dir

    from .. import session

    check_out_dir(a.out)  # before the bag is read
    s = session.load(a.bag, progress=True)
    ps = pathsets.resolve(s.config['paths'], fs=s.fs)
    dropped = {t: v for t, v in s.missing.items() if v}
    summ = analysis.analyze(ps, s.fs, s.d, s.e, s.u, a.out, s.algorithms, s.guard_trips,
                            {t: len(v) for t, v in dropped.items()}, wav=a.wav,
                            title=f'{a.bag}',
                            extra={'bag': a.bag, 'config': s.config, 'frames': s.frames,
                                   'self_calibration': s.selfcal})
    print(f'NR overall per mic {summ["nr_db_overall"]} dB, final {summ["nr_db_final"]} dB; '
          f'steady EMSE {summ["emse_steady_db"]} dB; switches '
          f'{[(x["t_s"], x["algorithm"]) for x in summ["algorithm_switches"]]}; '
          f'guard trips {summ["guard_trips"]}; dropped frames {summ["dropped_frames"] or 0}'
          f' -> {a.out}')
    for ev in s.selfcal:  # the controller measured its secondary paths
        rest = ', '.join(f'{k} {v}' for k, v in ev.items() if k not in ('t_s', 'event',
                                                                         'frame'))
        print(f'  {ev["t_s"]:8.2f} s  {ev["event"]}: {rest}')
    return 0


def _show(message, category, filename, lineno, file=None, line=None):
    print(f'anc: warning: {message}', file=sys.stderr)


def run(a, ros_args) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter('always', bag.BagWarning)
        warnings.showwarning = _show
        return _run(a, ros_args)


def _run(a, ros_args) -> int:
    try:
        if a.cmd == 'bag' and a.bag_cmd == 'info':
            from .. import session
            print(bag.info_text(a.bag, session=session.timeline))
        elif a.cmd == 'bag' and a.bag_cmd == 'repair':
            rep = bag.repair(a.bag)
            print(json.dumps(rep, indent=1))
            print(f'anc bag repair: {a.bag}: {rep["action"]}'
                  + ('' if rep['healthy'] else
                     f' ({rep["recovered_messages"]} messages in {rep["recovered_chunks"]} '
                     f'chunks recovered (MCAP chunk records, as anc bag info counts them); '
                     f'{rep["dropped_chunks"]} chunks, '
                     f'{rep["dropped_bytes"]} bytes dropped)'), file=sys.stderr)
        elif a.cmd == 'replay':
            return _replay(a, ros_args)
        elif a.cmd == 'rerun':
            from .. import rerun
            out = a.out or f'{str(a.bag).rstrip("/")}-{a.algorithm}'
            print(json.dumps(rerun.rerun(a.bag, a.algorithm, out, a.controller_config(a),
                                         progress=True)))
        elif a.cmd == 'analyze':
            return _analyze(a)
        return 0
    except bag.BagError as exc:
        print(f'anc: error: {exc}', file=sys.stderr)
        return 2
