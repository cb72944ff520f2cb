"""The structure count of benchmarks.scene_realism (what the simulator's towns are compared with KITTI by)."""

from __future__ import annotations

import numpy as np

from benchmarks.scene_realism import structure
from pgat_slam.place.bev_encoders import column_counts


def _wall(x: float, height: float, width: float = 4.0) -> np.ndarray:
    """Points on a wall facing the sensor at ``x`` m, from the ground (z = -1.7) up ``height`` m, ``width`` m wide."""
    y, z = np.meshgrid(np.arange(-width / 2, width / 2, 0.05), np.arange(-1.7, -1.7 + height, 0.05))
    return np.stack([np.full(y.size, x), y.ravel(), z.ravel()], 1)


def _ground(radius: float = 30.0) -> np.ndarray:
    x, y = np.meshgrid(np.arange(-radius, radius, 0.2), np.arange(-radius, radius, 0.2))
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, -1.7)], 1)


def test_counts_tall_columns_near_the_sensor_only():
    ground = _ground()
    assert structure(column_counts(np.concatenate([ground, _wall(8.0, 3.0), _wall(-15.0, 3.0)]))) == (22, 11)  # 11 columns a wall
    assert structure(column_counts(np.concatenate([ground, _wall(25.0, 3.0)])))[0] == 0  # beyond 20 m
    assert structure(column_counts(np.concatenate([ground, _wall(8.0, 1.0)]))) == (0, 11)  # low: near, not tall
    assert structure(column_counts(ground)) == (0, 0)  # ground alone: one voxel per column


def test_rotation_information_is_near_zero_for_one_plane_and_not_for_a_corner():
    from benchmarks.scene_realism import rotation_information

    ground = _ground(15.0)
    ratio, oblique = rotation_information(ground)
    assert ratio < 1e-3 and oblique < 0.05  # a plane cannot pin the rotation about its normal
    y, z = np.meshgrid(np.arange(-15, 15, 0.2), np.arange(-1.7, 6.0, 0.2))
    side = np.stack([y.ravel() * 0 + 10.0, y.ravel(), z.ravel()], 1)  # a wall ahead
    left = np.stack([y.ravel(), y.ravel() * 0 + 8.0, z.ravel()], 1)  # and one to the left
    ratio, _ = rotation_information(np.concatenate([ground, side, left]))
    assert ratio > 0.05
