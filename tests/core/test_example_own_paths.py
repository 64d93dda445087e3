"""examples/own_paths: the synthetic measurement imports, and the baselines work on it at
their defaults."""

import importlib.util
import pathlib

import numpy as np

from anc_core import cli, engine, metrics, paths, plant
from anc_core.controllers import ControllerConfig

EXAMPLE = pathlib.Path(__file__).parents[2] / 'examples' / 'own_paths'


def test_example_measurement_imports_and_controls(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location('make_measurement',
                                                  EXAMPLE / 'make_measurement.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(['--out', str(tmp_path / 'm'), '--length', '1024']) == 0
    m = tmp_path / 'm'
    out = tmp_path / 'cabin.npz'
    assert cli.main(['paths', 'import', '--out', str(out), '--fs', '2000', '--Lp', '128',
                     '--Ls', '32', '--primary', str(m / 'engine.wav'), '--secondary',
                     str(m / 'speaker1.wav'), str(m / 'speaker2.wav'), '--mics', '0,1',
                     '--trim-common-delay']) == 0
    ps = paths.load(out)
    assert ps.K == 2 and ps.R == 1 and ps.meta['kind'] == 'measured'
    d = ps.direct_delays()
    assert d['primary'].min() > d['secondary'].max()  # causal, as the importer checks
    assert d['secondary'].min() == 0  # the common latency is gone
    sig = plant.make_signals(ps, 'white', 20_000, seed=0)
    wiener = engine.run(ps, 'wiener', sig, ControllerConfig())
    bound = np.mean(metrics.nr_db(wiener.d, wiener.e))
    for alg in ('dc_fxlms', 'c_fxlms'):
        res = engine.run(ps, alg, sig, ControllerConfig())
        assert np.mean(metrics.nr_db(res.d, res.e)) > bound - 8, alg
