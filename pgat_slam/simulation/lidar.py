"""Simulated LiDARs, raycast in an open3d scene from a single pose (no motion distortion).

``Lidar``: a spinning multi-beam sensor (HDL-64, Ouster OS1). ``RosetteLidar``: a Livox-Avia-like
non-repetitive pattern (two counter-rotating prisms trace a rosette that never closes, so every scan
samples other directions).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pgat_slam.simulation.config import LidarConfig, RosetteConfig


def _unit_directions(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Angles (R,) in radians -> unit ray directions (R, 3) in the sensor frame (x forward, z up)."""
    return np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1)


def cast(
    scene: o3d.t.geometry.RaycastingScene,
    reflectivity: np.ndarray,
    directions: np.ndarray,
    pose: np.ndarray,
    rng: np.random.Generator,
    config: LidarConfig | RosetteConfig,
) -> np.ndarray:
    """Cast ``directions`` (R, 3, sensor frame) from ``pose`` (4x4 T_world_sensor) -> (N, 4) float32 x y z
    intensity in the sensor frame, with range noise, range limits and random dropout from ``config``.

    ``reflectivity`` maps geometry ids to [0, 1]; intensity = reflectivity * |cos(incidence angle)|.
    """
    pose = np.asarray(pose, float)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite 4x4 matrix, got shape {pose.shape}")
    cfg = config
    dirs_world = directions @ pose[:3, :3].T  # (R, 3)
    rays = np.concatenate([np.broadcast_to(pose[:3, 3], dirs_world.shape), dirs_world], 1).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    r_true = hits["t_hit"].numpy()  # (R,) inf where nothing is hit
    # Draw noise and dropout for every ray (not only hits) so the random stream does not depend on the scene.
    r = r_true + rng.normal(0.0, cfg.range_noise_sigma, len(r_true)).astype(np.float32)
    keep = np.isfinite(r_true) & (r >= cfg.min_range) & (r <= cfg.max_range) & (rng.random(len(r)) >= cfg.dropout)
    ids = hits["geometry_ids"].numpy()[keep]
    cos = np.abs(np.sum(hits["primitive_normals"].numpy()[keep] * dirs_world[keep], 1))
    points = directions[keep] * r[keep, None]
    return np.concatenate([points, (reflectivity[ids] * cos)[:, None]], 1).astype(np.float32)


class Lidar:
    """Casts ``beams x columns`` rays from a pose; returns noisy points in the sensor frame."""

    def __init__(self, config: LidarConfig):
        self.config = config
        elevation = np.deg2rad(np.linspace(config.fov_min_deg, config.fov_max_deg, config.beams))
        azimuth = 2 * np.pi * np.arange(config.columns) / config.columns
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")  # (beams, columns)
        self.directions = _unit_directions(az, el).reshape(-1, 3)

    def scan(
        self,
        scene: o3d.t.geometry.RaycastingScene,
        reflectivity: np.ndarray,
        pose: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Scan ``scene`` from ``pose`` (4x4 T_world_sensor) -> (N, 4) float32 x y z intensity, sensor frame."""
        directions = self.directions
        if self.config.azimuth_phase:  # this revolution's columns start somewhere within the first column
            a = rng.uniform(0.0, 2 * np.pi / self.config.columns)
            c, s = np.cos(a), np.sin(a)
            directions = directions @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        return cast(scene, reflectivity, directions, pose, rng, self.config)


class RosetteLidar:
    """A Livox-Avia-like forward-looking sensor: ``rays`` samples along a rosette inside an elliptic field of view.

    The direction at time t (in units of one scan) is the sum of two unit vectors turning the opposite way at
    ``turns_a`` and ``turns_b`` revolutions per scan, scaled to the field of view's half-angles: the curve
    sweeps petals through the centre and out to the rim, and since the ratio of the rates is irrational it
    never closes. Scan k samples t in [k, k + 1), so consecutive scans see other directions.
    """

    def __init__(self, config: RosetteConfig):
        self.config = config

    def directions(self, index: int) -> np.ndarray:
        """Ray directions (rays, 3) of scan ``index`` in the sensor frame."""
        cfg = self.config
        t = index + np.arange(cfg.rays) / cfg.rays  # (R,) scan-time of each ray
        a, b = 2 * np.pi * cfg.turns_a * t, -2 * np.pi * cfg.turns_b * t
        u, v = 0.5 * (np.cos(a) + np.cos(b)), 0.5 * (np.sin(a) + np.sin(b))  # inside the unit disc
        azimuth, elevation = np.deg2rad(cfg.fov_h_deg / 2) * u, np.deg2rad(cfg.fov_v_deg / 2) * v
        return _unit_directions(azimuth, elevation)

    def scan(
        self,
        scene: o3d.t.geometry.RaycastingScene,
        reflectivity: np.ndarray,
        pose: np.ndarray,
        rng: np.random.Generator,
        index: int = 0,
    ) -> np.ndarray:
        """Scan ``index`` of ``scene`` from ``pose`` (4x4 T_world_sensor) -> (N, 4) float32 x y z intensity."""
        return cast(scene, reflectivity, self.directions(index), pose, rng, self.config)
