"""The core must import with every ROS package blocked."""

import pathlib
import subprocess
import sys

import anc_core

CORE = pathlib.Path(anc_core.__file__).parent

BLOCK = """
import sys, pkgutil, importlib
for name in ('rclpy', 'std_msgs', 'sensor_msgs', 'rosgraph_msgs', 'diagnostic_msgs',
             'builtin_interfaces', 'rosidl_runtime_py'):
    sys.modules[name] = None  # any import of these raises ImportError
import anc_core
mods = [m.name for m in pkgutil.walk_packages(anc_core.__path__, 'anc_core.')]
for m in mods:
    importlib.import_module(m)
print(len(mods))
"""


def test_every_core_module_imports_without_ros():
    out = subprocess.run([sys.executable, '-c', BLOCK], capture_output=True, text=True,
                         check=False)
    assert out.returncode == 0, out.stderr
    n_modules = len([p for p in CORE.rglob('*.py') if p.name != '__init__.py'])
    assert int(out.stdout.strip()) >= n_modules


def test_the_core_never_imports_the_ros_side_and_its_cli_works_without_it():
    import ast
    for f in CORE.rglob('*.py'):
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ''] if isinstance(node, ast.ImportFrom) else []
            assert not any(n.split('.')[0] == 'anc_bringup' for n in names), f
    code = BLOCK.split('import anc_core')[0] + (
        "sys.modules['anc_bringup'] = None\n"
        "from anc_core import cli\n"
        "p = cli.build_parser()\n"
        "print(sorted(p._subparsers._group_actions[0].choices))\n")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=False)
    assert out.returncode == 0, out.stderr
    assert "'run'" in out.stdout and "'launch'" not in out.stdout
