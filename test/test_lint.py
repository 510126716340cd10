"""Lint, as ROS packages carry it: flake8 (pycodestyle + pyflakes) over the package, tests, benchmarks and
setup.py, with the configuration stated in setup.cfg. Zero findings."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_flake8_finds_nothing():
    done = subprocess.run([sys.executable, "-m", "flake8", "yaw_retuner", "test", "benchmarks", "setup.py"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{done.stdout.count(chr(10))} findings:\n{done.stdout[-6000:]}{done.stderr[-2000:]}"


def test_the_configuration_is_the_stated_one():
    # A finding the configuration must report (so the test cannot pass on an empty or ignored run).
    done = subprocess.run([sys.executable, "-m", "flake8", "--stdin-display-name", "probe.py", "-"],
                          cwd=ROOT, input="import os\nx = 1  # " + "a" * 112 + "\n", capture_output=True,
                          text=True, timeout=60)
    assert "probe.py:1:1: F401" in done.stdout and "probe.py:2:121: E501" in done.stdout, done.stdout + done.stderr
    done = subprocess.run([sys.executable, "-m", "flake8", "--stdin-display-name", "probe.py", "-"],
                          cwd=ROOT, input="x = 1  # " + "a" * 111 + "\n", capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr              # 120 columns are allowed
