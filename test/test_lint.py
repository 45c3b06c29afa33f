"""Code style, as ament_flake8 checks it in a ROS build: 99 columns, the project's setup.cfg."""

from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_flake8():
    try:
        import flake8  # noqa: F401
    except ImportError:
        pytest.skip('flake8 is not installed (pip install .[test])')
    paths = [str(ROOT / p) for p in ('kc_ros', 'test', 'bench', 'setup.py', 'conftest.py')
             if (ROOT / p).exists()]
    result = subprocess.run([sys.executable, '-m', 'flake8', '--config', str(ROOT / 'setup.cfg'),
                             *paths], capture_output=True, text=True)
    assert result.returncode == 0, 'flake8 found problems:\n' + result.stdout + result.stderr
