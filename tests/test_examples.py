"""The examples run as written (in a subprocess, on the tiny simulated world)."""

import subprocess
import sys

import pytest

from conftest import REPO


def _run(script: str, *args: str) -> str:
    out = subprocess.run([sys.executable, str(REPO / "examples" / script), *args], capture_output=True, text=True,
                         timeout=600, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_minimal_slam_example(tiny_sequence):
    stdout = _run("minimal_slam.py", str(tiny_sequence))
    assert "keynodes" in stdout and "loop closures" in stdout


def test_custom_encoder_example(tiny_sequence):
    stdout = _run("custom_encoder.py", str(tiny_sequence))
    assert "module and precomputed agree: True" in stdout


@pytest.mark.slow
def test_train_and_evaluate_example():
    stdout = _run("train_and_evaluate.py", "--quick")
    assert "base" in stdout and "pgat" in stdout
