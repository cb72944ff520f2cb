"""Keynode selection by travelled distance, and the cloud each keynode carries.

Keynode clouds (``cloud``):
- ``scan``: the keynode's scan (dense 360 deg sensors).
- ``submap``: the keynode's scan plus the scans just before and after it (at most ``submap_scans``
  each side and ``submap_m`` of travel), composed with the short-range odometry between them and
  expressed in the keynode's frame. The scans after the keynode are added as they arrive
  (:class:`SubmapBuilder`), so a keynode's cloud is complete once it can be a loop match; a new
  (query) keynode carries its past half. Two keynodes' submaps share no scan when they are more
  than ``2 * submap_scans`` scans apart (the loop detector's ``exclude_recent_keynodes``), so
  registering them gives evidence independent of the odometry between them.
- ``local_map``: a crop of KISS-ICP's local map. On a short walk that map holds the whole scene,
  so two keynode crops of it register to the odometry's own relative pose, drift included; kept
  for comparison only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class KeynodeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    spacing_m: float = Field(10.0, gt=0, description="travel between keynodes (paper: ~10-20 m on Oxford/MulRan; ~1-2 m handheld)")
    cloud: Literal["scan", "submap", "local_map"] = Field(
        "scan", description="keynode cloud: the scan itself, a submap of its own neighbouring scans (sparse sensors), "
        "or a crop of KISS-ICP's local map (not independent of the odometry: for comparison only)"
    )
    submap_scans: int = Field(10, ge=0, description="submap: scans before and after the keynode scan (each side)")
    submap_m: float = Field(3.0, gt=0, description="m; submap: travel from the keynode covered on each side")
    cloud_range: float = Field(80.0, gt=0, description="m; the range of a place: the keynode cloud's crop around the "
                               "keynode and, where they are not set themselves, Scan Context's range "
                               "(descriptor.max_range, verification.yaw_max_range) and the radius of the BEV "
                               "correlation (verification.bev_radius, at most its default)")


def cell_keys(points: np.ndarray, cell: float) -> np.ndarray:
    """(N,) one int64 per ``cell``-sized grid cell of ``points`` (N, k): equal keys, same cell. np.unique on these
    is far faster than on the (N, k) cell indices with axis=0. Keys are comparable within one call only."""
    ijk = np.floor(points / cell).astype(np.int64)  # (N, k)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    flat = ijk[:, 0]
    for d in range(1, ijk.shape[1]):
        flat = flat * span[d] + ijk[:, d]
    return flat


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel (the first one seen), order preserved."""
    if voxel <= 0 or len(points) == 0:
        return points
    _, first = np.unique(cell_keys(points, voxel), return_index=True)  # first occurrence of each voxel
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


@dataclass(eq=False)  # eq=False: compared by identity (arrays have no single truth value)
class _OpenSubmap:
    """A keynode submap still collecting the scans after its keynode (updated in place by SubmapBuilder.add_scan).

    - ``keynode``: the keynode's index.
    - ``pose``: (4, 4) the keynode scan's odometry pose, whose frame the submap is expressed in.
    - ``travel``: m, the path length at the keynode scan.
    - ``parts``: (N_i, 3) clouds in the keynode frame, the keynode's past half first, then one per later scan.
    - ``scans``: scans after the keynode added so far.
    """

    keynode: int
    pose: np.ndarray
    travel: float
    parts: list[np.ndarray]
    scans: int


class SubmapBuilder:
    """Assembles keynode submaps from the scans around each keynode (see the module docstring).

    ``add_scan`` for every registered scan, in order; it returns the keynodes whose submap is
    complete with that scan as (keynode index, (N, 3) cloud in the keynode frame).
    ``keynode_cloud`` gives a new keynode's past half (the scans before it and its own).
    """

    def __init__(self, config: KeynodeConfig):
        self.config = config
        self._recent: list[tuple[np.ndarray, np.ndarray, float]] = []  # (pose, points (N, 3), travel m)
        self._open: list[_OpenSubmap] = []
        self.travel = 0.0

    def add_scan(self, pose: np.ndarray, points: np.ndarray) -> list[tuple[int, np.ndarray]]:
        if self._recent:
            self.travel += float(np.linalg.norm(pose[:3, 3] - self._recent[-1][0][:3, 3]))
        self._recent.append((pose, points, self.travel))
        del self._recent[: max(0, len(self._recent) - self.config.submap_scans - 1)]
        done, still_open = [], []
        for submap in self._open:
            if self.travel - submap.travel <= self.config.submap_m:
                submap.parts.append(_in_frame(submap.pose, pose, points))
                submap.scans += 1
            if submap.scans >= self.config.submap_scans or self.travel - submap.travel > self.config.submap_m:
                done.append((submap.keynode, self._crop(np.vstack(submap.parts))))
            else:
                still_open.append(submap)
        self._open = still_open
        return done

    def keynode_cloud(self, k: int) -> np.ndarray:
        """The past half of the submap of keynode ``k``, whose scan was the last one added."""
        key_pose, _, key_travel = self._recent[-1]
        parts = [_in_frame(key_pose, p, pts) for p, pts, t in self._recent if key_travel - t <= self.config.submap_m]
        if self.config.submap_scans > 0:
            self._open.append(_OpenSubmap(keynode=k, pose=key_pose, travel=key_travel, parts=parts, scans=0))
        return self._crop(np.vstack(parts))

    def _crop(self, points: np.ndarray) -> np.ndarray:
        return points[np.linalg.norm(points, axis=1) <= self.config.cloud_range]


def _in_frame(key_pose: np.ndarray, pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) ``points`` of the scan at ``pose`` expressed in the frame at ``key_pose``."""
    T = np.linalg.inv(key_pose) @ pose
    return points @ T[:3, :3].T + T[:3, 3]
