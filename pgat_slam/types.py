"""Plain data passed between the stages.

Conventions used everywhere in pgat-slam:
- A pose is a 4x4 float64 numpy array T_world_sensor (maps sensor-frame points into the world frame),
  the convention of KISS-ICP's ``last_pose`` and of KITTI pose files.
- Points are (N, 3) float64 arrays in the sensor frame of the scan or keynode they belong to.
- A relative pose T_a_b maps points of frame b into frame a: T_a_b = inv(T_world_a) @ T_world_b.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Keynode:
    """A pose-graph node that takes part in loop closure."""

    id: int
    pose: np.ndarray  # (4, 4) T_world_sensor in the caller's (odometry or optimised) frame
    points: np.ndarray  # (N, 3) the keynode's cloud in its own sensor frame
    timestamp: float = 0.0
    descriptor: np.ndarray | None = None  # (E,) float32, L2-normalised; filled by an encoder if None
    scan_index: int = -1  # index of the scan this keynode was taken at (pipeline bookkeeping)


@dataclass
class LoopCandidate:
    """A detector's proposal that keynode ``query_id`` revisits keynode ``match_id``."""

    query_id: int
    match_id: int
    score: float  # higher = more likely the same place (a probability for P-GAT)
    detector: str
    yaw_guess: float | None = None  # rad, yaw of the query sensor in the match sensor frame, if known
    extras: dict = field(default_factory=dict)


@dataclass
class Verification:
    """Outcome of geometric verification of one candidate."""

    accepted: bool
    reason: str  # "accepted" or why it was rejected
    T_match_query: np.ndarray  # (4, 4) estimated pose of the query keynode in the match keynode frame
    fitness: float = 0.0  # fraction of query points with a correspondence within the inlier distance
    inlier_rmse: float = float("inf")  # metres, over the inlier correspondences
    overlap: float = 0.0  # fraction of occupied voxels shared by both clouds after alignment
    yaw_init: float = 0.0  # rad, the coarse yaw the fine ICP started from
    margin: float = 0.0  # 1 - coarse fitness of the best distinct rival alignment / the best's (1: no rival)


@dataclass
class LoopClosure:
    """A verified loop closure, as plain data for the caller's pose graph."""

    query_id: int
    match_id: int
    T_match_query: np.ndarray  # (4, 4) relative pose measured by registration
    information: np.ndarray  # (6, 6) information matrix in GTSAM's tangent order [rx ry rz tx ty tz]
    score: float
    detector: str
    verification: Verification
