"""Sensor and motion profiles: simulated sequences shaped like the real recordings of each sensor class.

``profile_config(name, seed, length=None, tiny=False)`` gives the typed configuration of one sequence and
``simulate_profile(out_dir, config)`` writes it in the layout ``pgat-slam simulate`` always writes (read back
by ``open_sequence`` with its ground truth). Each profile names the sensor class whose pipeline config it
is run with (``SENSOR_CLASS``). How each profile compares with the real recording it imitates (keyframe
spacing, rotation between keyframes, structure around the sensor) is in docs/simulator.md.

livox_handheld
    A Livox Avia carried by a walking person, keyframes only (like hku1_livox_loop): a rosette of 5400 rays in a
    70.4 x 66 deg field of view at 1.5 m height, starting from standing still, walking 0.5-1.3 m/s with a keyframe
    every 0.3-0.5 s, looking left and right and pitching, slowing in corners and looking where it turns, once
    around a campus loop with an indoor passage, and up to 8 m past the start (the revisit). 60-150 m walks;
    default 100 m.
ouster_keyframes
    An Ouster OS1-64 on a car, keyframes only (like mulran_riverside02_ouster): 64 beams over +-16.6 deg, 1024
    columns thinned at random to 30 %, 1.9 m mount, a keyframe every 6 m (log-normal) or sooner after 15 deg of
    turning, 20 % of them followed by a 15-60 m gap, a 10-25 s stop every 500 m on average, driving at up to
    17 m/s (15 m corner arcs, entered along clothoids as in every car profile) in a town of 60-85 m blocks whose
    route revisits streets in both directions; the town is the simulator's default one (an open field band, no
    buildings along the outer side of the outer streets). Default 1 km.
hdl64_car
    The simulator's own HDL-64E car (the default LiDAR and drive: every scan at 10 Hz), steering like a car
    (corners along clothoids, the yaw rate's change bounded by ``route.max_yaw_accel_dps2``), in a town of 45-60 m
    blocks so that a 0.5 km route revisits streets (then the first street again, same direction). The town is
    furnished like KITTI's residential streets: one lane each way, cars parked along both kerbs, trees along every
    street, buildings on both sides of every street (also the outer ones), no open field band. Default 500 m;
    the development suite drives 1 km.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pgat_slam.simulation.campus import Campus
from pgat_slam.simulation.config import (
    CampusConfig,
    CarProfileConfig,
    KeyframeConfig,
    LidarConfig,
    RosetteConfig,
    RouteConfig,
    SimulationConfig,
    WalkConfig,
    WalkProfileConfig,
    WorldConfig,
)
from pgat_slam.simulation.keyframes import select_keyframes
from pgat_slam.simulation.route import route_poses
from pgat_slam.simulation.walk import walk_keyframes
from pgat_slam.simulation.world import World
from pgat_slam.simulation.writer import check_out_dir, scan_rng, write_sequence

PROFILES = ("livox_handheld", "ouster_keyframes", "hdl64_car")
SENSOR_CLASS = {  # profile -> the sensor class (and so the pipeline config) it imitates
    "livox_handheld": "livox_handheld",
    "ouster_keyframes": "ouster_keyframes",
    "hdl64_car": "hdl64_car",
}
_WALK_NOISE_STREAM = 2100
VERSION = 4  # bump when a profile's output changes for the same config (caches key on it)
# How a car steers: its yaw rate changes at most this fast (deg/s^2), so corners are entered and left along
# clothoids. KITTI odometry 05/06 (../shared/data/real/kitti_bev, 10 Hz): the yaw rate reaches 3.4-4.2 deg per
# scan, and changes from one scan to the next by at most 0.76 deg (99.9th percentile 0.36-0.38): 36-38 deg/s^2.
# The default world (demo, P-GAT training data) keeps its circular corners (RouteConfig's default None).
CAR_MAX_YAW_ACCEL_DPS2 = 35.0


def _compact_town(tiny: bool, block_min: float, block_max: float, furnished: bool = False) -> WorldConfig:
    """A town of small blocks, so that a 0.5-1 km route revisits streets (a lap of the route's figure is about
    eight blocks). ``furnished``: residential streets as KITTI's (one lane each way, cars parked along both kerbs,
    trees along every street, buildings on both sides of every street, no open field band); see the hdl64_car profile above."""
    if tiny:
        return SimulationConfig.tiny().world
    town = WorldConfig(block_min=block_min, block_max=block_max, margin=50.0, building_height_max=25.0)
    if furnished:
        town = town.model_copy(update={"open_band": False, "margin_frontage": True, "lanes_per_direction": 1,
                                       "sidewalk_width": 2.0, "street_tree_probability": 1.0,
                                       "parking_probability": 0.9})
    return WorldConfig.model_validate(town.model_dump())  # model_copy does not run the size checks


def profile_config(name: str, seed: int = 0, length: float | None = None, tiny: bool = False):
    """The configuration (CarProfileConfig or WalkProfileConfig) of profile ``name`` for world seed ``seed``;
    ``length``: route length, m (default: the profile's); ``tiny``: a small world and short route for tests."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile '{name}'; choose one of {', '.join(PROFILES)}")
    if length is not None and length <= 0:
        raise ValueError(f"length must be positive, got {length}")
    if name == "livox_handheld":
        walked = length or (40.0 if tiny else 100.0)
        walk = WalkConfig(length=walked, overlap=min(8.0, 0.12 * walked))  # hku1 walks ~8 m of its 63 m twice
        return WalkProfileConfig(profile=name, seed=seed, campus=CampusConfig(), walk=walk, lidar=RosetteConfig())
    tiny_route = SimulationConfig.tiny().route.model_copy(update={"figure": "town"})  # profiles drive the town figure
    if name == "ouster_keyframes":
        lidar = LidarConfig(beams=64, fov_min_deg=-16.6, fov_max_deg=16.6, columns=1024, min_range=0.8,
                            max_range=120.0, range_noise_sigma=0.03, dropout=0.7, mount_height=1.9, azimuth_phase=True)
        route = tiny_route.model_copy(update={"length": length or 300.0}) if tiny else RouteConfig(length=length or 1000.0, cruise_speed=17.0, turn_radius=15.0)
        route = route.model_copy(update={"max_yaw_accel_dps2": CAR_MAX_YAW_ACCEL_DPS2})
        sim = SimulationConfig(seed=seed, world=_compact_town(tiny, 60.0, 85.0), lidar=lidar, route=route)
        return CarProfileConfig(profile=name, sim=sim, keyframes=KeyframeConfig())
    route = tiny_route.model_copy(update={"length": length or 120.0}) if tiny else RouteConfig(length=length or 500.0)
    route = route.model_copy(update={"max_yaw_accel_dps2": CAR_MAX_YAW_ACCEL_DPS2})
    lidar = (SimulationConfig.tiny().lidar if tiny else LidarConfig()).model_copy(update={"azimuth_phase": True})
    return CarProfileConfig(profile=name, sim=SimulationConfig(seed=seed, world=_compact_town(tiny, 45.0, 60.0, True), lidar=lidar,
                                                                     route=route))


def simulate_profile(out_dir: Path, config: CarProfileConfig | WalkProfileConfig, progress: bool = True,
                     overwrite: bool = False) -> Path:
    """Simulate the sequence of ``config`` and write it to ``out_dir`` (atomically); returns ``out_dir``."""
    check_out_dir(out_dir, overwrite)
    meta = {"profile": config.profile, "kind": config.kind}
    if isinstance(config, WalkProfileConfig):
        poses, times = walk_keyframes(config)
        campus = Campus(config)

        def scan(i: int, pose: np.ndarray) -> np.ndarray:
            rng = np.random.default_rng([config.seed, _WALK_NOISE_STREAM + config.session, i])
            return campus.scan(pose, rng, i)

        meta |= {"seed": config.seed, "session": config.session, "world_bounds": campus.bounds,
                 "frame": "poses are T_world_sensor in the campus frame of the seed"}
    else:
        sim = config.sim
        poses = route_poses(sim)  # (N, 4, 4) at the sensor rate
        times = np.arange(len(poses)) / sim.route.rate_hz
        index = np.arange(len(poses))
        if config.keyframes is not None:
            index, times = select_keyframes(poses, times, config.keyframes, sim.seed, sim.route.variant)
            poses = poses[index]
        world = World.from_config(sim)

        def scan(i: int, pose: np.ndarray) -> np.ndarray:
            return world.scan(pose, scan_rng(sim, int(index[i])))

        meta |= {"seed": sim.seed, "session": sim.session, "route_variant": sim.route.variant,
                 "world_bounds": world.bounds,
                 "frame": "poses are T_world_sensor in the world frame shared by all sessions and variants of a seed"}
    meta["config"] = config.model_dump(mode="json")
    return write_sequence(out_dir, poses, times, scan, meta, progress, overwrite)
