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


@dataclass(frozen=True)
class ReferenceCheck:
    """A loop decision judged against reference poses (ground truth), never seen by the loop closer."""

    distance_m: float  # distance between the two keynodes by the reference
    pose_error_m: float  # translation error of the measured T_match_query against the reference's
    pose_error_deg: float  # rotation error, degrees
    pose_consistent: bool  # both errors within the tolerance: the closure would help the graph


@dataclass(frozen=True)
class LoopDecision:
    """One verified candidate as the loop closer decided it (written once, never updated)."""

    query_id: int
    match_id: int
    detector: str
    score: float
    extras: dict[str, float]  # the detector's scalar figures (e.g. pgat_probability, scan_context_distance)
    yaw_init_deg: float  # the coarse yaw the fine ICP started from
    fitness: float
    inlier_rmse: float
    overlap: float
    accepted: bool
    reason: str
    T_match_query: np.ndarray  # (4, 4) the registration's pose of the query keynode in the match's frame (6 decimals)
    query_time: float = 0.0  # the keynodes' timestamps, seconds
    match_time: float = 0.0
    margin: float = 1.0  # verification's margin over the best distinct rival alignment (1: no rival)
    # the consistency check (pgat_slam.verification.consistency), for registrations that passed verification:
    odometry_difference_m: float | None = None  # how far the registration is from the odometry's relative pose
    odometry_difference_deg: float | None = None
    consistency: str | None = None  # "committed", "pending" or why the check rejected it
    committed_with: int | None = None  # the later query keynode whose consistent closure committed this pending one
    tracked_from: int | None = None  # the query keynode of the committed closure whose estimate registration started from
    reference: ReferenceCheck | None = None  # set by an assessment pass on a copy (pgat_slam.assessment)

    def to_dict(self) -> dict:
        """The JSON record: identifiers, scores, verification figures, decision (and the reference's view)."""
        out = {"query_id": self.query_id, "match_id": self.match_id, "detector": self.detector, "score": self.score,
               **self.extras, "yaw_init_deg": self.yaw_init_deg, "fitness": self.fitness,
               "inlier_rmse": self.inlier_rmse, "overlap": self.overlap, "accepted": self.accepted,
               "reason": self.reason, "T_match_query": np.asarray(self.T_match_query).round(6).tolist(),
               "query_time": self.query_time, "match_time": self.match_time, "margin": self.margin}
        for key in ("odometry_difference_m", "odometry_difference_deg", "consistency", "committed_with", "tracked_from"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.reference is not None:
            r = self.reference
            out |= {"gt_distance_m": r.distance_m, "gt_pose_error_m": r.pose_error_m,
                    "gt_pose_error_deg": r.pose_error_deg, "gt_pose_consistent": r.pose_consistent}
        return out

    @classmethod
    def from_dict(cls, d: dict) -> LoopDecision:
        known = {"query_id", "match_id", "detector", "score", "yaw_init_deg", "fitness", "inlier_rmse", "overlap",
                 "accepted", "reason", "T_match_query", "query_time", "match_time", "margin",
                 "odometry_difference_m", "odometry_difference_deg", "consistency", "committed_with", "tracked_from"}
        reference = None
        if "gt_pose_consistent" in d:
            reference = ReferenceCheck(d["gt_distance_m"], d["gt_pose_error_m"], d["gt_pose_error_deg"],
                                       d["gt_pose_consistent"])
        extras = {k: float(v) for k, v in d.items()
                  if k not in known and not k.startswith("gt_") and isinstance(v, (int, float))}
        return cls(int(d["query_id"]), int(d["match_id"]), d["detector"], float(d["score"]), extras,
                   float(d["yaw_init_deg"]), float(d["fitness"]), float(d["inlier_rmse"]), float(d["overlap"]),
                   bool(d["accepted"]), d["reason"], np.asarray(d["T_match_query"], dtype=np.float64),
                   float(d.get("query_time", 0.0)), float(d.get("match_time", 0.0)), float(d.get("margin", 1.0)),
                   d.get("odometry_difference_m"), d.get("odometry_difference_deg"), d.get("consistency"),
                   d.get("committed_with"), d.get("tracked_from"), reference)


@dataclass(frozen=True)
class ScanEvent:
    """Something a run noticed about one scan's input: skipped (unreadable, too few points, a range spike), a time
    gap or a non-increasing timestamp, a format note of the reader, an interruption. Logged, never fatal."""

    scan: int  # index of the scan it concerns
    kind: str  # what it is: "unreadable", "time_gap", "timestamp", "scan_format", "interrupted", ...
    event: str  # one line for the console and metrics.json
    gap_s: float | None = None  # s; the time step of a "time_gap"

    def as_dict(self) -> dict:
        """The event as metrics.json holds it (``gap_s`` only on time gaps)."""
        out = {"scan": self.scan, "kind": self.kind, "event": self.event}
        return out if self.gap_s is None else {**out, "gap_s": self.gap_s}
