"""Scans without times (issue 32): times found in the data where the format has them, odometry that needs none,
and the run saying where its times came from."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import REPO, write_subsequence
from pgat_slam.io.datasets import open_sequence, times_from_names
from pipelines.cli import app


def invoke(*args) -> tuple[int, str]:
    result = CliRunner().invoke(app, ["run", *map(str, args), "--no-progress"])
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.output


def plain_folder(src: Path, dst: Path, names=None) -> Path:
    """The simulated sequence's scans as a plain folder (no times.txt, no marker), optionally renamed."""
    dst.mkdir(parents=True)
    files = sorted((src / "velodyne").iterdir())
    for k, f in enumerate(files):
        shutil.copy(f, dst / (names[k] if names else f.name))
    return dst


def write_pcd(path: Path, points: np.ndarray, times: np.ndarray, field: str = "timestamp") -> None:
    """A binary PCD with x y z intensity (float32) and a float64 per-point time field."""
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity {field}\nSIZE 4 4 4 4 8\nTYPE F F F F F\n"
              f"COUNT 1 1 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\n"
              f"DATA binary\n")
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4"), ("t", "<f8")])
    data = np.zeros(len(points), record)
    data["x"], data["y"], data["z"] = points.T
    data["t"] = times
    path.write_bytes(header.encode() + data.tobytes())


def test_times_from_file_names_in_seconds_and_nanoseconds():
    s = times_from_names([f"/x/{t:.6f}.pcd" for t in (1577836980.1, 1577836980.5, 1577836981.0)])
    assert s is not None and s[1] == "s" and np.allclose(s[0], [1577836980.1, 1577836980.5, 1577836981.0])
    ns = times_from_names([f"{t}.bin" for t in (1565943700100000000, 1565943700200000000, 1565943700400000000)])
    assert ns is not None and ns[1] == "ns" and np.allclose(np.diff(ns[0]), [0.1, 0.2])
    assert times_from_names(["000000.bin", "000001.bin", "000002.bin"]) is None  # frame numbers
    assert times_from_names(["a.bin", "b.bin"]) is None
    assert times_from_names(["1577836981.0.pcd", "1577836980.0.pcd"]) is None  # not increasing


def test_a_folder_with_stamps_in_its_file_names_runs_with_those_times(tmp_path, small_seq):
    times = 1577836980.0 + np.loadtxt(small_seq / "times.txt")[:6]
    src = write_subsequence(small_seq, tmp_path / "six", 6)
    folder = plain_folder(src, tmp_path / "stamped", [f"{t:.6f}.bin" for t in times])
    seq = open_sequence(folder)
    assert seq.times_source == {"source": "file names", "unit": "s"}
    assert np.allclose(seq.times, times, atol=1e-6)


def test_times_from_an_absolute_per_point_field_and_not_from_a_relative_one(tmp_path):
    rng = np.random.default_rng(0)
    absolute, relative = tmp_path / "absolute", tmp_path / "relative"
    absolute.mkdir()
    relative.mkdir()
    starts = 1577836980.0 + np.array([0.0, 0.1, 0.25, 0.35])
    for k, t0 in enumerate(starts):
        points = rng.uniform(-20, 20, (500, 3))
        offsets = np.linspace(0.0, 0.09, 500)
        write_pcd(absolute / f"{k:06d}.pcd", points, t0 + offsets)
        write_pcd(relative / f"{k:06d}.pcd", points, offsets, field="t")
    seq = open_sequence(absolute)
    assert seq.times_source == {"source": "point field", "field": "timestamp"}
    assert np.allclose(seq.times, starts)
    rel = open_sequence(relative)
    assert rel.times is None and rel.times_source == {"source": "none"}


def test_times_txt_wins_and_the_run_says_where_its_times_came_from(tmp_path, small_seq, fast_config):
    src = write_subsequence(small_seq, tmp_path / "seq", 8)
    assert open_sequence(src).times_source["source"] == "file"
    folder = plain_folder(src, tmp_path / "plain")
    code, out = invoke(folder, "--out", tmp_path / "o", "--config", fast_config, "--gt", src / "poses.txt",
                       "--detector", "none")
    assert code == 0, out
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["times"] == {"source": "none"}
    assert "scan times: none found" in out


def test_without_times_the_detector_time_window_does_not_count_frames(tmp_path, small_seq):
    from pgat_slam.config import Config
    from pipelines.slam import SlamPipeline

    folder = plain_folder(write_subsequence(small_seq, tmp_path / "seq", 5), tmp_path / "plain")
    cfg = Config()
    cfg.detector.exclude_recent_s = 30.0
    pipeline = SlamPipeline(open_sequence(folder), cfg, ["none"], progress=False)
    assert pipeline.config.detector.exclude_recent_s == 0.0 and cfg.detector.exclude_recent_s == 30.0
    assert any("exclude_recent_s" in n for n in pipeline.notes)
    with_times = SlamPipeline(open_sequence(small_seq), cfg, ["none"], progress=False)
    assert with_times.config.detector.exclude_recent_s == 30.0 and not with_times.notes


def test_frame_bounds_catch_a_step_far_beyond_the_recent_ones():
    """Without a time step the bound comes from the recent trusted steps; a time step gives its own."""
    from pgat_slam.odometry.odometry import Odometry, OdometryConfig

    odo = Odometry(OdometryConfig())
    assert odo._bounds(None) is None  # no history yet: no bound
    odo._trusted_sizes = [(0.3, 2.0)] * 10
    m, deg = odo._bounds(None)
    h = odo.config.health
    assert m == pytest.approx(h.frame_step_growth * 0.3 + h.step_slack_m)  # the median of the recent steps
    assert deg == pytest.approx(h.frame_step_growth * 2.0 + h.step_slack_deg)
    assert odo._bounds(0.1)[0] == pytest.approx(h.max_speed_mps * 0.1 + h.step_slack_m)
    off = Odometry(OdometryConfig(health={"frame_step_growth": None}))
    off._trusted_sizes = [(0.3, 2.0)] * 10
    assert off._bounds(None) is None


@pytest.fixture(scope="module")
def handheld_walk(tmp_path_factory) -> Path:
    """A short simulated handheld Livox walk (the tiny profile)."""
    from pgat_slam.simulation.profiles import profile_config, simulate_profile

    return simulate_profile(tmp_path_factory.mktemp("walk") / "walk", profile_config("livox_handheld", seed=1,
                                                                                     tiny=True), progress=False)


def test_a_walk_without_times_reads_the_odometry_it_reads_with_regular_times(tmp_path, handheld_walk):
    """The same scans with regular times and with none: the same odometry within a few centimetres."""
    config = REPO / "configs" / "livox_handheld.yaml"
    n = 60
    regular = write_subsequence(handheld_walk, tmp_path / "regular", n)
    (regular / "times.txt").write_text("".join(f"{0.1 * k:.6f}\n" for k in range(n)))
    plain = plain_folder(regular, tmp_path / "plain")
    runs = {}
    for name, folder in (("regular", regular), ("none", plain)):
        code, out = invoke(folder, "--out", tmp_path / f"o_{name}", "--config", config, "--gt", regular / "poses.txt",
                           "--detector", "none")
        assert code in (0, 3), out
        runs[name] = json.loads((tmp_path / f"o_{name}" / "metrics.json").read_text())
    assert runs["regular"]["times"]["source"] == "file" and runs["none"]["times"]["source"] == "none"
    a, b = (runs[k]["trajectories"]["odometry"]["ate_m"] for k in ("regular", "none"))
    assert abs(a - b) <= max(0.05, 0.2 * a), (a, b)


def test_without_times_the_gap_search_reaches_the_sensor_range_and_no_guess_runs_far_back():
    """Keyframe data without times: the coarse search looks as far ahead as the sensor sees (a gap of any length),
    and a guess may not land further behind than one typical recent step."""
    from pgat_slam.odometry.odometry import Odometry, OdometryConfig

    cfg = OdometryConfig(data={"max_range": 80.0}, priors={"mode": "always", "coarse_max_shift_m": 30.0})
    odo = Odometry(cfg)
    step = np.eye(4)
    step[0, 3] = 6.0  # the previous keyframe step: 6 m forward
    centers = odo._gap_centers(step, None)
    assert [round(float(c[0])) for c in centers] == [30, 60, 90] and all(abs(c[1]) < 1e-9 for c in centers)
    assert odo._reverses(np.eye(4), step, None) is False  # no history yet: no bound
    odo._trusted_sizes = [(6.0, 1.0)] * 10
    back = np.eye(4)
    back[0, 3] = -8.0  # 8 m behind: more than one typical step (6 m) + 1 m
    assert odo._reverses(back, step, None)
    back[0, 3] = -5.0
    assert not odo._reverses(back, step, None)
    off = Odometry(OdometryConfig(data={"max_range": 80.0}, priors={"mode": "always"},
                                  health={"frame_step_growth": None}))
    assert off._gap_centers(step, None) == []  # the frame reasoning off: as before, no gap search without times


def test_keyframes_without_times_are_also_registered_from_the_previous_step_stretched():
    """With scan times a keyframe step is also tried from the velocity stretched to the time step; without them
    from the previous step stretched by the recovery's fixed factors, so that a long gap has a guess that reaches
    it (the free-space check then picks among them)."""
    from test_odometry_priors import pose, scan, scene

    from pgat_slam.odometry.odometry import FRAME_VELOCITY_SCALES, Odometry, OdometryConfig

    world = scene(2)
    cfg = OdometryConfig()
    cfg.data.max_range, cfg.data.deskew = 30.0, False
    cfg.mapping.voxel_size = 0.5
    cfg.priors.mode = "always"
    odo = Odometry(cfg)
    for x in (0.0, 3.0, 6.0):
        odo.register(scan(world, pose(x), max_range=30.0))
    names = [name for name, _ in odo._first_guesses(scan(world, pose(9.0), max_range=30.0), odo._kiss.last_pose,
                                                     odo._kiss.last_delta, None)]
    assert [f"velocity_x{k:g}" for k in FRAME_VELOCITY_SCALES] == [n for n in names if n.startswith("velocity_x")]
    assert "velocity_x_dt" not in names
