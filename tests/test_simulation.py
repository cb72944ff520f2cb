"""Tests of the synthetic town, the LiDAR simulator, the route and the sequence writer (tiny configs)."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from pgat_slam.simulation import (
    LidarConfig,
    RouteConfig,
    SimulationConfig,
    World,
    WorldConfig,
    is_simulated,
    load_simulated,
    read_metadata,
    read_scan,
    route_poses,
    simulate,
    writer,
)


def _short(seed: int = 3) -> SimulationConfig:
    cfg = SimulationConfig.tiny(seed=seed)
    cfg.route.length = 120.0
    return cfg


@pytest.fixture(scope="module")
def tiny_seq(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("sim") / "seq", _short(), progress=False)


def _files(seq_dir):
    return {p.relative_to(seq_dir).as_posix(): p.read_bytes() for p in sorted(seq_dir.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_bytes(tiny_seq, tmp_path):
    again = simulate(tmp_path / "again", _short(), progress=False)
    assert _files(tiny_seq) == _files(again)


def test_different_seed_gives_a_different_world():
    a, b = SimulationConfig.tiny(seed=3), SimulationConfig.tiny(seed=4)
    pose = route_poses(a)[10]
    scan_a = World(a.world, a.seed, lidar=a.lidar).scan(pose, np.random.default_rng(0))
    scan_b = World(b.world, b.seed, lidar=b.lidar).scan(pose, np.random.default_rng(0))
    assert scan_a.shape != scan_b.shape or not np.array_equal(scan_a, scan_b)
    assert not np.allclose(route_poses(a)[-1], route_poses(b)[-1])


def _height_map(world: World, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Top-down raycast: (M, 2) cell centres and (M,) height of the first surface hit."""
    xmin, ymin, _, xmax, ymax, zmax = world.bounds
    xy = np.stack(np.meshgrid(np.arange(xmin + step, xmax - step, step), np.arange(ymin + step, ymax - step, step)), -1)
    xy = xy.reshape(-1, 2)
    rays = np.concatenate([xy, np.full((len(xy), 1), zmax + 10), np.tile([0.0, 0.0, -1.0], (len(xy), 1))], 1)
    t = world.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    return xy, zmax + 10 - t


def test_session_moves_cars_but_not_buildings():
    cfg = SimulationConfig.tiny(seed=3)
    w0, w1 = World(cfg.world, cfg.seed, 0, cfg.lidar), World(cfg.world, cfg.seed, 1, cfg.lidar)
    assert not np.array_equal(w0.cars, w1.cars)
    xy, h0 = _height_map(w0)
    _, h1 = _height_map(w1)
    changed = np.abs(h0 - h1) > 1e-3
    assert changed.any()
    cars = np.concatenate([w0.cars, w1.cars])[:, :2]
    near_car = np.min(np.linalg.norm(xy[changed, None] - cars[None], axis=2), axis=1)
    assert near_car.max() < 3.5  # every change lies at a parked car
    assert np.array_equal(World(cfg.world, cfg.seed, 0, cfg.lidar).cars, w0.cars)


def test_layout_is_readable_by_kiss_icp_generic_loader(tiny_seq):
    from kiss_icp.datasets import dataset_factory

    meta = read_metadata(tiny_seq)
    assert is_simulated(tiny_seq) and meta["format"] == "pgat-sim" and meta["seed"] == 3
    assert SimulationConfig.model_validate(meta["config"]) == _short()
    scans, poses, times = load_simulated(tiny_seq)
    assert len(scans) == len(poses) == len(times) == meta["num_scans"] > 100
    assert poses.shape == (len(scans), 4, 4) and np.allclose(poses[:, 3], [0, 0, 0, 1])
    np.testing.assert_allclose(np.diff(times), 0.1, atol=1e-6)
    dataset = dataset_factory("generic", tiny_seq / "velodyne")
    assert len(dataset) == len(scans)
    points, stamps = dataset[5]
    assert points.shape == (len(read_scan(scans[5])), 3) and points.shape[0] > 1000 and len(stamps) == 0
    np.testing.assert_array_equal(points, read_scan(scans[5])[:, :3].astype(np.float64))
    np.testing.assert_allclose(poses, route_poses(_short()), atol=1e-6)


def test_is_simulated_rejects_other_folders(tmp_path):
    assert not is_simulated(tmp_path)
    (tmp_path / "pgat_sim.json").write_text(json.dumps({"format": "something-else"}))
    assert not is_simulated(tmp_path)
    with pytest.raises(ValueError, match="not a simulated sequence"):
        load_simulated(tmp_path / "missing")


def test_tiny_route_revisits_a_place():
    p = route_poses(SimulationConfig.tiny())[:, :3, 3]
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    i, j = np.nonzero(d < 3.0)
    assert np.any(j - i > 50)


def _heading(poses):
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def test_default_route_revisits_in_both_directions_and_in_the_other_lane():
    cfg = SimulationConfig()
    poses = route_poses(cfg)
    p, yaw = poses[:, :2, 3], _heading(poses)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert abs(steps.sum() - cfg.route.length) < 0.01 * cfg.route.length
    assert 1.0 <= np.median(steps) <= 1.5 and steps.max() < 1.6  # 10 Hz at 10-15 m/s
    assert np.abs(np.diff(np.unwrap(yaw))).max() < np.deg2rad(15)  # turns are arcs, not jumps
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    dyaw = np.abs(np.angle(np.exp(1j * (yaw[:, None] - yaw[None]))))
    later = np.arange(len(p))[None] - np.arange(len(p))[:, None] > 200
    same = later & (dyaw < np.deg2rad(10))
    assert np.any(same & (d < 0.5))  # same lane, same direction
    assert np.any(same & (np.abs(d - cfg.world.lane_width) < 0.3))  # other lane, same direction
    assert np.any(later & (dyaw > np.deg2rad(170)) & (d < 12.0))  # opposite direction


def test_route_follows_the_ground():
    cfg = SimulationConfig.tiny(seed=5)
    poses = route_poses(cfg)
    world = World(cfg.world, cfg.seed, lidar=cfg.lidar)
    foot = poses[:, :3, 3] - cfg.lidar.mount_height * poses[:, :3, 2]
    np.testing.assert_allclose(foot[:, 2], world.ground.smooth_height(foot[:, :2]), atol=1e-6)
    np.testing.assert_allclose(
        poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.tile(np.eye(3), (len(poses), 1, 1)), atol=1e-9
    )
    assert np.ptp(poses[:, 2, 3]) > 0.2  # the ground is not flat


def test_scan_points_are_in_range_and_in_the_sensor_frame():
    cfg = SimulationConfig.tiny(seed=3)
    world = World(cfg.world, cfg.seed, lidar=cfg.lidar)
    pose = route_poses(cfg)[40]
    points = world.scan(pose)
    assert points.dtype == np.float32 and points.shape[1] == 4 and len(points) > 0.5 * 16 * 256
    r = np.linalg.norm(points[:, :3], axis=1)
    assert r.max() <= cfg.lidar.max_range and r.min() >= cfg.lidar.min_range
    assert 0.0 <= points[:, 3].min() and points[:, 3].max() <= 1.0
    elevation = np.rad2deg(np.arcsin(points[:, 2] / r))
    assert elevation.min() > cfg.lidar.fov_min_deg - 1 and elevation.max() < cfg.lidar.fov_max_deg + 1
    in_world = points[:, :3].astype(float) @ pose[:3, :3].T + pose[:3, 3]
    below = in_world[points[:, 2] < -1.0]  # the lower returns hit the ground around the car
    assert np.median(np.abs(below[:, 2] - world.ground.height(below[:, :2]))) < 0.1


def test_scan_without_noise_lies_on_the_scene():
    cfg = SimulationConfig.tiny(seed=3)
    cfg.lidar = LidarConfig(beams=16, columns=256, max_range=60.0, range_noise_sigma=0.0, dropout=0.0)
    world = World(cfg.world, cfg.seed, lidar=cfg.lidar)
    pose = route_poses(cfg)[40]
    points = world.scan(pose)[:, :3].astype(float) @ pose[:3, :3].T + pose[:3, 3]
    distance = world.scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert np.percentile(distance, 99) < 0.02
    with pytest.raises(ValueError, match="4x4"):
        world.scan(np.eye(3))


def test_refuses_a_non_empty_folder_unless_overwrite(tiny_seq, tmp_path):
    out = tmp_path / "seq"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    cfg = _short()
    cfg.route.length = 30.0
    with pytest.raises(FileExistsError, match="not empty"):
        simulate(out, cfg, progress=False)
    assert (out / "keep.txt").exists()
    with pytest.raises(FileExistsError, match="not a simulated sequence"):  # a user's folder is never replaced
        simulate(out, cfg, progress=False, overwrite=True)
    assert (out / "keep.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert is_simulated(simulate(empty, cfg, progress=False))
    cfg.route.length = 20.0
    simulate(empty, cfg, progress=False, overwrite=True)  # a simulated sequence is replaced
    assert is_simulated(empty) and sorted(p.name for p in tmp_path.iterdir()) == ["empty", "seq"]


def test_interrupted_run_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def failing_scan(self, pose, rng=None):
        calls.append(1)
        if len(calls) > 5:
            raise RuntimeError("interrupted")
        return np.zeros((10, 4), np.float32)

    monkeypatch.setattr(World, "scan", failing_scan)
    with pytest.raises(RuntimeError, match="interrupted"):
        simulate(tmp_path / "seq", SimulationConfig.tiny(), progress=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "make",
    [
        lambda: LidarConfig(fov_min_deg=5.0, fov_max_deg=2.0),
        lambda: LidarConfig(min_range=50.0, max_range=10.0),
        lambda: LidarConfig(dropout=1.0),
        lambda: LidarConfig(range_noise_sigma=-0.1),
        lambda: LidarConfig(beams=0),
        lambda: WorldConfig(block_min=15.0),
        lambda: WorldConfig(block_min=150.0, block_max=120.0),
        lambda: WorldConfig(ground_resolution=3.0),
        lambda: RouteConfig(speed=3.0),
        lambda: SimulationConfig(seed=-1),
    ],
)
def test_bad_config_is_rejected(make):
    with pytest.raises(ValueError):
        make()


def test_writer_marker_constant_matches_layout(tiny_seq):
    assert (tiny_seq / writer.MARKER).is_file() and (tiny_seq / "velodyne" / "000000.bin").is_file()
    assert not any(p.name.startswith(".") for p in tiny_seq.parent.iterdir())  # no temporary folder left


def test_tiny_route_revisits_its_start_within_the_first_half():
    """The tiny preset laps one block: it is back within 5 m of its start (driven 60+ m earlier) before half
    of its scans, and keeps revisiting for 30+ m so that two consistent closures can be kept."""
    from pgat_slam.simulation.config import SimulationConfig
    from pgat_slam.simulation.route import route_poses

    xy = route_poses(SimulationConfig.tiny())[:, :2, 3]  # (N, 2)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    back = [i for i in range(len(xy)) if s[i] > 60.0 and np.linalg.norm(xy[i] - xy[0]) < 5.0]
    assert back and back[0] < len(xy) / 2
    revisiting = [i for i in range(len(xy)) if s[i] > 60.0
                  and np.min(np.linalg.norm(xy[: np.searchsorted(s, s[i] - 60.0)] - xy[i], axis=1)) < 3.0]
    assert s[revisiting[-1]] - s[revisiting[0]] > 30.0


def test_another_days_traffic_drives_the_same_streets_at_other_speeds():
    day0 = SimulationConfig(route=RouteConfig(length=400.0))  # the default drive's slow-downs (no meshes built)
    day1 = day0.model_copy(update={"route": day0.route.model_copy(update={"traffic": 1})})
    a, b = route_poses(day0)[:, :3, 3], route_poses(day1)[:, :3, 3]
    assert day0.route.traffic == 0
    speed_a, speed_b = (np.linalg.norm(np.diff(p, axis=0), axis=1) for p in (a, b))
    n = min(len(speed_a), len(speed_b))
    assert np.max(np.abs(speed_a[:n] - speed_b[:n])) > 0.05  # m per scan: the slow-downs are elsewhere
    # every position of one day lies on the other day's path (its scans are at most a step apart)
    gap = np.min(np.linalg.norm(b[:, None] - a[None], axis=2), axis=1)
    assert np.max(gap) <= 0.6 * max(speed_a.max(), speed_b.max())


def test_the_routes_own_traffic_is_not_written_so_cache_keys_stay_as_they_were():
    assert "traffic" not in SimulationConfig().model_dump()["route"]  # the demo's cache key hashes this dump
    other = SimulationConfig(route=RouteConfig(traffic=2))
    assert SimulationConfig.model_validate(json.loads(other.model_dump_json())).route.traffic == 2


def _on_path(points: np.ndarray, path: np.ndarray, within: float) -> np.ndarray:
    """Whether each point (N, 2) lies within ``within`` m of the path (M, 2)."""
    from scipy.spatial import cKDTree

    return cKDTree(path).query(points)[0] <= within


@pytest.mark.parametrize("seed", [0, 1])
def test_a_detour_shares_part_of_the_streets_some_of_them_driven_the_other_way(seed):
    """Detour 1 of route variant 0 drives part of the variant's path in the same lane and direction, part of it
    on the other side of the street (within the road, not the lane), and new streets for the rest."""
    def route(detour: int) -> np.ndarray:
        return route_poses(SimulationConfig(seed=seed, route=RouteConfig(length=1500.0, detour=detour)))

    base, other = route(0), route(1)
    xy, base_xy = other[:, :2, 3], base[:, :2, 3]
    step = np.r_[0.0, np.linalg.norm(np.diff(xy, axis=0), axis=1)]
    same_lane = _on_path(xy, base_xy, 2.0)
    same_road = _on_path(xy, base_xy, 15.0)
    assert 0.1 < step[same_lane].sum() / step.sum() < 0.6  # part of the map's streets, the same way
    assert step[same_road & ~same_lane].sum() > 100.0  # a stretch of them the other way
    assert step[~same_road].sum() > 300.0  # and streets the map never drove
    heading = other[:, :2, 0]  # forward axis; driven the other way where it opposes the nearest base heading
    from scipy.spatial import cKDTree

    nearest = cKDTree(base_xy).query(xy)[1]
    opposed = np.sum(heading * base[nearest, :2, 0], axis=1) < -0.9
    assert step[same_road & opposed].sum() > 100.0
    assert np.array_equal(route_poses(SimulationConfig(seed=seed, route=RouteConfig(length=1500.0))), base)


def test_a_detour_needs_room_for_another_route():
    with pytest.raises(ValueError, match="no other placement"):
        route_poses(SimulationConfig.tiny().model_copy(update={"route": RouteConfig(length=300.0, detour=1)}))
    assert "detour" not in SimulationConfig().model_dump()["route"]  # the cache keys of detour 0 stay as they were


def _beyond_outer_street(world: World) -> int:
    """Returns of a horizontal ring of rays cast from the middle of the outer street at the lowest y that land
    beyond that street's outer frontage line (in the margin), within 25 m."""
    grid = world.grid
    x = 0.5 * (grid.xs[0] + grid.xs[1])
    origin = np.array([x, grid.ys[0], world.ground.height(np.array([[x, grid.ys[0]]]))[0] + 1.8])
    angles = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    rays = np.concatenate([np.tile(origin, (len(angles), 1)), np.stack([np.cos(angles), np.sin(angles), 0 * angles], 1)], 1)
    hit = world.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    hit = np.where(np.isfinite(hit), hit, 1e3)  # no hit: far away
    y = origin[1] + hit * np.sin(angles)
    return int(((hit < 25.0) & (y < grid.ys[0] - grid.half_width + 0.5)).sum())


def test_margin_frontage_lines_the_outer_streets_and_keeps_them_clear():
    """With margin_frontage the outer side of an outer street is built up (a facade within 25 m straight across);
    without, it is open land; the street itself stays clear (no hit closer than its half width straight across);
    nothing inside the modelled blocks moves."""
    base = SimulationConfig.tiny(seed=3).world
    worlds = {on: World(base.model_copy(update={"margin_frontage": on}), seed=3) for on in (False, True)}
    assert _beyond_outer_street(worlds[True]) > 20 > _beyond_outer_street(worlds[False])
    assert worlds[True].num_triangles > worlds[False].num_triangles
    grid = worlds[True].grid
    x = 0.5 * (grid.xs[0] + grid.xs[1])
    origin = np.array([[x, grid.ys[0], worlds[True].ground.height(np.array([[x, grid.ys[0]]]))[0] + 1.8, 0, -1, 0]])
    t = worlds[True].scene.cast_rays(o3d.core.Tensor(origin.astype(np.float32)))["t_hit"].numpy()[0]
    assert grid.half_width - 0.5 < t < grid.half_width + 30.0
    inner = np.array([[x, grid.ys[0], origin[0, 2], 0, 1, 0]], np.float32)  # across into the block: same in both
    hits = [w.scene.cast_rays(o3d.core.Tensor(inner))["t_hit"].numpy()[0] for w in worlds.values()]
    assert hits[0] == pytest.approx(hits[1])


def test_azimuth_phase_moves_each_scans_columns_within_one_column():
    """With ``lidar.azimuth_phase`` the same pose scanned twice fires other directions (a free-running spinning
    lidar), all within one column of the fixed pattern; without it the directions repeat; the default world's
    config dump does not name the setting."""
    cfg = SimulationConfig.tiny(seed=3)
    cfg.lidar = LidarConfig(beams=16, columns=256, max_range=60.0, range_noise_sigma=0.0, dropout=0.0)
    pose = route_poses(cfg)[40]

    def azimuths(lidar: LidarConfig, seed: int) -> np.ndarray:
        world = World(cfg.world, cfg.seed, lidar=lidar)
        points = world.scan(pose, np.random.default_rng(seed))
        return np.sort(np.degrees(np.arctan2(points[:, 1], points[:, 0])))

    column = 360.0 / cfg.lidar.columns

    def phase(az: np.ndarray) -> float:
        """The scan's azimuth offset from the fixed column pattern, deg in [0, column): one value per scan."""
        offsets = np.mod(az, column)
        offsets = np.where(offsets > column - 1e-3, offsets - column, offsets)  # wrap values just below a column
        assert np.ptp(offsets) < 1e-3  # every ray of one scan is shifted alike
        return float(np.median(offsets))

    fixed = [azimuths(cfg.lidar, s) for s in (0, 1)]
    assert abs(phase(fixed[0])) < 1e-3 and abs(phase(fixed[1])) < 1e-3
    phased = cfg.lidar.model_copy(update={"azimuth_phase": True})
    a, b = phase(azimuths(phased, 0)), phase(azimuths(phased, 1))
    assert 0.0 <= a < column and 0.0 <= b < column and abs(a - b) > 1e-3
    assert "azimuth_phase" not in SimulationConfig().model_dump()["lidar"]
    assert LidarConfig.model_validate(phased.model_dump()).azimuth_phase
