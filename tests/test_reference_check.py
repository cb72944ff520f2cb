"""benchmarks.reference_check: a reference that moves sideways to its own heading is caught, a car's is not."""

import numpy as np

from benchmarks.reference_check import check, consistent_prefix, side_slip_deg
from pgat_slam.io.poses import write_kitti


def _drive(n: int, slip_from: int | None = None, slip_deg: float = 90.0) -> np.ndarray:
    """A car driving a gentle arc, its sensor facing backwards (as on the MulRan car); from ``slip_from`` on the
    positions keep turning while the heading stays (a reference whose position slid away)."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    heading, p = 0.0, np.zeros(3)
    for k in range(n):
        c, s = np.cos(heading + np.pi), np.sin(heading + np.pi)  # sensor x axis points backwards
        poses[k, :2, :2] = [[c, -s], [s, c]]
        poses[k, :3, 3] = p
        move = heading + (np.radians(slip_deg) if slip_from is not None and k >= slip_from else 0.0)
        p = p + 5.0 * np.array([np.cos(move), np.sin(move), 0.0])
        heading += np.radians(0.5)
    return poses


def test_a_car_has_little_side_slip_and_a_sliding_reference_much():
    slip, length = side_slip_deg(_drive(60), min_step=1.0)
    assert np.nanmax(slip) < 1.0 and np.allclose(length, 5.0)
    slip, _ = side_slip_deg(_drive(60, slip_from=40, slip_deg=60.0), min_step=1.0)
    assert np.nanmax(slip[:39]) < 1.0 and np.all(slip[40:] > 55.0)


def test_the_prefix_ends_at_the_first_run_of_inconsistent_steps():
    bad = np.zeros(20, dtype=bool)
    bad[5] = True  # isolated: ignored
    bad[12:16] = True
    assert consistent_prefix(bad, run=3) == 13  # poses 0..12: step 12 (pose 12 -> 13) is the first bad one
    assert consistent_prefix(np.zeros(20, dtype=bool), run=3) == 21


def test_check_measures_trajectories_on_the_consistent_prefix(tmp_path):
    ref = _drive(50, slip_from=30)
    write_kitti(tmp_path / "ref.txt", ref)
    odometry = _drive(50)  # follows the heading: right where the reference is right
    write_kitti(tmp_path / "odom.txt", odometry)
    r = check(tmp_path / "ref.txt", {"odometry": tmp_path / "odom.txt"}, vehicle=True)
    assert r["consistent_prefix"] == 31
    assert r["ate"]["odometry"]["prefix_m"] < 1e-6 < r["ate"]["odometry"]["whole_m"]
    assert check(tmp_path / "ref.txt", {}, vehicle=False)["consistent_prefix"] == 50


def test_the_suite_reports_ate_on_the_prefix_only_where_the_reference_slid(tmp_path):
    from benchmarks.suite import reference_prefix

    odometry = _drive(50)
    write_kitti(tmp_path / "x_odometry_poses_kitti.txt", odometry)
    r = reference_prefix(_drive(50, slip_from=30), tmp_path, kiss_poses=odometry)
    assert (r["poses"], r["of"]) == (31, 50)
    assert r["odometry_ate_m"] < 1e-6 and r["kiss_slam_ate_m"] < 1e-6 and r["odometry_rotation_drift_deg"] < 1e-3
    clean = reference_prefix(_drive(50), tmp_path, kiss_poses=None)
    assert clean["poses"] == clean["of"] == 50 and "odometry_ate_m" not in clean


def test_the_flags_judge_a_row_on_the_poses_before_its_reference_slid():
    from benchmarks.suite import flags

    row = {"pgat_slam": {"trajectories": {"odometry": {"ate_m": 250.0}, "descriptor": {"ate_m": 250.0},
                                          "pgat": {"ate_m": 250.0}},
                         "odometry_rotation_drift_deg": 20.0, "odometry_health": {"trusted": False}},
           "kiss_slam": {"trajectory": {"ate_m": 240.0}}}
    assert "ATE > KISS-SLAM (descriptor, pgat)" in flags(row) and "odometry diverged (20.0 deg)" in flags(row)
    row["reference_prefix"] = {"poses": 170, "of": 281, "odometry_ate_m": 6.0, "descriptor_ate_m": 6.0,
                               "pgat_ate_m": 6.0, "kiss_slam_ate_m": 55.0, "odometry_rotation_drift_deg": 4.0}
    judged = flags(row)
    assert not any("ATE > KISS-SLAM" in f or "diverged (" in f for f in judged), judged
    assert any("false alarm" in f for f in judged), judged  # untrusted although its odometry held there
