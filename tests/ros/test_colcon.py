"""The colcon workspace builds the ament_python packages (what `ros2 run` needs)."""

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_colcon_build(tmp_path):
    colcon = shutil.which('colcon') or str(pathlib.Path(sys.executable).parent / 'colcon')
    if not pathlib.Path(colcon).exists():
        pytest.fail('colcon is not installed in the venv (requirements.txt pins it)')
    env = dict(os.environ, AMENT_PREFIX_PATH=str(pathlib.Path(sys.prefix)))
    out = subprocess.run(
        [colcon, '--log-base', str(tmp_path / 'log'), 'build', '--base-paths',
         str(ROOT / 'ros_ws' / 'src'), '--build-base', str(tmp_path / 'build'),
         '--install-base', str(tmp_path / 'install')],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    assert '3 packages finished' in out.stdout
    for pkg in ('anc_core', 'anc_sim_node', 'anc_controller_node'):
        share = tmp_path / 'install' / pkg / 'share' / pkg / 'package.xml'
        assert share.exists(), pkg
    assert (tmp_path / 'install' / 'anc_core' / 'lib' / 'anc_core' / 'anc').exists()
