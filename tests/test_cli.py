"""``pgat-slam run`` on bad input: a non-zero exit, one clear line, no traceback, and nothing written."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipelines.cli import app

from conftest import interrupt_at, sim_config, write_config

REPO = Path(__file__).resolve().parents[1]


def invoke(*args) -> tuple[int, str]:
    result = CliRunner().invoke(app, ["run", *map(str, args), "--no-progress"])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, " ".join(result.output.split())  # rich wraps long lines


def assert_nothing_written(out: Path) -> None:
    assert not out.exists()
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")] == []


def test_missing_sequence_in_a_real_process(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "pipelines.cli", "run", str(tmp_path / "nowhere"), "-o", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=60, env={**os.environ, "COLUMNS": "300"})
    assert proc.returncode == 2
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0] and "does not exist" in lines[0], lines
    assert_nothing_written(out)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _folder(path: Path, files: dict[str, bytes]) -> Path:
    path.mkdir()
    for name, data in files.items():
        (path / name).write_bytes(data)
    return path


def _gt_rows(seq: Path, n: int) -> str:
    return "".join((seq / "poses.txt").read_text().splitlines(keepends=True)[:n])


def _checkpoint(path: Path, dim: int) -> Path:
    """A tiny P-GAT checkpoint trained (well, initialised) for ``dim``-d descriptors."""
    import torch

    from pgat_slam.learning.training import TrainConfig, save_checkpoint
    from pgat_slam.place.model import PGAT, PGATConfig

    model = PGAT(PGATConfig(descriptor_dim=dim, num_layers=1, num_heads=1, pos_mlp_hidden=[8]))
    save_checkpoint(path, model, TrainConfig(), torch.optim.Adam(model.parameters()), 0, {}, "scancontext")
    return path


def _with_checkpoint(t: Path, config_file: Path) -> Path:
    ckpt = _checkpoint(t / "pgat.pt", 8)
    return _write(t / "c.yaml", config_file.read_text().replace("checkpoint: null", f"checkpoint: {ckpt}"))


# each case: (tmp_path, seq, config_file) -> (CLI arguments, words the error line must hold)
BAD_INPUT = {
    "missing folder": lambda t, s, c: ([t / "nowhere"], "sequence path does not exist"),
    "no scan files": lambda t, s, c: ([_folder(t / "scans", {"a.txt": b"1"})], "no readable scans"),
    "only empty scans": lambda t, s, c: ([_folder(t / "scans", {f"{i}.bin": b"" for i in range(3)}), "-c", c],
                                         "no scan could be registered"),
    "gt row count": lambda t, s, c: ([s, "--gt", _write(t / "gt.txt", _gt_rows(s, 10))],
                                     "ground truth has 10 poses but the sequence has 30 scans"),
    "gt 11 columns": lambda t, s, c: ([s, "--gt", _write(t / "gt.txt", "1 " * 11 + "\n")], "11 columns, expected 12"),
    "gt non-numeric": lambda t, s, c: ([s, "--gt", _write(t / "gt.txt", "1 0 0 x 0 1 0 0 0 0 1 0\n")],
                                       "non-numeric value 'x'"),
    "config unknown key": lambda t, s, c: ([s, "-c", _write(t / "c.yaml", "odometry:\n  data:\n    max_rang: 50\n")],
                                           "unknown configuration key 'odometry.data.max_rang'"),
    "config ill-typed": lambda t, s, c: ([s, "-c", _write(t / "c.yaml", "keynodes:\n  spacing_m: far\n")],
                                         "bad value for 'keynodes.spacing_m'"),
    "unknown detector": lambda t, s, c: ([s, "--detector", "magic"], "unknown detector 'magic'"),
    "checkpoint dims": lambda t, s, c: ([s, "--detector", "pgat", "-c", _with_checkpoint(t, c)],
                                        "trained on 8-d descriptors, got 256-d"),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_fails_cleanly(tmp_path, small_seq, fast_config, case):
    args, words = BAD_INPUT[case](tmp_path, small_seq, fast_config)
    out = tmp_path / "out"
    code, output = invoke(*args, "-o", out)
    assert code == 2, output
    assert output.startswith("error:") and output.count("error:") == 1 and words in output, output
    assert "Traceback" not in output
    assert_nothing_written(out)


def test_existing_output_is_refused_then_replaced(tmp_path, small_seq, fast_config):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("keep me")
    code, output = invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "5")
    assert code == 2 and "output folder exists" in output and "--overwrite" in output
    assert [p.name for p in out.iterdir()] == ["old.txt"]
    code, output = invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "5", "--overwrite")
    assert code == 2 and "not written by pgat-slam" in output  # a folder of the user's is never replaced
    assert [p.name for p in out.iterdir()] == ["old.txt"]
    (out / "old.txt").unlink()  # an empty folder is used as is
    code, output = invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "5")
    assert code == 0, output
    code, output = invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "6", "--overwrite")  # ours: replaced
    assert code == 0, output
    assert json.loads((out / "metrics.json").read_text())["scans"] == 6


def test_corrupt_scan_file_is_reported(tmp_path, small_seq, fast_config):
    broken = tmp_path / "broken"
    shutil.copytree(small_seq, broken)
    (broken / "velodyne" / "000012.bin").write_bytes(b"\x00" * 10)  # not a whole number of float32 x4 points
    code, output = invoke(broken, "-o", tmp_path / "out", "-c", fast_config)
    assert code == 0, output
    assert "scan 12: unreadable scan 000012.bin: not float32 x y z intensity (size 10 bytes is not a multiple of 16)" in output
    events = json.loads((tmp_path / "out" / "metrics.json").read_text())["events"]
    assert [(e["scan"], e["kind"]) for e in events] == [(12, "unreadable"), (12, "too_few_points")]


def test_interrupted_run_exits_130(tmp_path, small_seq, monkeypatch):
    cfg = sim_config()
    cfg.odometry.process = "same"  # scans are read as they are completed (a child process is handed them ahead)
    interrupt_at(monkeypatch, 10)
    code, output = invoke(small_seq, "-o", tmp_path / "out", "-c", write_config(cfg, tmp_path))
    assert code == 130, output
    assert "INTERRUPTED" in output and "scan 10: interrupted by SIGINT" in output
    partial = tmp_path / "out.partial"  # never under the final name
    metrics = json.loads((partial / "metrics.json").read_text())
    assert metrics["complete"] is False and metrics["scans"] == 10
    assert len(np.loadtxt(partial / "seq_odometry_poses_kitti.txt")) == 10 and not (tmp_path / "out").exists()


def test_the_console_reads_a_run_once_into_a_typed_summary():
    """metrics.json's content is read into RunSummary once; the console and the exit code read its fields."""
    from pipelines.cli import _event_lines
    from pipelines.run import LoopCounts, RunSummary, TrajectoryErrors

    metrics = {"sequence": "s", "scans": 10, "keynodes": 3, "out_dir": "o", "complete": False, "interrupted_by": "SIGTERM",
               "trajectories": {"odometry": {"ate_m": 0.5, "rpe_trans_pct": 1.0, "rpe_trans_m": 0.1, "extra": 1}},
               "loops": {"pgat": {"kept": 2, "true": 2, "false": 0, "near": 1, "far": 1, "recall": 0.5,
                                  "max_correction_m": 0.2, "candidates_verified": 7}},
               "events": [{"scan": 4, "kind": "time_gap", "event": "time gap of 1.000 s", "gap_s": 1.0},
                          {"scan": 6, "kind": "unreadable", "event": "unreadable scan x"}],
               "odometry_health": {"trusted": False, "scans": 10, "unrecovered": 1, "recovered": 0,
                                   "failure_records": [{"scan": 5, "why": "step too long", "recovered": False}]}}
    s = RunSummary.from_metrics(metrics)
    assert s.trajectories["odometry"] == TrajectoryErrors(0.5, 1.0, 0.1)
    assert s.loops["pgat"] == LoopCounts(kept=2, max_correction_m=0.2, true=2, false=0, near=1, far=1, recall=0.5)
    assert not s.complete and s.interrupted_by == "SIGTERM" and not s.trusted
    assert "first at scan 5: step too long" in s.odometry_warning
    lines = _event_lines(s.events)
    assert lines[0].startswith("1 time gap in the scan times (worst 1.000 s at scan 4)")
    assert lines[1] == "scan 6: unreadable scan x"
