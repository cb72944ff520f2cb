"""Synthetic town and spinning-LiDAR simulator: the project's built-in data (demo, tests, P-GAT training).

``simulate(out_dir, config)`` writes a KITTI-style sequence; ``World(...).scan(pose)`` and
``route_poses(config)`` give scans and ground truth without writing anything.
"""

from pgat_slam.simulation.config import LidarConfig, RouteConfig, SimulationConfig, WorldConfig
from pgat_slam.simulation.lidar import Lidar
from pgat_slam.simulation.route import route_poses
from pgat_slam.simulation.world import World, parked_cars, street_grid
from pgat_slam.simulation.writer import (
    is_simulated,
    load_poses_kitti,
    load_simulated,
    read_metadata,
    read_scan,
    scan_rng,
    simulate,
)

__all__ = [
    "Lidar",
    "LidarConfig",
    "RouteConfig",
    "SimulationConfig",
    "World",
    "WorldConfig",
    "is_simulated",
    "load_poses_kitti",
    "load_simulated",
    "parked_cars",
    "read_metadata",
    "read_scan",
    "route_poses",
    "scan_rng",
    "simulate",
    "street_grid",
]
