"""The development suite's plumbing: rows, configs, flags, caching and one tiny end-to-end row (no timings)."""

from __future__ import annotations

import json

import pytest

from benchmarks import suite
from pgat_slam.config import load_config
from pgat_slam.simulation.profiles import PROFILES


def test_rows_cover_every_profile_with_three_seeds_and_a_config_per_class():
    rows = suite.suite_rows(quick=False)
    for profile in PROFILES:
        assert sorted(r.seed for r in rows if r.profile == profile and r.times) == [0, 1, 2]
        assert sorted(r.seed for r in rows if r.profile == profile and not r.times) == [0, 1, 2]  # times removed
    assert all(r.name.endswith(suite.NO_TIMES) for r in rows if not r.times)
    assert {r.sensor for r in rows} <= set(suite.SENSOR_CONFIGS)
    for sensor, path in suite.SENSOR_CONFIGS.items():
        load_config(path)  # every class's config exists and validates
    quick = suite.suite_rows(quick=True)
    assert len([r for r in quick if r.kind == "sim" and r.times]) == len(PROFILES)
    assert len(suite.suite_rows(quick=True, times_removed=False)) == len([r for r in quick if r.times])
    assert all(r.max_scans == suite.QUICK_REAL_MAX_SCANS for r in quick if r.kind == "real" and r.reference)


def test_kiss_slam_settings_follow_the_issue():
    hand = suite.kiss_slam_config("livox_handheld")
    assert hand["odometry"]["preprocessing"] == {"max_range": 40.0, "deskew": False}
    assert hand["local_mapper"]["splitting_distance"] == 10.0
    assert hand["odometry"]["mapping"]["voxel_size"] == pytest.approx(0.4)  # as KISS-SLAM's own loader fills it
    car = suite.kiss_slam_config("ouster_keyframes")
    assert car["odometry"]["mapping"]["voxel_size"] == pytest.approx(1.0) and "local_mapper" not in car


def _result(odom_rot=1.0, false=0, ate=(1.0, 0.5, 0.6), kiss=0.8):
    traj = {name: {"ate_m": a, "are_deg": 30.0} for name, a in zip(("odometry", "descriptor", "pgat"), ate)}
    loops = {d: {"kept": 3, "true": 3 - false, "false": false, "recall": 0.5} for d in ("descriptor", "pgat")}
    return {"name": "x", "sensor": "hdl64_car", "scans": 10, "errors": [],
            "pgat_slam": {"trajectories": traj, "loops": loops, "fps": 2.0, "odometry_rotation_drift_deg": odom_rot},
            "kiss_slam": {"trajectory": {"ate_m": kiss}, "loops": {"kept": 0, "true": 0, "false": 0}, "fps": 5.0}}


def test_flags():
    assert suite.flags(_result()) == []
    assert any("diverged" in f for f in suite.flags(_result(odom_rot=7.0)))
    assert sum("false closure" in f for f in suite.flags(_result(false=1))) == 2
    assert suite.flags(_result(kiss=0.55)) == ["ATE > KISS-SLAM (pgat)"]
    report = {"quick": True, "command": "c", "machine": {"date": "d", "cpu": "c", "logical_cores": 2,
              "load_average_1_5_15": [1, 1, 1], "git_commit": "abc"}, "wall_s": 60.0, "load_average_end": [1, 1, 1],
              "rows": [_result(false=1) | {"flags": suite.flags(_result(false=1))}], "notes": [],
              "definitions": suite.DEFINITIONS}
    md = suite.to_markdown(report)
    assert "| x | hdl64_car | 10 | - | - | 1.00 | 1.0 | 0.50 | 3/2/1 | 50% |" in md


def test_flags_name_a_missed_divergence_and_a_false_alarm():
    diverged = _result(odom_rot=7.0)
    assert "diverged, not flagged untrusted" in suite.flags(diverged)
    diverged["pgat_slam"]["odometry_health"] = {"trusted": False}
    assert "diverged, not flagged untrusted" not in suite.flags(diverged)
    by_ate = _result(ate=(2.0, 0.5, 0.6), kiss=0.8)  # odometry over 2x KISS-SLAM's (and 1 m): diverged too
    assert "diverged, not flagged untrusted" in suite.flags(by_ate)
    close = _result(ate=(0.3, 0.1, 0.1), kiss=0.1)  # 3x KISS-SLAM's, but 0.3 m: not a divergence
    assert "diverged, not flagged untrusted" not in suite.flags(close)
    alarm = _result(ate=(1.0, 0.5, 0.6), kiss=0.8)
    alarm["pgat_slam"]["odometry_health"] = {"trusted": False}
    assert any("false alarm" in f for f in suite.flags(alarm))
    assert not any("false alarm" in f or "not flagged" in f for f in suite.flags(_result()))


def test_rotation_drift_needs_no_alignment():
    import numpy as np

    from pgat_slam.simulation.walk import _rotation

    n = 20
    yaw = np.linspace(0, 0.5, n)
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, :3, :3] = _rotation(yaw, np.full(n, 0.2), np.zeros(n))  # a tilted start: a constant offset cancels
    gt[:, 0, 3] = np.arange(n)  # a straight line
    est = np.linalg.inv(gt[0]) @ gt
    assert suite.rotation_drift_deg(gt, est) < 1e-4
    est[-1, :3, :3] = est[-1, :3, :3] @ _rotation(np.array([np.deg2rad(7.0)]), np.zeros(1), np.zeros(1))[0]
    assert suite.rotation_drift_deg(gt, est) == pytest.approx(7.0, abs=1e-4)


def test_unknown_row_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown row"):
        suite.run_suite(only=["nope"], out=tmp_path, cache=tmp_path)


def test_one_tiny_row_end_to_end(tmp_path, monkeypatch):
    import pgat_slam.simulation.profiles as profiles

    full = profiles.profile_config
    monkeypatch.setattr(profiles, "profile_config", lambda name, seed, length=None: full(name, seed, 40.0, tiny=True))
    report = suite.run_suite(only=["sim_hdl64_car_s0"], kiss_slam_python="/nonexistent/python", out=tmp_path,
                             cache=tmp_path / "cache")
    row = report["rows"][0]
    assert row["errors"] == [] and row["has_reference"]
    assert set(row["pgat_slam"]["trajectories"]) == {"odometry", "descriptor", "pgat"}
    assert any("KISS-SLAM skipped" in n for n in report["notes"])
    saved = json.loads((tmp_path / "suite_only_sim_hdl64_car_s0.json").read_text())
    assert saved["rows"][0]["name"] == "sim_hdl64_car_s0"
    assert (tmp_path / "suite_only_sim_hdl64_car_s0.png").stat().st_size > 0
    sims = list((tmp_path / "cache" / "suite" / "sim").iterdir())
    assert len(sims) == 1 and sims[0].name.startswith("hdl64_car-s0-")
    stamp = (sims[0] / "pgat_sim.json").stat().st_mtime_ns  # the cache is reused: same folder, not rewritten
    row_obj = next(r for r in suite.suite_rows(quick=False) if r.name == "sim_hdl64_car_s0")
    assert suite.simulated_sequence(row_obj, tmp_path / "cache" / "suite") == sims[0]
    assert (sims[0] / "pgat_sim.json").stat().st_mtime_ns == stamp


def test_a_long_only_list_still_names_a_short_file():
    names = [f"sim_ouster_keyframes_s{k}_notimes" for k in range(8)]
    stem = suite._only_name(names)
    assert len(stem) < 100 and stem.startswith(names[0]) and suite._only_name(names[:2]) == "+".join(names[:2])


def test_a_timeless_view_follows_its_sequence_when_it_is_simulated_again(tmp_path):
    """The *_notimes rows read a folder of links to the row's scans; a sequence simulated again (a new cache
    folder, the same file names) gets its links renewed, not the old sequence's scans."""
    from benchmarks.suite import timeless_view
    from pgat_slam.simulation import SimulationConfig, simulate

    cfg = SimulationConfig.tiny(seed=3)
    cfg.route.length = 20.0
    old = simulate(tmp_path / "old", cfg, progress=False)
    new = simulate(tmp_path / "new", cfg, progress=False)
    view = timeless_view(old, tmp_path / "cache", "row")
    assert all(p.resolve().is_relative_to(old.resolve()) for p in view.iterdir())
    view = timeless_view(new, tmp_path / "cache", "row")
    assert all(p.resolve().is_relative_to(new.resolve()) for p in view.iterdir())
