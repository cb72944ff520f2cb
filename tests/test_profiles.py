"""The simulator's sensor and motion profiles (tiny versions): field of view, points per scan, keyframe spacing,
time gaps, the walk's revisit, and that every profile reads back through open_sequence with its ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pgat_slam.io.datasets import open_sequence
from pgat_slam.simulation import read_metadata
from pgat_slam.simulation.config import KeyframeConfig
from pgat_slam.simulation.profiles import PROFILES, profile_config, simulate_profile


def _angles(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) sensor-frame points -> azimuth and elevation (N,), degrees."""
    r = np.linalg.norm(points, axis=1)
    return np.degrees(np.arctan2(points[:, 1], points[:, 0])), np.degrees(np.arcsin(points[:, 2] / r))


def _rotation_deg(poses: np.ndarray) -> np.ndarray:
    """Rotation angle between consecutive poses (N - 1,), degrees."""
    R = np.einsum("nij,nkj->nik", poses[1:, :3, :3], poses[:-1, :3, :3])
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    root = tmp_path_factory.mktemp("profiles")
    out = {}
    for name in PROFILES:
        cfg = profile_config(name, seed=1, tiny=True)
        if name == "ouster_keyframes":  # stop often enough that a 300 m drive has some
            cfg.keyframes = KeyframeConfig(stop_every=60.0)
        out[name] = open_sequence(simulate_profile(root / name, cfg, progress=False))
    return out


def test_every_profile_reads_back_with_ground_truth(sequences):
    for name, seq in sequences.items():
        assert len(seq) > 20, name
        assert seq.gt_poses is not None and seq.gt_poses.shape == (len(seq), 4, 4)
        assert seq.times is not None and np.all(np.diff(seq.times) > 0), name
        assert read_metadata(seq.source)["profile"] == name
        points, _ = seq[0]
        assert points.shape[1] == 3 and len(points) > 100


def test_livox_handheld_scans_and_walk(sequences):
    seq = sequences["livox_handheld"]
    counts, az, el = [], [], []
    for i in range(0, len(seq), 10):
        points, _ = seq[i]
        a, e = _angles(points)
        counts.append(len(points))
        az.append(np.abs(a).max())
        el.append(np.abs(e).max())
    assert 3000 <= np.median(counts) <= 5400 and max(counts) <= 5400
    assert min(len(seq[i][0]) for i in range(len(seq))) > 1500  # never walled in (no object on the path)
    assert 33.0 < np.max(az) <= 35.3  # a 70.4 deg wide rosette
    assert np.max(el) <= 33.1
    first, second = seq[0][0], seq[1][0]  # non-repetitive: the next scan samples other directions
    assert not np.allclose(_angles(first[:500])[0], _angles(second[:500])[0], atol=0.5)

    poses, times = seq.gt_poses, seq.times
    spacing = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert 0.15 <= np.median(spacing) <= 0.5  # hku1: 0.19
    dt = np.diff(times)
    assert dt.min() >= 0.3 - 1e-6 and dt.max() <= 0.5 + 1e-6
    rotation = _rotation_deg(poses)
    assert 4.0 <= np.median(rotation) <= 12.0
    heights = poses[:, 2, 3]
    assert np.ptp(heights) < 2.0  # a walker on gentle ground
    # the walk returns to its start: some late keyframe lies within 1 m of the first
    late = poses[len(poses) // 2 :, :3, 3]
    assert np.min(np.linalg.norm(late - poses[0, :3, 3], axis=1)) < 1.0


def test_ouster_keyframes_spacing_gaps_and_stops(sequences):
    seq = sequences["ouster_keyframes"]
    counts = []
    for i in range(0, len(seq), 5):
        points, _ = seq[i]
        a, e = _angles(points)
        counts.append(len(points))
        assert np.abs(e).max() <= 16.7
    assert a.min() < -170 and a.max() > 170  # 360 deg
    assert 5000 <= np.median(counts) <= 16000
    spacing = np.linalg.norm(np.diff(seq.gt_poses[:, :3, 3], axis=0), axis=1)
    assert 4.0 <= np.median(spacing) <= 8.5
    dt = np.diff(seq.times)
    assert np.max(dt) >= 10.0  # at least one stop: tens of seconds between keyframes
    assert np.max(_rotation_deg(seq.gt_poses)) < 25.0  # keyframes also on turning (riverside: at most 18 deg)
    speed = spacing / dt
    assert speed.max() <= 17.0 + 1e-6  # never faster than the car drives


def test_hdl64_car_every_scan_at_10hz(sequences):
    seq = sequences["hdl64_car"]
    assert np.allclose(np.diff(seq.times), 0.1)
    points, _ = seq[5]
    a, e = _angles(points)
    assert a.min() < -170 and a.max() > 170 and e.max() < 2.5 and e.min() > -25.5
    assert np.median(np.linalg.norm(np.diff(seq.gt_poses[:, :3, 3], axis=0), axis=1)) < 2.0


def test_same_profile_and_seed_gives_identical_bytes(tmp_path):
    cfg = profile_config("livox_handheld", seed=4, length=25.0, tiny=True)
    a = simulate_profile(tmp_path / "a", cfg, progress=False)
    b = simulate_profile(tmp_path / "b", cfg, progress=False)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files and all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    c = simulate_profile(tmp_path / "c", profile_config("livox_handheld", seed=5, length=25.0, tiny=True), progress=False)
    assert (a / "poses.txt").read_bytes() != (c / "poses.txt").read_bytes()


def test_cli_profile_option(tmp_path):
    runner = CliRunner()
    out = tmp_path / "walk"
    result = runner.invoke(app, ["simulate", str(out), "--profile", "livox_handheld", "--seed", "2", "--length", "25", "--tiny"])
    assert result.exit_code == 0, result.output
    assert open_sequence(out).gt_poses is not None
    bad = runner.invoke(app, ["simulate", str(tmp_path / "x"), "--profile", "velodyne"])
    assert bad.exit_code == 2 and "unknown profile" in " ".join(bad.output.split())
    assert not (tmp_path / "x").exists()
    mixed = runner.invoke(app, ["simulate", str(tmp_path / "y"), "--profile", "hdl64_car", "--variant", "1"])
    assert mixed.exit_code == 2 and not (tmp_path / "y").exists()


def _yaw_rate_deg_per_scan(poses: np.ndarray) -> np.ndarray:
    """Signed yaw of each scan-to-scan step (N - 1,), degrees."""
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    return np.degrees(np.arctan2(rel[:, 1, 0], rel[:, 0, 0]))


@pytest.mark.parametrize("seed", [0, 1])
def test_car_profiles_steer_like_a_car(seed):
    """Corners are entered along clothoids: the yaw rate changes by at most the car's yaw acceleration per scan
    (KITTI 05/06: at most 0.76 deg per scan at 10 Hz), while the corners are still driven at the yaw rate a car
    reaches (KITTI: 3.4-4.2 deg per scan), so the route is not slowed to make odometry easy."""
    from pgat_slam.simulation.profiles import CAR_MAX_YAW_ACCEL_DPS2
    from pgat_slam.simulation.route import route_poses

    for name in ("hdl64_car", "ouster_keyframes"):
        sim = profile_config(name, seed=seed).sim
        yaw = _yaw_rate_deg_per_scan(route_poses(sim))
        dt = 1.0 / sim.route.rate_hz
        assert np.max(np.abs(np.diff(yaw))) <= 1.1 * CAR_MAX_YAW_ACCEL_DPS2 * dt * dt
        if name == "hdl64_car":  # every scan: the corners' own yaw rate shows (keyframes sample it too sparsely)
            assert np.max(np.abs(yaw)) > 2.0
        # the same corners without the limit: the yaw rate jumps by the whole corner's rate in a scan or two
        circular = sim.model_copy(update={"route": sim.route.model_copy(update={"max_yaw_accel_dps2": None})})
        assert np.max(np.abs(np.diff(_yaw_rate_deg_per_scan(route_poses(circular))))) > 1.0


def test_clothoid_corner_joins_both_roads():
    """A clothoid corner starts and ends on the two straight roads, tangent to them, with continuous heading."""
    from pgat_slam.simulation.route import _smooth_path

    vertices = np.array([[0.0, 0.0], [50.0, 0.0], [50.0, -40.0], [10.0, -40.0]])  # two right turns
    xy, heading, curvature = _smooth_path(vertices, 10.0, step=0.2, transition=5.0)
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert steps.max() < 0.25  # no jump where a corner meets a road
    assert np.max(np.abs(np.diff(heading))) < np.deg2rad(2.0)
    assert np.isclose(heading[-1], heading[0] - np.pi)  # turned by -180 deg in all
    assert np.max(np.abs(curvature)) <= 1 / 10.0 + 1e-9
    on_roads = (np.abs(xy[:, 1]) < 1e-6) | (np.abs(xy[:, 0] - 50.0) < 1e-6) | (np.abs(xy[:, 1] + 40.0) < 1e-6)
    assert on_roads[0] and on_roads[-1] and np.sum(~on_roads) > 0
    # curvature ramps: it takes at least the transition length to reach the arc's curvature
    first = np.argmax(np.abs(curvature) > 0)
    full = np.argmax(np.abs(curvature) >= 0.99 / 10.0)
    assert np.sum(steps[first:full]) >= 0.9 * 5.0


def test_default_world_keeps_circular_corners():
    """The default world (demo, P-GAT training data) is not changed by the car profiles' steering limit."""
    from pgat_slam.simulation import SimulationConfig

    assert SimulationConfig().route.max_yaw_accel_dps2 is None
    assert SimulationConfig().route.transition_length == 0.0
