"""The graph with saturating loudspeakers: the simulator plays the curve it announces on
/anc/config, the controller knows it (known-plant model), and the lockstep session equals
the offline engine on the same curve; a bad curve stops the simulator with its reason."""

import json
import subprocess
import sys

import numpy as np

from anc_core import engine, metrics, pathsets, plant
from anc_core.controllers import ControllerConfig
from anc_core.session import SessionConfig

from .graph import env, graph, json_lines, stop


def test_lockstep_oracle_inverse_through_the_curve_equals_offline(tmp_path):
    save = tmp_path / 'session.npz'
    with graph({'seconds': 4.0, 'seed': 3, 'loudspeaker': 'sef:3', 'save': str(save)},
               {'algorithm': 'oracle_inverse'}) as (c, s):
        rc = s.wait(180)
        sim_out = s.stdout.read()
        stop(c)
    assert rc == 0, sim_out
    z = np.load(save)
    cfg = SessionConfig.from_json(str(z['config']))
    assert cfg.loudspeaker == 'sef:3' and cfg.loudspeaker_u_ref > 0
    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', z['x'].shape[1], 3, -40.0)
    res = engine.run(ps, 'oracle_inverse', sig, ControllerConfig(), frame_size=32,
                     loudspeaker='sef:3')
    assert cfg.loudspeaker_u_ref == res.loudspeaker.u_ref
    rel = np.max(np.abs(z['e'] - res.e)) / np.sqrt(np.mean(res.e ** 2))
    assert rel < 1e-4, rel
    assert np.all(metrics.nr_db(z['d'], z['e']) > 5)
    assert json_lines(sim_out, 'nr_db')


def test_a_bad_curve_stops_the_simulator_with_its_reason(tmp_path):
    p = tmp_path / 'p.yaml'
    p.write_text(json.dumps({'anc_sim': {'ros__parameters': {'loudspeaker': 'sef:-2'}}}))
    out = subprocess.run([sys.executable, '-m', 'anc_sim_node.sim_node', '--ros-args',
                          '--params-file', str(p)], env=env(), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode != 0
    assert 'loudspeaker' in out.stdout + out.stderr and '> 0' in out.stdout + out.stderr
