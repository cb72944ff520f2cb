"""Keynode selection by travelled distance, and the cloud each keynode carries."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class KeynodeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    spacing_m: float = Field(10.0, gt=0, description="travel between keynodes (paper: ~10-20 m on Oxford/MulRan; ~1-2 m handheld)")
    cloud: Literal["scan", "local_map"] = Field(
        "scan", description="keynode cloud: the scan itself, or KISS-ICP's local map around it (denser; for sparse sensors)"
    )
    cloud_range: float = Field(80.0, gt=0, description="m, crop of the keynode cloud around the keynode")


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel (the first one seen), order preserved."""
    if voxel <= 0 or len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)  # (N, 3)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one integer per voxel (1-D unique is fast)
    _, first = np.unique(flat, return_index=True)  # first occurrence of each voxel
    return points[np.sort(first)]


class KeynodeSelector:
    """Declares a keynode whenever the sensor has travelled ``spacing_m`` since the last one."""

    def __init__(self, config: KeynodeConfig):
        self.config = config
        self.travel = 0.0  # m, total path length so far
        self._last_position: np.ndarray | None = None
        self._last_keynode_travel: float | None = None

    def update(self, pose: np.ndarray) -> bool:
        """Feed the next scan's pose; True if this scan becomes a keynode (the first scan always does)."""
        position = pose[:3, 3]
        if self._last_position is not None:
            self.travel += float(np.linalg.norm(position - self._last_position))
        self._last_position = position.copy()
        if self._last_keynode_travel is None or self.travel - self._last_keynode_travel >= self.config.spacing_m:
            self._last_keynode_travel = self.travel
            return True
        return False


def keynode_cloud(config: KeynodeConfig, pose: np.ndarray, scan: np.ndarray, local_map_world: np.ndarray | None) -> np.ndarray:
    """The cloud a keynode carries, in the keynode's sensor frame, cropped to ``cloud_range`` (float64)."""
    if config.cloud == "local_map" and local_map_world is not None and len(local_map_world):
        T_sensor_world = np.linalg.inv(pose)
        points = local_map_world @ T_sensor_world[:3, :3].T + T_sensor_world[:3, 3]
    else:
        points = scan
    return points[np.linalg.norm(points, axis=1) <= config.cloud_range]
