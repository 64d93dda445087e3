"""The colcon workspace builds the ament_python packages (what `ros2 run` needs)."""

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def colcon_build(tmp_path) -> subprocess.CompletedProcess:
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
    return out


def test_colcon_build(tmp_path):
    out = colcon_build(tmp_path)
    assert '5 packages finished' in out.stdout
    for pkg in ('anc_core', 'anc_bringup', 'anc_sim_node', 'anc_controller_node'):
        share = tmp_path / 'install' / pkg / 'share' / pkg / 'package.xml'
        assert share.exists(), pkg
    assert (tmp_path / 'install' / 'anc_core' / 'lib' / 'anc_core' / 'anc').exists()
    for exe in ('anc_record', 'anc_replay'):  # what `ros2 run anc_bringup EXE` runs
        assert (tmp_path / 'install' / 'anc_bringup' / 'lib' / 'anc_bringup' / exe).exists()
    launch = tmp_path / 'install' / 'anc_bringup' / 'share' / 'anc_bringup' / 'launch'
    src = (launch / 'anc_graph.launch.py').read_text()
    compile(src, 'anc_graph.launch.py', 'exec')  # valid Python (launch itself is not here)


def test_colcon_installed_executables_run_a_session(tmp_path, monkeypatch):
    """What `ros2 run` executes: install/<pkg>/lib/<pkg>/<exe>, on the colcon install."""
    import glob

    from .graph import graph, stop

    colcon_build(tmp_path)
    inst = tmp_path / 'install'
    site = glob.glob(str(inst / '*' / 'lib' / 'python3*' / 'site-packages'))
    # restored after the test, whatever the caller had set
    monkeypatch.setenv('PYTHONPATH', os.pathsep.join(site + [os.environ.get('PYTHONPATH', '')]))
    sim_exe = inst / 'anc_sim_node' / 'lib' / 'anc_sim_node' / 'anc_sim'
    ctrl_exe = inst / 'anc_controller_node' / 'lib' / 'anc_controller_node' / 'anc_controller'
    assert sim_exe.exists() and ctrl_exe.exists()
    with graph({'seconds': 2.0}, {'algorithm': 'dc_fxlms'}, sim_cmd=[str(sim_exe)],
               ctrl_cmd=[str(ctrl_exe)]) as (c, s):
        rc = s.wait(180)
        text = s.stdout.read()
        stop(c)
    assert rc == 0, text
    assert 'NR per mic' in text
