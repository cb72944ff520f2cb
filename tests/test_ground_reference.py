"""benchmarks.ground_reference: the plane fit finds a known tilt among walls, refuses what is not a ground plane,
and the deviation under the poses is zero for true poses and the tilt error for tilted ones."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.ground_reference import ground_deviations, ground_normal, summarise

UP = np.array([0.0, 0.0, 1.0])


def _rot(axis, deg) -> np.ndarray:
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, dtype=float) / np.linalg.norm(axis)).as_matrix()


def scene(seed: int = 0) -> np.ndarray:
    """(N, 3) world frame: level ground 1.8 m below the origin (2 cm noise) and two walls."""
    rng = np.random.default_rng(seed)
    g = rng.uniform(-20, 20, (4000, 2))
    ground = np.column_stack([g, -1.8 + rng.normal(0, 0.02, len(g))])
    u, h = rng.uniform(-20, 20, 1500), rng.uniform(-1.8, 6.0, 1500)
    walls = [np.column_stack([u, np.full_like(u, 9.0), h]), np.column_stack([np.full_like(u, 12.0), u, h])]
    return np.concatenate([ground, *walls])


@pytest.mark.parametrize("tilt_deg", [0.0, 4.0, 12.0])
def test_ground_normal_finds_the_tilt_among_walls(tilt_deg):
    R = _rot([1.0, 0.3, 0.0], tilt_deg)  # the sensor's orientation in the world
    n = ground_normal(scene() @ R, UP, max_tilt_deg=45.0)  # sensor frame: p_s = R^T p_w
    assert n is not None
    assert np.degrees(np.arccos(np.clip(n @ (R.T @ UP), -1, 1))) < 0.3


def test_ground_normal_refuses_a_strip_a_steep_plane_and_too_few_points():
    rng = np.random.default_rng(1)
    strip = np.column_stack([rng.uniform(-20, 20, 2000), rng.normal(0, 0.3, 2000), np.full(2000, -1.8)])
    assert ground_normal(strip, UP, 45.0) is None  # a strip defines no tilt across it
    assert ground_normal(scene() @ _rot([1, 0, 0], 30.0), UP, max_tilt_deg=15.0) is None
    assert ground_normal(np.zeros((10, 3)), UP, 45.0) is None


def test_deviation_is_zero_under_true_poses_and_the_error_under_tilted_ones():
    world = scene()
    poses = []
    for k in range(4):  # a level drive that turns
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rot([0, 0, 1], 20.0 * k), [2.0 * k, 0.0, 0.0]
        poses.append(T)
    poses = np.stack(poses)
    scans = [(world - T[:3, 3]) @ T[:3, :3] for T in poses]
    true = summarise(ground_deviations(scans, poses, every=1))
    assert true["planes"] == 4 and true["max_deg"] < 0.3
    wrong = poses.copy()
    wrong[3, :3, :3] = _rot([1, 0, 0], 5.0) @ wrong[3, :3, :3]  # the last pose's roll 5 deg off
    dev = dict(ground_deviations(scans, wrong, every=1))
    assert abs(dev[3] - 5.0) < 0.3 and dev[1] < 0.3
