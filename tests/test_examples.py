"""The examples run as written (in a subprocess, on the tiny simulated world)."""

import importlib.util
import subprocess
import sys

import numpy as np
import pytest

from pgat_slam import open_sequence
from pgat_slam.metrics import trajectory_metrics

from conftest import REPO


def _run(script: str, *args: str) -> str:
    out = subprocess.run([sys.executable, str(REPO / "examples" / script), *args], capture_output=True, text=True,
                         timeout=600, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_minimal_slam_example(tiny_sequence, capsys):
    """The example keeps true loop closures on the tiny world, the first within the first half of the drive,
    and they reduce the odometry's drift."""
    spec = importlib.util.spec_from_file_location("minimal_slam", REPO / "examples" / "minimal_slam.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    result = example.main(tiny_sequence)
    assert "keynodes" in capsys.readouterr().out
    gt = open_sequence(tiny_sequence).gt_poses[result["scans"]]  # (K, 4, 4) truth at the keynodes
    closures = result["closures"]
    assert len(closures) >= 2
    for c in closures:  # every kept closure joins places that are truly close, and measures their relative pose
        T_true = np.linalg.inv(gt[c.match_id]) @ gt[c.query_id]
        error = np.linalg.norm((np.linalg.inv(T_true) @ c.T_match_query)[:3, 3])
        assert np.linalg.norm(T_true[:3, 3]) < 10.0 and error < 0.3, (c.query_id, c.match_id, error)
    assert result["scans"][min(c.query_id for c in closures)] < len(open_sequence(tiny_sequence)) / 2
    assert trajectory_metrics(gt, result["optimised"])["ate_m"] < trajectory_metrics(gt, result["odometry"])["ate_m"]


def test_custom_encoder_example(tiny_sequence):
    stdout = _run("custom_encoder.py", str(tiny_sequence))
    assert "module and precomputed agree: True" in stdout


@pytest.mark.slow
def test_train_and_evaluate_example():
    stdout = _run("train_and_evaluate.py", "--quick")
    assert "base" in stdout and "pgat" in stdout


def test_demo_pipeline_on_the_tiny_world_keeps_true_closures(tiny_sequence, tmp_path):
    """`demo --tiny` and `examples/open_in_rerun.py` run this pipeline: it keeps only true closures, the first
    accepted within the first half of the drive, and loop closing lowers the ATE below the odometry's."""
    import json

    from pgat_slam.simulation import SimulationConfig
    from pipelines.demo import demo_config
    from pipelines.run import run_sequence

    metrics = run_sequence(open_sequence(tiny_sequence), tmp_path / "out", demo_config(SimulationConfig.tiny()),
                           ["none", "descriptor"], progress=False)
    loops, traj = metrics["loops"]["descriptor"], metrics["trajectories"]
    assert loops["kept"] >= 2 and loops["true"] == loops["kept"] and loops["false"] == 0, loops
    assert traj["descriptor"]["ate_m"] < traj["odometry"]["ate_m"], traj
    candidates = json.loads((tmp_path / "out" / "loop_candidates.json").read_text())["descriptor"]
    first = min(c["query_scan"] for c in candidates if c["accepted"])
    assert first < len(open_sequence(tiny_sequence)) / 2
