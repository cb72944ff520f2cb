"""First guesses that need no constant velocity: the coarse alignment finds a known yaw and shift between two
scans of a small synthetic scene, and a registration across a long gap recovers the step that the constant
velocity misses (the same scans, with the guesses off, do not)."""

from __future__ import annotations

import numpy as np
import pytest

from pgat_slam.metrics import pose_difference
from pgat_slam.odometry.odometry import (
    Odometry,
    OdometryConfig,
    OdometryPriorsConfig,
    coarse_alignments,
    voxel_centroids,
)


def scene(seed: int = 0) -> np.ndarray:
    """(N, 3) a street-like scene: a ground grid and boxes of random size along both sides, irregularly spaced."""
    rng = np.random.default_rng(seed)
    g = np.mgrid[-60:140:0.5, -30:30:0.5].reshape(2, -1).T
    parts = [np.column_stack([g, rng.normal(0, 0.02, len(g))])]
    for side in (-1, 1):
        x = -60.0
        while x < 140:
            length, depth, height = rng.uniform(4, 15), rng.uniform(3, 8), rng.uniform(3, 12)
            y0 = side * rng.uniform(8, 12)
            u, v = np.meshgrid(np.arange(0, length, 0.3), np.arange(0, height, 0.3))
            face = np.column_stack([x + u.ravel(), np.full(u.size, y0), v.ravel()])  # the facade facing the street
            w, v2 = np.meshgrid(np.arange(0, depth, 0.3), np.arange(0, height, 0.3))
            ends = [np.column_stack([np.full(w.size, x + e), y0 + side * w.ravel(), v2.ravel()]) for e in (0, length)]
            parts += [face, *ends]
            x += length + rng.uniform(1, 10)
    for _ in range(40):  # poles
        p = rng.uniform([-60, -9], [140, 9])
        z = np.arange(0, 5, 0.2)
        parts.append(np.column_stack([np.full(z.size, p[0]), np.full(z.size, p[1]), z]))
    return np.concatenate(parts)


def pose(x: float, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, 1.8]
    return T


def scan(world: np.ndarray, T: np.ndarray, max_range: float = 50.0) -> np.ndarray:
    """(M, 3) the scene's points within ``max_range`` of pose ``T`` (4, 4), in its sensor frame."""
    local = (world - T[:3, 3]) @ T[:3, :3]
    return local[np.linalg.norm(local, axis=1) < max_range]


def test_voxel_centroids_average_each_cell():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.2, 0.2], [100.0, 0, 0]])
    c = voxel_centroids(pts, 1.0, 50.0)
    assert sorted(map(tuple, np.round(c, 3))) == [(0.2, 0.2, 0.2), (1.5, 0.2, 0.2)]


@pytest.mark.parametrize("step", [(20.0, 3.0, 12.0), (6.0, -1.0, -20.0), (4.0, 0.0, 0.0)])
def test_coarse_alignment_finds_a_known_yaw_and_shift(step):
    world = scene()
    a, b = pose(0.0), pose(*step)
    truth = np.linalg.inv(a) @ b  # T_a_b: scan b in scan a's frame
    cands = coarse_alignments(scan(world, b), scan(world, a), OdometryPriorsConfig(coarse_radius_m=50.0))
    assert cands, "no candidate"
    m, deg = pose_difference(truth, cands[0])
    assert m < 1.5 and deg < 2.5, (m, deg)


def test_coarse_alignment_searches_around_a_predicted_far_shift():
    world = scene()
    a, b = pose(0.0), pose(42.0, 1.0, 5.0)
    cfg = OdometryPriorsConfig(coarse_radius_m=50.0, coarse_max_shift_m=20.0)
    truth = np.linalg.inv(a) @ b
    near = coarse_alignments(scan(world, b), scan(world, a), cfg)
    assert all(pose_difference(truth, T)[0] > 5 for T in near), "42 m is beyond the 20 m search: nothing should fit"
    far = coarse_alignments(scan(world, b), scan(world, a), cfg, centers=[np.array([40.0, 0.0])])
    assert pose_difference(truth, far[0])[0] < 1.5


def _run(mode: str) -> tuple[np.ndarray, np.ndarray, Odometry]:
    """Scans at x = 0, 3, 6 m one second apart, then one at 26 m after 1 s (a 20 m jump the constant velocity
    puts at 9 m) and one more at 29 m; returns (truth (5, 4, 4), estimate (5, 4, 4), the odometry)."""
    world = scene(1)
    cfg = OdometryConfig()
    cfg.data.max_range, cfg.data.deskew = 50.0, False
    cfg.mapping.voxel_size = 0.5
    cfg.health.enabled = False
    cfg.priors.mode = mode
    odo = Odometry(cfg)
    truth = np.stack([pose(x) for x in (0.0, 3.0, 6.0, 26.0, 29.0)])
    est = np.stack([odo.register(scan(world, T), time=float(t)) for t, T in enumerate(truth)])
    return truth, est, odo


def test_a_long_gap_is_registered_from_the_coarse_guess_and_missed_without_it():
    truth, est, odo = _run("always")
    rel = lambda P: np.linalg.inv(P[0]) @ P[-1]
    assert pose_difference(rel(truth), rel(est))[0] < 0.5
    truth, est, _ = _run("off")
    assert pose_difference(rel(truth), rel(est))[0] > 5.0, "the scene should defeat the constant velocity"


def test_gap_detection_follows_the_time_step():
    odo = Odometry(OdometryConfig())
    odo._last_dt, odo._period = 0.1, 0.1
    odo.health.scans = 10
    assert not odo._is_gap(0.1) and not odo._is_gap(0.12)
    assert odo._is_gap(0.5) and odo._is_gap(0.02)
    assert not odo._is_gap(None), "no time stamps: KISS-ICP's own guess"


def test_a_guess_that_reverses_fast_is_dropped():
    odo = Odometry(OdometryConfig())
    last = np.eye(4)
    last[0, 3] = 5.0  # moving forward along x
    back, forward = np.eye(4), np.eye(4)
    back[0, 3], forward[0, 3] = -20.0, 30.0
    assert odo._reverses(back, last, dt=1.0)
    assert not odo._reverses(forward, last, dt=1.0)
    assert not odo._reverses(back, last, dt=10.0), "20 m back in 10 s is within 2 m/s (+1 m)"


def test_a_bare_yaml_off_switches_the_guesses_off(tmp_path):
    from pgat_slam.config import load_config

    path = tmp_path / "c.yaml"
    path.write_text("odometry:\n  priors:\n    mode: off\n")
    assert load_config(path).odometry.priors.mode == "off"


def _gap_health(judge_gaps: bool, monkeypatch, free_space: bool = True) -> tuple[np.ndarray, np.ndarray, Odometry]:
    """Scans every 3 m one second apart, then one 27 m on after 9 s (same speed, a keyframe gap), 30 m range, health
    on; returns (truth, estimate, the odometry)."""
    world = scene(2)
    cfg = OdometryConfig()
    cfg.data.max_range, cfg.data.deskew = 30.0, False
    cfg.mapping.voxel_size = 0.5
    cfg.priors.mode = "always"
    if not free_space:
        cfg.health.free_space_margin = None
    odo = Odometry(cfg)
    if not judge_gaps:  # the health check as if it could not tell a gap from a constant-rate step by its time
        monkeypatch.setattr(odo, "_is_gap", lambda dt: False)
    times = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 15.0]
    truth = np.stack([pose(3.0 * t) for t in times])
    est = np.stack([odo.register(scan(world, T, max_range=30.0), time=t) for t, T in zip(times, truth)])
    return truth, est, odo


def _last_step_error(truth: np.ndarray, est: np.ndarray) -> float:
    return pose_difference(np.linalg.inv(truth[-2]) @ truth[-1], np.linalg.inv(est[-2]) @ est[-1])[0]


def test_a_right_registration_after_a_gap_is_not_reported_as_a_failure(monkeypatch):
    """The scan after a gap overlaps the previous scan less however right its pose is: the inlier-collapse check
    must not call it a failure (the step bounds still apply). The time gap says so, and without it the free-space
    check does (the two scans do not contradict each other's free space); with neither, it is a failure."""
    truth, est, odo = _gap_health(True, monkeypatch)
    assert _last_step_error(truth, est) < 0.5
    assert odo.health.failures == 0, odo.health.records
    _, est, odo = _gap_health(False, monkeypatch)  # the same right pose, no time gap to excuse it
    assert _last_step_error(truth, est) < 0.5
    assert odo.health.failures == 0, odo.health.records
    _, est, odo = _gap_health(False, monkeypatch, free_space=False)
    assert _last_step_error(truth, est) < 0.5
    assert odo.health.failures == 1 and "inlier share" in odo.health.records[0].why


def test_coarse_alignment_spends_its_candidates_on_admissible_steps():
    """A filter on the steps (the odometry's: nothing backwards) is applied before the best are picked, so a
    well-fitting step the caller would drop does not take the place of the right one."""
    world = scene()
    a, b = pose(0.0), pose(12.0, 0.5, 4.0)
    truth = np.linalg.inv(a) @ b
    cfg = OdometryPriorsConfig(coarse_radius_m=50.0, coarse_candidates=1)
    ahead = coarse_alignments(scan(world, b), scan(world, a), cfg, admissible=lambda T: T[0, 3] > 5.0)
    assert ahead and ahead[0][0, 3] > 5.0
    assert pose_difference(truth, ahead[0])[0] < 1.5
    assert coarse_alignments(scan(world, b), scan(world, a), cfg, admissible=lambda T: False) == []



def _first_corner(tmp_path, structure: bool, monkeypatch) -> tuple[float, Odometry]:
    """The default world's first corner scanned at 4 Hz: its circular arc starts turning 7.8 deg a scan from one scan to
    the next, which the constant velocity misses. Returns (largest rotation error, deg, the odometry)."""
    import pgat_slam.odometry.odometry as odometry
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.config import SimulationConfig
    from pgat_slam.simulation import simulate

    if not structure:  # the structure share made the share of all points, i.e. the check without it
        monkeypatch.setattr(odometry, "_structure_points", lambda points: points)
    sim = SimulationConfig()
    sim.route.rate_hz, sim.route.length = 4.0, 260.0
    seq = open_sequence(simulate(tmp_path / "corner", sim, progress=False))
    odo = Odometry(OdometryConfig())
    odo.set_scan_period(0.25)
    worst = 0.0
    for i in range(len(seq)):
        points, stamps = seq[i]
        est = odo.register(points, stamps, float(seq.times[i]))
        err = np.linalg.inv(np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses[i]) @ est
        worst = max(worst, pose_difference(np.eye(4), err)[1])
    return worst, odo


@pytest.mark.slow
def test_a_turn_the_constant_velocity_missed_is_flagged_by_the_structure_share_and_recovered(tmp_path, monkeypatch):
    err, odo = _first_corner(tmp_path, True, monkeypatch)
    assert err < 5.0, err
    assert odo.health.recovered >= 1
    assert any("structure inlier share" in r.why for r in odo.health.records)
    blind, odo = _first_corner(tmp_path / "without", False, monkeypatch)
    assert blind > 30.0 and odo.health.failures == 0, "the share of all points (mostly ground) should not see it"
