"""LiDAR odometry: KISS-ICP, used as it is, behind a small typed configuration."""

from __future__ import annotations

from typing import Optional

import numpy as np
from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
from kiss_icp.config.parser import KISSConfig
from pydantic import BaseModel, ConfigDict, Field


class _Strict:
    model_config = ConfigDict(extra="forbid")


class OdometryData(_Strict, DataConfig):
    """kiss-icp's ``data`` section (max_range, min_range, deskew)."""


class OdometryMapping(_Strict, MappingConfig):
    """kiss-icp's ``mapping`` section (voxel_size, max_points_per_voxel)."""


class OdometryRegistration(_Strict, RegistrationConfig):
    """kiss-icp's ``registration`` section.

    ``max_num_threads`` defaults to 1 here (kiss-icp: 0 = all cores): with several threads KISS-ICP's
    sums are added in a varying order and runs differ in the last bits, so the same input would not
    give the same trajectory. The setting is process-wide: the first KissICP created fixes it.
    """

    max_num_threads: int = Field(1, ge=0, description="KISS-ICP threads; 1 = bit-for-bit reproducible, 0 = all cores")


class OdometryThreshold(_Strict, AdaptiveThresholdConfig):
    """kiss-icp's ``adaptive_threshold`` section."""


class OdometryConfig(BaseModel):
    """KISS-ICP's own configuration sections; voxel_size None means max_range / 100 as in kiss-icp."""

    model_config = ConfigDict(extra="forbid")

    data: OdometryData = Field(default_factory=OdometryData)
    mapping: OdometryMapping = Field(default_factory=OdometryMapping)
    registration: OdometryRegistration = Field(default_factory=OdometryRegistration)
    adaptive_threshold: OdometryThreshold = Field(default_factory=OdometryThreshold)

    def to_kiss(self) -> KISSConfig:
        cfg = KISSConfig(
            data=DataConfig(**self.data.model_dump()),
            mapping=MappingConfig(**self.mapping.model_dump()),
            registration=RegistrationConfig(**self.registration.model_dump()),
            adaptive_threshold=AdaptiveThresholdConfig(**self.adaptive_threshold.model_dump()),
        )
        if cfg.mapping.voxel_size is None:  # the same rule as kiss_icp.config.load_config
            cfg.mapping.voxel_size = float(cfg.data.max_range / 100.0)
        return cfg


class Odometry:
    """Registers scans one by one with KISS-ICP; poses are T_world_sensor in the odometry frame."""

    def __init__(self, config: Optional[OdometryConfig] = None):
        from kiss_icp.kiss_icp import KissICP  # the C++ extension: loaded only when odometry runs

        self.config = config or OdometryConfig()
        self._kiss = KissICP(self.config.to_kiss())

    def register(self, points: np.ndarray, timestamps: np.ndarray | None = None) -> np.ndarray:
        """Register one scan ((N, 3) float64, sensor frame); returns its pose (4, 4)."""
        stamps = np.asarray([] if timestamps is None else timestamps, dtype=np.float64)
        if stamps.size != len(points):
            stamps = np.array([])  # no per-point times: deskewing is off for this scan
        self._kiss.register_frame(np.ascontiguousarray(points, dtype=np.float64), stamps)
        return self._kiss.last_pose.copy()

    @property
    def pose(self) -> np.ndarray:
        return self._kiss.last_pose.copy()

    def local_map(self) -> np.ndarray:
        """The local map's points (M, 3) in the odometry (world) frame."""
        return np.asarray(self._kiss.local_map.point_cloud(), dtype=np.float64)
