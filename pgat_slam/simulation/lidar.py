"""A spinning multi-beam LiDAR, raycast in an open3d scene from a single pose (no motion distortion)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pgat_slam.simulation.config import LidarConfig


class Lidar:
    """Casts ``beams x columns`` rays from a pose; returns noisy points in the sensor frame."""

    def __init__(self, config: LidarConfig):
        self.config = config
        elevation = np.deg2rad(np.linspace(config.fov_min_deg, config.fov_max_deg, config.beams))
        azimuth = 2 * np.pi * np.arange(config.columns) / config.columns
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")  # (beams, columns)
        self.directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)

    def scan(
        self,
        scene: o3d.t.geometry.RaycastingScene,
        reflectivity: np.ndarray,
        pose: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Scan ``scene`` from ``pose`` (4x4 T_world_sensor) -> (N, 4) float32 x y z intensity, sensor frame.

        ``reflectivity`` maps geometry ids to [0, 1]; intensity = reflectivity * |cos(incidence angle)|.
        """
        pose = np.asarray(pose, float)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose must be a finite 4x4 matrix, got shape {pose.shape}")
        cfg = self.config
        dirs_world = self.directions @ pose[:3, :3].T  # (R, 3)
        rays = np.concatenate([np.broadcast_to(pose[:3, 3], dirs_world.shape), dirs_world], 1).astype(np.float32)
        hits = scene.cast_rays(o3d.core.Tensor(rays))
        r_true = hits["t_hit"].numpy()  # (R,) inf where nothing is hit
        # Draw noise and dropout for every ray (not only hits) so the random stream does not depend on the scene.
        r = r_true + rng.normal(0.0, cfg.range_noise_sigma, len(r_true)).astype(np.float32)
        keep = np.isfinite(r_true) & (r >= cfg.min_range) & (r <= cfg.max_range) & (rng.random(len(r)) >= cfg.dropout)
        ids = hits["geometry_ids"].numpy()[keep]
        cos = np.abs(np.sum(hits["primitive_normals"].numpy()[keep] * dirs_world[keep], 1))
        points = self.directions[keep] * r[keep, None]
        return np.concatenate([points, (reflectivity[ids] * cos)[:, None]], 1).astype(np.float32)
