"""The failure cases a real user hits (issue 14): nothing lost, nothing silent.

Each test is named for its case: output folders (1), mixed formats (3), tracebacks (4), interrupts (5),
reference alignment (6), non-interactive output (7), traceable outputs (8), KITTI layout (11).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import REPO, interrupt_at
from pipelines.cli import app

OUTPUT_MARKER = ".pgat-slam-output"


def invoke(*args, command: str = "run") -> tuple[int, str]:
    """The CLI in-process: (exit code, output). A traceback shows up as an exception other than SystemExit."""
    extra = ["--no-progress"] if command == "run" and "--progress" not in args else []
    result = CliRunner().invoke(app, [command, *map(str, args), *extra])
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.output


def error_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("error:")]


def run_real(args: list[str], tmp_path: Path, prelude: str = "", timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -c PRELUDE; app()``: the CLI in a real process (real signals, stderr not a terminal)."""
    code = textwrap.dedent(prelude) + "\nimport sys\nfrom pipelines.cli import app\nsys.argv = ['pgat-slam', *sys.argv[1:]]\napp()\n"
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    env["OMP_NUM_THREADS"] = "1"
    return subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**env, "PYTHONPATH": str(REPO)})


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------------------------------------------------
# case 1: output folders


def test_case1_overwrite_refuses_a_folder_pgat_slam_did_not_write(tmp_path, small_seq, fast_config):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("keep me")
    code, output = invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "5", "--overwrite")
    assert code == 2 and len(error_lines(output)) == 1, output
    assert "not written by pgat-slam" in output and OUTPUT_MARKER in output
    assert (out / "thesis.tex").read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_case1_overwrite_replaces_its_own_output(tmp_path, small_seq, fast_config):
    out = tmp_path / "out"
    assert invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "4")[0] == 0
    assert (out / OUTPUT_MARKER).is_file()
    code, output = invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "5", "--overwrite")
    assert code == 0, output
    assert json.loads((out / "metrics.json").read_text())["scans"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging or old folder left


def test_case1_output_never_overlaps_the_input_or_the_reference(tmp_path, small_seq, fast_config):
    seq = tmp_path / "data" / "seq"
    shutil.copytree(small_seq, seq)
    ref = tmp_path / "ref"
    ref.mkdir()
    shutil.copy(seq / "poses.txt", ref / "gt.txt")
    before = tree(tmp_path)
    for out in (seq, seq.parent, tmp_path, seq / "velodyne", seq / "results", ref):
        (out / OUTPUT_MARKER).touch() if out.is_dir() else None  # even a marker does not make the input ours
        code, output = invoke(seq, "--gt", ref / "gt.txt", "-o", out, "-c", fast_config, "--overwrite")
        assert code == 2 and len(error_lines(output)) == 1, (out, output)
        assert "input" in output or "reference" in output, output
        (out / OUTPUT_MARKER).unlink(missing_ok=True)
    assert tree(tmp_path) == before


def test_case1_out_dot_is_refused(tmp_path, small_seq, fast_config, monkeypatch):
    here = tmp_path / "here"
    here.mkdir()
    (here / "notes.txt").write_text("mine")
    monkeypatch.chdir(here)
    code, output = invoke(small_seq, "-o", ".", "-c", fast_config, "--overwrite")
    assert code == 2 and len(error_lines(output)) == 1 and "current folder" in output, output
    assert (here / "notes.txt").read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["here"]


def test_case1_demo_out_refuses_a_user_folder(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("keep me")
    code, output = invoke("--out", out, "--tiny", "--cache", tmp_path / "cache", command="demo")
    assert code == 2 and "not written by pgat-slam" in output, output
    assert (out / "keep.txt").read_text() == "keep me" and not (tmp_path / "cache").exists()


def test_case1_simulate_overwrite_refuses_a_user_folder(tmp_path):
    out = tmp_path / "sim"
    out.mkdir()
    (out / "keep.txt").write_text("keep me")
    code, output = invoke(out, "--tiny", "--overwrite", command="simulate")
    assert code == 2 and len(error_lines(output)) == 1 and "not a simulated sequence" in output, output
    assert (out / "keep.txt").read_text() == "keep me"


def test_simulate_refuses_a_negative_traffic_draw_in_one_line(tmp_path):
    code, output = invoke(tmp_path / "sim", "--tiny", "--traffic", "-1", command="simulate")
    assert code == 2 and len(error_lines(output)) == 1 and "traffic" in output, output
    assert not (tmp_path / "sim").exists()


def test_case1_stale_staging_of_a_dead_process_is_cleaned(tmp_path, small_seq, fast_config):
    out = tmp_path / "out"
    dead = tmp_path / ".out.partial-999999999"  # no such pid
    dead.mkdir()
    (dead / OUTPUT_MARKER).touch()
    (dead / "metrics.json").write_text("{}")
    alive = tmp_path / f".out.partial-{os.getppid()}"  # a live process: maybe a run in progress
    alive.mkdir()
    (alive / OUTPUT_MARKER).touch()
    code, output = invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "4")
    assert code == 0, output
    assert not dead.exists() and alive.exists()
    assert "removed a stale staging folder" in " ".join(output.split()) and dead.name in output


def test_case1_interrupted_run_is_published_as_partial(tmp_path, small_seq, fast_config, monkeypatch):
    out = tmp_path / "out"
    interrupt_at(monkeypatch, 10)
    code, output = invoke(small_seq, "-o", out, "-c", fast_config)
    assert code == 130, output
    partial = tmp_path / "out.partial"
    assert not out.exists() and (partial / "INCOMPLETE").is_file() and (partial / OUTPUT_MARKER).is_file()
    assert json.loads((partial / "metrics.json").read_text())["complete"] is False
    assert f"partial results in {partial}" in " ".join(output.split())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.partial"]


# ---------------------------------------------------------------------------------------------------------
# case 5: SIGTERM


def test_case5_sigterm_stops_like_ctrl_c(tmp_path, small_seq, fast_config):
    out = tmp_path / "out"
    prelude = """
        import os, signal
        import pgat_slam.io.datasets as d
        get = d.ScanSequence.__getitem__
        def getitem(self, i):
            if i == 8:
                os.kill(os.getpid(), signal.SIGTERM)
            return get(self, i)
        d.ScanSequence.__getitem__ = getitem
    """
    proc = run_real(["run", str(small_seq), "-o", str(out), "-c", str(fast_config), "--no-progress"], tmp_path, prelude)
    assert proc.returncode == 143, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "INTERRUPTED" in proc.stdout + proc.stderr
    metrics = json.loads((tmp_path / "out.partial" / "metrics.json").read_text())
    # SIGTERM came while scan 8 was read: the scan being completed then is finished (an odometry in a child
    # process is handed scans READ_AHEAD ahead, so fewer are completed by then)
    from pipelines.slam import READ_AHEAD

    completed = 8 if metrics["odometry_process"] == "same" else 8 - (READ_AHEAD - 1)
    assert metrics["complete"] is False and metrics["scans"] in (completed, completed + 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.partial"]


def test_case5_sigterm_during_simulate_cleans_staging(tmp_path):
    out = tmp_path / "sim"
    prelude = """
        import os, signal
        from pgat_slam.simulation import world
        scan = world.World.scan
        count = [0]
        def scanning(self, *a, **k):
            count[0] += 1
            if count[0] == 5:
                os.kill(os.getpid(), signal.SIGTERM)
            return scan(self, *a, **k)
        world.World.scan = scanning
    """
    proc = run_real(["simulate", str(out), "--tiny"], tmp_path, prelude)
    assert proc.returncode == 143, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "interrupted" in proc.stderr
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------------------
# case 3: mixed formats


def _write_pcd(path: Path, points: np.ndarray) -> None:
    import open3d as o3d

    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
    assert o3d.t.io.write_point_cloud(str(path), pcd)


def test_case3_mixed_pcd_and_bin_reads_every_file(tmp_path):
    from pgat_slam.io.datasets import open_sequence

    rng = np.random.default_rng(0)
    folder = tmp_path / "mixed"
    folder.mkdir()
    clouds = [rng.uniform(-20, 20, (500, 3)).astype(np.float32) for _ in range(6)]
    for i, c in enumerate(clouds):
        if i % 2:
            _write_pcd(folder / f"{i:06d}.pcd", c)
        else:
            np.hstack([c, np.zeros((len(c), 1), np.float32)]).tofile(folder / f"{i:06d}.bin")
    seq = open_sequence(folder)
    assert len(seq) == 6
    for i, c in enumerate(clouds):
        np.testing.assert_allclose(seq[i][0], c, atol=1e-5)


def test_case3_same_scans_in_two_formats_is_refused(tmp_path, small_seq, fast_config):
    folder = tmp_path / "both"
    folder.mkdir()
    for f in sorted((small_seq / "velodyne").iterdir())[:3]:
        shutil.copy(f, folder / f.name)
        _write_pcd(folder / f.with_suffix(".pcd").name, np.fromfile(f, np.float32).reshape(-1, 4)[:, :3])
    code, output = invoke(folder, "-o", tmp_path / "out", "-c", fast_config)
    assert code == 2 and len(error_lines(output)) == 1, output
    line = " ".join(output.split())
    assert "3 .bin" in line and "3 .pcd" in line, line


# ---------------------------------------------------------------------------------------------------------
# case 4: no traceback, one line


def test_case4_full_disk_is_one_line(tmp_path, small_seq, fast_config, monkeypatch):
    import pipelines.run

    def full(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(pipelines.run, "write_kitti", full)
    out = tmp_path / "out"
    code, output = invoke(small_seq, "-o", out, "-c", fast_config, "--max-scans", "4")
    assert code == 2 and len(error_lines(output)) == 1, output
    assert "No space left on device" in output and "poses_kitti.txt" in output
    assert list(tmp_path.iterdir()) == []


def test_case4_unwritable_output_folder_is_one_line(tmp_path, small_seq, fast_config, monkeypatch):
    real_mkdir = Path.mkdir

    def denied(self, *args, **kwargs):
        if tmp_path in self.parents:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", denied)
    code, output = invoke(small_seq, "-o", tmp_path / "out", "-c", fast_config, "--max-scans", "4")
    assert code == 2 and len(error_lines(output)) == 1, output
    assert "Permission denied" in output and str(tmp_path) in output


def test_case4_dump_config_into_a_folder(tmp_path):
    code, output = invoke(tmp_path, command="dump-config")
    assert code == 2 and len(error_lines(output)) == 1 and str(tmp_path) in output and "folder" in output, output
    assert list(tmp_path.iterdir()) == []


def test_case4_loader_options_missing(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    code, output = invoke(scans, "--dataloader", "kitti", "-o", tmp_path / "out")
    assert code == 2 and len(error_lines(output)) == 1 and "--sequence" in output, output
    bag = tmp_path / "drive.bag"  # any .bag: the rosbag loader, no --topic given
    bag.write_bytes(np.random.default_rng(0).bytes(2000))
    proc = run_real(["run", str(bag), "-o", str(tmp_path / "out")], tmp_path)
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "drive.bag" in lines[0], lines


def test_case4_errors_are_not_wrapped_in_a_real_process(tmp_path):
    deep = tmp_path / ("a-rather-long-folder-name-" * 4) / "nowhere"
    proc = run_real(["run", str(deep), "-o", str(tmp_path / "out")], tmp_path)
    assert proc.returncode == 2
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert len(lines) == 1 and str(deep) in lines[0], lines


# ---------------------------------------------------------------------------------------------------------
# case 6: reference alignment


def _kitti_rows(seq: Path, n: int) -> str:
    return "".join((seq / "poses.txt").read_text().splitlines(keepends=True)[:n])


def _generic_copy(small_seq: Path, dst: Path) -> Path:
    """The scans in a plain folder with a times.txt (no simulator marker, no reference)."""
    shutil.copytree(small_seq / "velodyne", dst)
    shutil.copy(small_seq / "times.txt", dst / "times.txt")
    return dst


def test_case6_off_by_one_reference_says_what_works(tmp_path, small_seq, fast_config):
    scans = _generic_copy(small_seq, tmp_path / "scans")
    gt = tmp_path / "gt.txt"
    gt.write_text(_kitti_rows(small_seq, 29))
    for align in ("auto", "index"):
        code, output = invoke(scans, "--gt", gt, "--gt-align", align, "-o", tmp_path / "out", "-c", fast_config)
        assert code == 2 and len(error_lines(output)) == 1, output
        assert "29 poses" in output and "30 scans" in output and "--gt-align prefix" in output, output
    code, output = invoke(scans, "--gt", gt, "--gt-align", "timestamp", "-o", tmp_path / "out", "-c", fast_config)
    assert code == 2 and "the reference" in output and "no timestamps" in output, output


def test_case6_timestamp_alignment_names_the_side_without_times(tmp_path, small_seq, fast_config):
    scans = tmp_path / "scans"
    shutil.copytree(small_seq / "velodyne", scans)  # no times.txt
    tum = tmp_path / "gt_tum.txt"
    tum.write_text("".join(f"{i * 0.1:.6f} {i:.1f} 0 0 0 0 0 1\n" for i in range(29)))
    code, output = invoke(scans, "--gt", tum, "--gt-align", "timestamp", "-o", tmp_path / "out", "-c", fast_config)
    assert code == 2 and len(error_lines(output)) == 1, output
    assert "the scans have no times" in output and "times.txt" in output, output


def test_case6_gt_align_prefix_pairs_pose_k_with_scan_k(tmp_path, small_seq, fast_config):
    scans = _generic_copy(small_seq, tmp_path / "scans")
    gt = tmp_path / "gt.txt"
    gt.write_text(_kitti_rows(small_seq, 25))
    code, output = invoke(scans, "--gt", gt, "--gt-align", "prefix", "-o", tmp_path / "out", "-c", fast_config)
    assert code == 0, output
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["trajectories"]["odometry"]["n_poses"] == 25
    assert metrics["reference"] == {"file": str(gt), "align": "prefix", "scans_with_reference": 25, "scans": 30}


def test_case6_missing_reference_pose_unjudges_only_its_closures():
    from pgat_slam.assessment import annotate_decisions, judge_loops
    from pgat_slam.types import LoopDecision

    gt = np.tile(np.eye(4), (6, 1, 1))
    gt[:, 0, 3] = [0, 50, 100, 0.5, 50.5, 100.5]  # keynodes 3, 4, 5 revisit 0, 1, 2
    gt[4] = np.nan  # keynode 4 has no reference pose
    kept = [(3, 0), (4, 1), (5, 2)]
    T = np.eye(4)
    T[0, 3] = 0.5
    decisions = [LoopDecision(q, m, "descriptor", 1.0, {}, 0.0, 0.9, 0.1, 0.9, True, "accepted", T) for q, m in kept]
    judged = annotate_decisions(decisions, gt)
    row = judge_loops(kept, kept, judged, gt, radius=5.0, min_gap_m=30.0)
    assert row["true"] == 2 and row["false"] == 0 and row["unjudged"] == 1 and row["near"] == 2
    assert judged[1].reference is None and judged[0].reference.pose_consistent is True
    assert all(d.reference is None for d in decisions)  # the loop closer's records are left as written


def test_case6_summary_says_how_many_were_unjudged(capsys):
    from pipelines.cli import print_summary

    metrics = {"sequence": "s", "scans": 10, "keynodes": 6, "out_dir": "o", "trajectories": {},
               "loops": {"descriptor": {"kept": 3, "true": 2, "false": 0, "unjudged": 1}}}
    print_summary(metrics)
    text = " ".join(capsys.readouterr().err.split())
    assert "descriptor: 1 of 3 kept closures not judged (no reference pose at a keynode)" in text


# ---------------------------------------------------------------------------------------------------------
# case 7: non-interactive output


def test_case7_plain_progress_and_full_table_off_a_terminal(tmp_path, small_seq, fast_config):
    gt = tmp_path / "gt.txt"
    gt.write_text(_kitti_rows(small_seq, 30))
    proc = run_real(["run", str(small_seq), "-o", str(tmp_path / "out"), "-c", str(fast_config), "--progress"],
                    tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    progress = [line for line in proc.stderr.splitlines() if "/30 scans" in line]
    assert len(progress) >= 5 and progress[-1].startswith("seq: 30/30 scans"), proc.stderr
    for header in ("trajectory", "ATE [m]", "RPE@10m [m]", "false (pose off)", "recall"):
        assert header in proc.stdout, proc.stdout
    assert "…" not in proc.stdout


def test_case7_time_gaps_in_one_line(tmp_path, small_seq, fast_config):
    seq = tmp_path / "seq"
    shutil.copytree(small_seq, seq)
    times = np.loadtxt(seq / "times.txt")
    for k, gap in ((5, 1.0), (10, 2.5), (15, 1.0), (20, 1.0)):
        times[k:] += gap
    np.savetxt(seq / "times.txt", times, fmt="%.6f")
    code, output = invoke(seq, "-o", tmp_path / "out", "-c", fast_config)
    assert code == 0, output
    lines = [line for line in output.splitlines() if "time gap" in line]
    assert len(lines) == 1 and "4 time gaps" in lines[0] and "worst 2.600 s at scan 10" in lines[0], output
    events = json.loads((tmp_path / "out" / "metrics.json").read_text())["events"]
    assert sum(e["kind"] == "time_gap" for e in events) == 4


def test_case7_rejection_reasons_show_the_difference():
    from pgat_slam.verification.verify import threshold_reason

    assert threshold_reason("fitness", 0.498, "<", 0.5) == "fitness 0.498 < 0.500"
    assert threshold_reason("fitness", 0.21, "<", 0.5) == "fitness 0.21 < 0.50"
    assert threshold_reason("rmse", 0.30004, ">", 0.3, " m") == "rmse 0.30004 > 0.30000 m"


# ---------------------------------------------------------------------------------------------------------
# case 8: traceable outputs


def test_case8_outputs_are_named_and_stamped(tmp_path, small_seq, fast_config, monkeypatch):
    import pipelines.slam

    scans = tmp_path / "drive_0042" / "velodyne"
    shutil.copytree(small_seq / "velodyne", scans)
    run = pipelines.slam.SlamPipeline.run

    def hungry(self, *args, **kwargs):  # 300 MB held for a moment, freed before the outputs are written
        block = np.ones(300 * 2**20 // 8)
        del block
        return run(self, *args, **kwargs)

    monkeypatch.setattr(pipelines.slam.SlamPipeline, "run", hungry)
    out = tmp_path / "out"
    args = [str(scans), "-o", str(out), "-c", str(fast_config), "--max-scans", "5"]
    monkeypatch.setattr(sys, "argv", ["pgat-slam", "run", *args])  # what a real process would have
    code, output = invoke(*args)
    assert code == 0, output
    assert (out / "drive_0042_odometry_poses_kitti.txt").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sequence"] == "drive_0042" and metrics["schema_version"] >= 1
    assert metrics["pgat_slam_version"] and str(scans) in " ".join(metrics["command"])
    assert len(metrics["config_sha256"]) == 64
    assert metrics["peak_rss_mb"] > 300


def test_case8_closure_records_carry_scan_indices_and_times():
    from pgat_slam.types import LoopDecision
    from pipelines.run import decision_records

    decisions = [LoopDecision(2, 0, "descriptor", 1.0, {}, 0.0, 0.9, 0.1, 0.9, True, "accepted", np.eye(4))]
    r = decision_records(decisions, keynode_scans=[0, 7, 19], rejected_by_gnc=[], times=np.arange(30) * 0.1)[0]
    assert (r["query_id"], r["match_id"], r["query_scan"], r["match_scan"]) == (2, 0, 19, 0)
    assert r["query_time"] == pytest.approx(1.9) and r["match_time"] == 0.0
    r = decision_records(decisions, keynode_scans=[0, 7, 19], rejected_by_gnc=[], times=None)[0]
    assert (r["query_time"], r["match_time"]) == (0.0, 0.0)  # without scan times: the keynodes' own timestamps


def test_case8_plot_draws_every_detectors_edges(tmp_path):
    from pgat_slam.io.plots import plot_trajectories

    line = np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]
    a, b = line[0], line[9]
    fig = plot_trajectories(tmp_path / "t.png", {"odometry": line, "descriptor": line, "pgat": line},
                            loops=[(a, b, True, "descriptor"), (a, b, True, "descriptor"), (a, b, False, "pgat"),
                                   (a, b, True, "pgat")])
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "descriptor: kept loops (2)" in labels and "pgat: kept loops (1)" in labels
    assert "pgat: rejected loops (1)" in labels and len(labels) == 6


def test_case8_summary_flags_closures_that_changed_nothing(capsys):
    from pipelines.cli import print_summary

    metrics = {"sequence": "s", "scans": 10, "keynodes": 6, "out_dir": "o",
               "trajectories": {"odometry": {"ate_m": 0.11}, "descriptor": {"ate_m": 0.11}},
               "loops": {"descriptor": {"kept": 35, "max_correction_m": 0.004}}}
    print_summary(metrics)
    text = " ".join(capsys.readouterr().err.split())
    assert "descriptor: 35 loops kept, but no pose moved by more than 1 cm" in text


# ---------------------------------------------------------------------------------------------------------
# case 11: KITTI layout


def test_case11_kitti_layout_folder(tmp_path, small_seq, fast_config):
    from pgat_slam.io.datasets import open_sequence

    folder = tmp_path / "my_drive"
    shutil.copytree(small_seq / "velodyne", folder / "velodyne")
    shutil.copy(small_seq / "poses.txt", folder / "poses.txt")
    shutil.copy(small_seq / "times.txt", folder / "times.txt")
    seq = open_sequence(folder)
    assert len(seq) == 30 and seq.name == "my_drive" and seq.times is not None and seq.gt_poses is not None
    code, output = invoke(folder, "-o", tmp_path / "out", "-c", fast_config, "--max-scans", "5")
    assert code == 0, output
    assert (tmp_path / "out" / "my_drive_odometry_poses_kitti.txt").is_file()
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["trajectories"]
