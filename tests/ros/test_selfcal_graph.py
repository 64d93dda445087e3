"""The graph with a controller that measures its own secondary paths."""

import numpy as np

from anc_core import engine, metrics, pathsets
from anc_core.identify import IdentifyConfig

from .graph import graph, json_lines, stop


def test_a_controller_that_cannot_read_the_plant_identifies_it(tmp_path):
    """The simulator plays a set file that exists only in its own directory: the controller
    cannot open it, identifies its paths (its default), follows a device latency added
    at 8 s, and the lockstep session equals the same one offline."""
    plant_ps = pathsets.resolve('room~12')
    simdir = tmp_path / 'sim'
    plant_ps.save(simdir / 'plant.npz')
    save = tmp_path / 'session.npz'
    sim = {'paths': 'plant.npz', 'seconds': 14.0, 'seed': 3,
           'secondary_change': 'delay:3@8', 'save': str(save)}
    with graph(sim, {'algorithm': 'c_fxlms', 'identify_seconds': 3.0},
               sim_cwd=simdir) as (c, s):
        rc = s.wait(240)
        sim_out = s.stdout.read()
        ctrl_out = stop(c)
    assert rc == 0, sim_out[-2000:]
    summary = json_lines(ctrl_out, 'anc_controller')[-1]['anc_controller']
    assert summary['secondary_model'] == 'identify'
    assert summary['model'].startswith('identified')
    assert 'identified at frame' in ctrl_out and 'change_detected' in ctrl_out
    z = np.load(save)
    assert np.all(metrics.nr_db(z['d'], z['e']) > 15)
    # the same session offline: the same runtime code, the same seeds
    res, rt = engine.run_guarded(plant_ps, 'c_fxlms', None, frame_size=32,
                                 secondary_model='identify', secondary_change='delay:3@8',
                                 seconds=14.0, seed=3,
                                 identify_cfg=IdentifyConfig(seconds=3.0))
    # start-up, the change, its re-identification and the refined model, at the same frames
    kinds = [(ev.kind, getattr(ev, 'reason', '')) for ev in rt.events
             if ev.kind in ('identified', 'change_detected')]
    assert kinds == [('identified', 'start-up'), ('change_detected', ''),
                     ('identified', 'change'), ('identified', 'refine')]
    frames = [ev.frame for ev in rt.events if ev.kind in ('identified', 'change_detected')]
    assert all(f'at frame {f}:' in ctrl_out for f in frames)
    # the frames on the wire are float32: the graph's model differs in the last bits
    rel = np.max(np.abs(z['e'] - res.e)) / np.sqrt(np.mean(res.e ** 2))
    assert rel < 1e-3, rel
