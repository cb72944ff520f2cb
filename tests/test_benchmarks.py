"""Smoke tests of the benchmark code paths on the tiny simulated world: outputs and keys, never timings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.pgat_latency import make_model, query_latency, synthetic_database
from benchmarks.common import REPO
from benchmarks.run import kiss_slam_closure_truth, kiss_slam_settings, run_benchmark, to_markdown


def test_run_benchmark_writes_every_output(tiny_sequence, tmp_path):
    report = run_benchmark(tmp_path, sequence=tiny_sequence, quick=True, max_scans=40,
                           variants=("kiss-icp", "pgat"), pgat_random=True)
    stem = tmp_path / f"bench_{tiny_sequence.name}"
    for suffix in (".json", ".md"):
        assert stem.with_suffix(suffix).is_file()
    assert (tmp_path / f"{stem.name}_stages.png").stat().st_size > 0
    saved = json.loads(stem.with_suffix(".json").read_text())
    assert set(saved["variants"]) == {"kiss-icp", "pgat-slam/pgat (untrained)"}
    assert saved["scans"] == 40 and saved["repeats"] == 1
    for row in saved["variants"].values():
        assert {"fps_median", "fps_ratio_to_kiss_icp", "realtime_factor", "peak_rss_mb", "rss_growth_mb"} <= set(row)
        assert row["trajectory"]["n_poses"] == 40
    assert saved["variants"]["kiss-icp"]["fps_ratio_to_kiss_icp"] == pytest.approx(1.0)
    assert {"kept", "true", "false"} <= set(saved["variants"]["pgat-slam/pgat (untrained)"]["loops"])
    stages = saved["stages"]["pgat-slam/pgat (untrained)"]
    assert {"reading", "odometry", "detection", "pgat_forward", "other", "total"} <= set(stages)
    assert {"cpu", "logical_cores", "load_average_1_5_15", "date"} <= set(saved["machine"])
    assert "kiss-icp" in to_markdown(report)


def test_bad_arguments_are_value_errors(tiny_sequence, tmp_path):
    with pytest.raises(ValueError, match="unknown variant"):
        run_benchmark(tmp_path, sequence=tiny_sequence, variants=("orb-slam",))
    with pytest.raises(ValueError, match="repeats"):
        run_benchmark(tmp_path, sequence=tiny_sequence, repeats=0)
    with pytest.raises(ValueError, match="kiss-slam-class 'tractor'"):
        run_benchmark(tmp_path, sequence=tiny_sequence, kiss_slam_class="tractor")


def test_kiss_slam_runs_with_our_settings_or_the_suites_of_a_class():
    from benchmarks.suite import kiss_slam_config
    from pgat_slam.config import load_config

    cfg = load_config(REPO / "configs" / "livox_handheld.yaml")
    ours = kiss_slam_settings(cfg, splitting_m=25.0)
    assert ours["local_mapper"]["splitting_distance"] == 25.0
    assert ours["odometry"]["preprocessing"]["max_range"] == cfg.odometry.data.max_range == 100.0
    assert ours["odometry"]["adaptive_threshold"]["initial_threshold"] == 10.0
    hand = kiss_slam_settings(cfg, splitting_m=25.0, sensor_class="livox_handheld")
    assert hand == kiss_slam_config("livox_handheld")  # the setting: max_range 40 m, 10 m local maps
    assert hand["odometry"]["preprocessing"]["max_range"] == 40.0 and hand["local_mapper"]["splitting_distance"] == 10.0


def test_kiss_slam_closure_truth_checks_the_relative_pose():
    gt = np.repeat(np.eye(4)[None], 3, axis=0)
    gt[2, :3, 3] = [20.0, 0.0, 0.0]  # scan 2 is 20 m ahead of scan 0
    T_query_ref = np.eye(4)
    T_query_ref[:3, 3] = [-20.0, 0.0, 0.0]  # the reference start seen from the query's frame
    good = {"ref_scan": 0, "query_scan": 2, "T_query_ref": T_query_ref.tolist()}
    bad = {"ref_scan": 0, "query_scan": 2, "T_query_ref": np.eye(4).tolist()}
    assert kiss_slam_closure_truth([good, bad], gt) == {"kept": 2, "true": 1, "false": 1, "unknown": 0}


def test_query_latency_reports_every_part():
    db = synthetic_database(60)
    assert np.allclose(np.diff(db.travel), 10.0)
    out = query_latency(db, make_model("small"), "cpu", queries=3, warmup=2)
    assert len(out["wall_s"]) == 3 and len(out["cpu_s"]) == 3
    assert set(out["parts_ms"]) == {"forward", "score_other", "faiss_search", "candidates", "detect_other"}
    assert out["mean_forward_shape"][0] >= 1
    assert out["prepared_fraction"] is not None  # the cached path was measured, not the plain one twice
    plain = query_latency(db, make_model("small"), "cpu", queries=3, warmup=2, cache=False)
    assert plain["prepared_fraction"] is None


def test_rerun_size_replay_and_long_run_worker(tiny_sequence, tmp_path):
    """The recording-size replay grows with the output settings; the long-run worker records every scan."""
    from benchmarks.long_run import pipeline_worker, tenth_medians, tenth_ratio
    from benchmarks.rerun_size import replay, settings
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.simulation import SimulationConfig
    from pipelines.demo import demo_config

    seq = open_sequence(tiny_sequence)
    sizes = {}
    for name, fields in settings().items():
        cfg = demo_config(SimulationConfig.tiny())
        cfg.output = cfg.output.model_copy(update=fields)
        r = replay(seq, 60, cfg, tmp_path / f"{name}.rrd")
        assert r["scans"] == 60 and r["keynodes"] > 1
        sizes[name] = r["bytes"]
    assert sizes["default"] < sizes["before"] < sizes["everything"]

    out = pipeline_worker({"path": str(tiny_sequence), "simulation": SimulationConfig.tiny().model_dump(mode="json"),
                           "detector": "descriptor", "max_scans": 30})
    assert out["scans"] == len(out["seconds"]) == len(out["cpu_seconds"]) == len(out["rss_mb"]) == 30
    assert len(out["odometry_seconds"]) == 30 and 0 < sum(out["odometry_seconds"]) < sum(out["seconds"])
    assert out["kept"]["keynodes"] > 0 and out["peak_rss_mb"] >= max(out["rss_mb"]) * 0.99
    assert tenth_ratio([1.0] * 10 + [2.0] * 10)[2] == 2.0
    assert tenth_medians(list(range(21))) == [0.5 + 2 * i for i in range(10)]  # the 21st scan is left out


def test_a_long_worker_shows_its_progress_and_a_failing_one_its_error(tiny_sequence, capfd):
    """run_worker(progress=True) passes the worker's progress lines through as they come (a log shows them);
    a worker that fails raises WorkerError with the tail of what it wrote."""
    from benchmarks.common import WorkerError, run_worker
    from pgat_slam.simulation import SimulationConfig

    spec = {"worker": "long_run", "path": str(tiny_sequence), "detector": "none", "max_scans": 12,
            "simulation": SimulationConfig.tiny().model_dump(mode="json")}
    out = run_worker(spec, progress=True)
    assert out["scans"] == 12
    assert "long run: 12/12 scans (100%)" in capfd.readouterr().err
    with pytest.raises(WorkerError, match="exited with 1"):
        run_worker({**spec, "path": str(tiny_sequence / "missing")}, progress=True)


def test_same_place_ratio_pairs_the_last_tenth_with_an_earlier_pass():
    """Two laps of a 50-scan circle: the last tenth's scans are paired with the first lap's at the same places
    (not with their neighbours on the second lap), so a place that costs twice as much on lap 2 reads 2x;
    a run that never comes back has no comparison."""
    from benchmarks.long_run import same_place_ratio

    a = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    lap = np.stack([40 * np.cos(a), 40 * np.sin(a), np.zeros(50)], axis=1)
    positions = np.concatenate([lap, lap])  # (100, 3)
    cpu = [1.0] * 50 + [2.0] * 50
    r = same_place_ratio(cpu, positions, radius_m=1.0, min_gap=20)
    assert r["pairs"] == 10 and r["ratio"] == 2.0 and 40 <= r["earliest_counterpart"] <= r["latest_counterpart"] < 50
    line = np.stack([np.arange(100.0) * 5, np.zeros(100), np.zeros(100)], axis=1)  # straight on: no revisit
    assert same_place_ratio(cpu, line) is None


def test_backend_scaling_times_every_keynode_of_a_grid_drive():
    """The synthetic drive keeps its 10 m spacing on the street grid; every keynode gets a cost per part."""
    from benchmarks.backend_scaling import PARTS, SPACING_M, grid_drive, measure

    poses = grid_drive(50)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, SPACING_M)
    np.testing.assert_allclose(np.linalg.det(poses[:, :3, :3]), 1.0)
    cost = measure(45)
    assert all(len(cost[p]) == 45 for p in PARTS) and (cost["closer"] > 0).all()


def test_motion_realism_measures_the_yaw_rate_and_its_jump():
    """A drive that goes straight and then turns at 2 deg per scan: yaw max 2, a 2 deg jump in one scan."""
    from benchmarks.motion_realism import car_row

    yaw = np.radians(np.concatenate([np.zeros(10), 2.0 * np.arange(1, 21)]))
    poses = np.tile(np.eye(4), (len(yaw), 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    poses[:, 0, 3] = np.arange(len(yaw))  # 1 m per scan
    cells = [c.strip() for c in car_row("test", poses).strip("|").split("|")]
    assert cells[0] == "test" and float(cells[2]) == pytest.approx(2.0) and float(cells[4]) == pytest.approx(2.0)


def test_odometry_trace_splits_tilt_from_heading():
    """A heading error is no tilt; a roll error is all tilt; both add up in the rotation error."""
    from scipy.spatial.transform import Rotation

    from benchmarks.odometry_trace import rotation_errors, tilt_errors

    gt = np.tile(np.eye(4), (3, 1, 1))
    est = gt.copy()
    est[1, :3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    est[2, :3, :3] = Rotation.from_euler("x", 4, degrees=True).as_matrix()
    np.testing.assert_allclose(tilt_errors(gt, est), [0.0, 0.0, 4.0], atol=1e-6)
    np.testing.assert_allclose(rotation_errors(gt, est), [0.0, 10.0, 4.0], atol=1e-6)


def test_odometry_sensitivity_perturbs_every_read_alike_and_reports_each_run(tiny_sequence):
    from benchmarks.common import Perturbed, machine_info
    from benchmarks.odometry_sensitivity import baseline_specs, sensitivity, to_markdown
    from pgat_slam.config import load_config
    from pgat_slam.io.datasets import open_sequence

    seq = open_sequence(tiny_sequence)
    moved = Perturbed(seq, 1e-4, seed=1)
    a, b = moved[3][0], moved[3][0]
    raw = np.asarray(seq[3][0], dtype=np.float64)
    assert np.array_equal(a, b) and len(moved) == len(seq)  # the same copy on every read
    assert 0 < np.abs(a[:, :3] - raw[:, :3]).max() < 1e-3 and not np.array_equal(Perturbed(seq, 1e-4, seed=2)[3][0], a)
    report = sensitivity(seq, load_config(), replicas=1, noise_m=1e-4, max_scans=12)
    assert [r["replica"] for r in report["runs"]] == [0, 1] and all(r["scans"] == 12 for r in report["runs"])
    assert all(np.isfinite(r["ate_m"]) and r["max_rot_deg"] >= 0 and r["cpu_ms_per_scan"] > 0 for r in report["runs"])
    assert report["spread"]["ate_m_min"] <= report["spread"]["ate_m_max"]
    md = to_markdown({"sequence": "tiny", "config": None, "noise_mm": 0.1, "command": "x", "machine": machine_info(), **report})
    assert "replica 1" in md and "as recorded" in md
    # the workers (KISS-SLAM's included) read the same copy when the spec asks for noise
    from benchmarks.common import open_spec_sequence

    worker_seq, n = open_spec_sequence({"sequence": str(tiny_sequence), "noise_m": 1e-4, "noise_seed": 1, "max_scans": 5})
    assert n == 5 and np.array_equal(worker_seq[3][0], a)
    # KISS-ICP alone as a baseline column: its ATE and spread are reported for every copy
    report = sensitivity(seq, load_config(), replicas=1, noise_m=1e-4, max_scans=8, source={"sequence": str(tiny_sequence),
                         "gt": None}, baselines=baseline_specs(load_config(), None, "hdl64_car", bare_kiss_icp=True))
    assert all(np.isfinite(r["bare_kiss_icp_ate_m"]) for r in report["runs"])
    assert report["spread"]["bare_kiss_icp_ate_m_min"] <= report["spread"]["bare_kiss_icp_ate_m_max"]


def test_benchmark_commands_end_bad_input_in_one_line(capsys, tmp_path):
    """A missing file or a malformed input: one line on stderr and exit status 2, not a traceback."""
    from benchmarks.closure_replay import replay
    from benchmarks.common import one_line_errors
    from benchmarks.odometry_trace import main as trace

    for call, needle in ((lambda: replay(tmp_path / "missing.npz"), "No such file or directory: "),
                         (lambda: trace(tmp_path / "missing"), "sequence path does not exist")):
        with pytest.raises(SystemExit) as stop:
            call()
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and needle in err and err.count("\n") == 1

    @one_line_errors
    def broken():
        raise KeyError("a bug, not bad input")

    with pytest.raises(KeyError):  # programming errors keep their traceback
        broken()


def test_session_drift_compares_error_fields():
    """Identical drifts correlate at 1 and average to themselves; opposite ones at -1 and cancel."""
    from benchmarks.session_drift import compare

    e, s = np.random.default_rng(0).normal(size=(50, 3)), np.arange(50.0)
    same, opposite = compare({0: (e, s), 1: (e.copy(), s)}), compare({0: (e, s), 2: (-e, s)})
    assert same[0]["correlation"] == pytest.approx(1.0)
    assert same[0]["average_rms_m"] == pytest.approx(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    assert opposite[0]["correlation"] == pytest.approx(-1.0) and opposite[0]["average_rms_m"] == pytest.approx(0.0)


def test_session_drift_pairs_scans_by_travel():
    """A session driven at other speeds samples the same error field at other scans: paired by travel it still
    correlates at 1, paired by index it would not."""
    from benchmarks.session_drift import compare

    field = lambda s: np.stack([np.sin(s / 7.0), np.cos(s / 11.0), 0.1 * s], axis=1)  # noqa: E731
    s_slow, s_fast = np.linspace(0, 100, 201), 100 * np.linspace(0, 1, 81) ** 1.5
    pair = compare({0: (field(s_slow), s_slow), 1: (field(s_fast), s_fast)})[0]
    assert pair["correlation"] == pytest.approx(1.0, abs=1e-3) and pair["scans"] == 201


def test_deviations_part_trains_the_recipe_and_each_paper_setting_alone(monkeypatch, tmp_path):
    import argparse

    import benchmarks.place_recognition as pr
    from pgat_slam.learning.training import TrainingHistory

    seen = []

    def fake_train(out, settings, sequences=None, model=None, progress=True, **kwargs):
        seen.append(settings.train.model_copy())
        return TrainingHistory(val_loss=[0.5])

    monkeypatch.setattr(pr, "sim_sequences", lambda *a, **k: ["a-sequence"])
    monkeypatch.setattr(pr, "train_command", fake_train)
    monkeypatch.setattr(pr, "load_checkpoint", lambda out: (None, {}))
    report = {"ar1": 50.0, "ar1_percent": 60.0, "num_queries": 10}
    monkeypatch.setattr(pr, "evaluate", lambda model, seqs, protocol, window: {"base": report, "pgat": report})
    args = argparse.Namespace(epochs=2, pairs=16, balanced_loss=True, threads=1, seed=3)
    results: dict = {}
    pr.part_deviations(args, results, tmp_path)
    assert len(seen) == len(pr.DEVIATIONS) and len(results["deviations"]["rows"]) == 2 * len(pr.DEVIATIONS)
    recipe = seen[0]
    assert recipe.selection == "last" and recipe.seed == 3 and (recipe.epochs, recipe.pairs_per_epoch) == (2, 16)
    for cfg, (name, overrides) in zip(seen[1:], pr.DEVIATIONS[1:]):
        changed = {k for k in type(cfg).model_fields if getattr(cfg, k) != getattr(recipe, k)}
        assert changed == set(overrides), name  # one setting reverted, everything else the recipe
    assert "paper: positive rate 0.3" in pr.markdown({**results, "started": "x", "mode": "full", "epochs": 2, "pairs": 16,
                                                      "threads": 1, "peak_rss_mb": 1, "skipped": []})
