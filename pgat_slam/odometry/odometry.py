"""LiDAR odometry: KISS-ICP's own components, with a failure check and recovery around each registration.

Each scan is registered as KISS-ICP does (deskew, voxelise, ICP against the local map from the
constant-velocity guess, adaptive threshold, map update); where ``priors.mode`` says so (keyframe data:
every scan; otherwise the second scan and time gaps) it is also registered from guesses that need no
constant velocity (that velocity stretched to the actual time step, or without scan times by a few fixed factors,
and a coarse yaw-grid + bird's-eye-view alignment to the previous scan) and, of the results that keep to the
previous scan's free space, the one whose structure fits the local map best is kept
(:class:`OdometryPriorsConfig`). Then the result is checked:

- *plausible motion*: the step from the previous pose must fit the sensor class's speed and turn-rate
  bounds for the actual time step between the scans (``health.max_speed_mps``, ``max_turn_rate_dps``); without
  a time step (no scan times), a multiple of the recent trusted steps' median (``health.frame_step_growth``);
- *registration support*: the share of the scan's points that land near the previous scan (inliers), and the
  same share of its structure above the ground (which, unlike the ground, does not fit under a wrong heading),
  must not collapse against their recent level (``health.inlier_collapse_ratio``), unless the two scans keep to
  each other's free space (no point of one in space the other saw empty, beyond the recent level plus
  ``health.free_space_margin``): then the low share is a gap's low overlap, with or without scan times;
- *geometry* (reported, not retried): a scan whose surfaces leave its horizontal translation weakly constrained
  in one direction (``health.degenerate_ratio``) lets ICP slide along it; such scans are counted with the
  stretches they form.

Candidate poses of one scan (the first guesses and the recovery's) that contradict the previous scan's free
space by more than that are dropped before their fits to the local map are compared: that fit favours the poses
that overlap what is mapped already (after a gap, the place behind the sensor), the free-space conflict does not.

A scan that fails either check is registered again from other motion priors: no motion, the constant
velocity scaled by the actual time step (without one: by a few fixed factors), and a coarse yaw search around the previous pose and around the
constant velocity. Every candidate is scored by its inliers against the local map; the best plausible one
is kept (when none passes both checks, KISS-ICP's own result stays unless its motion was implausible; then
the candidate whose step is closest to the last trusted one). Failures,
recoveries and the worst step are counted in :class:`OdometryHealth`, which the pipeline reports
(``metrics.json`` ``odometry_health``; ``trusted`` is false when a failure could not be recovered or the
trajectory never moved while the scans changed).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Callable, Literal, Optional

import numpy as np
from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
from kiss_icp.config.parser import KISSConfig
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from pgat_slam.lazy import LazyModule
from pgat_slam.metrics import pose_difference

spatial = LazyModule("scipy.spatial")  # cKDTree; loaded when odometry runs
transform = LazyModule("scipy.spatial.transform")  # Rotation

INLIER_SAMPLE = 1500  # scan points (at most) whose inliers are counted per scan; enough for a stable share
INLIER_WINDOW = 20  # recent scans whose median inlier share is the reference for a collapse
MIN_INLIER_HISTORY = 5  # scans needed before a collapse can be judged
SWITCH_MARGIN = 0.02  # a recovery candidate must beat the first registration's inlier share by this much
MAX_FAILURE_RECORDS = 50  # failures listed one by one in the health report (all are counted)
FRAME_VELOCITY_SCALES = (0.5, 2.0, 3.0)  # recovery without a time step: the previous step stretched by these
FREE_SPACE_CELL_DEG = 0.5  # angular cell of the previous scan's range image (free-space check)
FREE_SPACE_MARGIN_M = 1.0  # a point counts as in seen-free space this far (plus 5 % of the range) before the return
FREE_SPACE_MIN_JUDGED = 0.2  # share of the points that must fall where the other scan saw something to judge a pose
_IDENTITY = np.eye(4)


class _Strict:
    model_config = ConfigDict(extra="forbid")


class OdometryData(_Strict, DataConfig):
    """kiss-icp's ``data`` section (max_range, min_range, deskew)."""

    max_range: float = Field(100.0, gt=0, description="m; points farther from the sensor are dropped")
    min_range: float = Field(0.0, ge=0, description="m; points closer to the sensor are dropped")
    deskew: bool = Field(True, description="motion-compensate scans that carry per-point times")

    @model_validator(mode="after")
    def _range_order(self):
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range:g}) must be below max_range ({self.max_range:g})")
        return self


class OdometryMapping(_Strict, MappingConfig):
    """kiss-icp's ``mapping`` section (voxel_size, max_points_per_voxel)."""

    voxel_size: Optional[float] = Field(None, gt=0, description="m; None = max_range / 100 (kiss-icp's rule)")
    max_points_per_voxel: int = Field(20, ge=1)


class OdometryRegistration(_Strict, RegistrationConfig):
    """kiss-icp's ``registration`` section.

    ``max_num_threads`` 0 (kiss-icp's default) uses every core. With several threads KISS-ICP adds its
    sums in a varying order and reruns differ in the last bits; ``odometry.deterministic`` pins it to 1.
    The setting is process-wide: the first KissICP a process creates fixes it.
    """

    max_num_iterations: int = Field(500, ge=1)
    convergence_criterion: float = Field(0.0001, gt=0)
    max_num_threads: int = Field(0, ge=0, description="KISS-ICP threads; 0 = all cores (kiss-icp's default)")


class OdometryThreshold(_Strict, AdaptiveThresholdConfig):
    """kiss-icp's ``adaptive_threshold`` section."""

    fixed_threshold: Optional[float] = Field(None, gt=0)
    initial_threshold: float = Field(2.0, gt=0)
    min_motion_th: float = Field(0.1, ge=0)


class OdometryHealthConfig(BaseModel):
    """When a registration counts as failed, and how a failed one is retried."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="check every registration and retry failed ones from other motion priors")
    max_speed_mps: float = Field(40.0, gt=0, description="m/s the sensor can move (car: 40)")
    max_turn_rate_dps: float = Field(90.0, gt=0, description="deg/s the sensor can turn (car: 90)")
    step_slack_m: float = Field(0.5, ge=0, description="m allowed on top of speed x time step (timing jitter)")
    step_slack_deg: float = Field(5.0, ge=0, description="deg allowed on top of turn rate x time step")
    inlier_collapse_ratio: float = Field(0.5, gt=0, lt=1, description="a scan whose inlier share falls below this "
                                         "fraction of the recent median has failed")
    yaw_search_deg: list[float] = Field([15.0, 30.0, 45.0, 90.0], description="yaw offsets (deg, both signs) "
                                        "tried from the previous pose when a registration failed")
    map_fit_drop: Optional[float] = Field(None, gt=0, lt=1, description="a registration whose fit to the local map "
                                          "(share of structure points within a voxel) falls more than this below "
                                          "its recent median has failed: a wrong pose can keep its overlap with "
                                          "the previous scan (the inlier check) and still fit the map worse than "
                                          "the right one; costs a KD-tree of the local map per scan; None: off")
    recovery_fit_margin: Optional[float] = Field(0.1, gt=0, lt=1, description="a recovery candidate whose fit to the "
                                                 "local map (share of structure points within a voxel) is more than "
                                                 "this below the best candidate's is never chosen: a plausible step "
                                                 "under a worse fit is a wrong rotation, not a recovery (when the best "
                                                 "fits all overstate the step, the scene lets ICP slide and the "
                                                 "rotation they agree on is kept); None: any plausible candidate")
    free_space_margin: Optional[float] = Field(0.05, gt=0, lt=1, description="candidate poses of one scan (first "
                                               "guesses and recovery alike) that put a larger share of its points "
                                               "into space the previous scan saw empty (in front of its returns) "
                                               "than the recent trusted scans did (before there are enough of them: "
                                               "than the cleanest candidate), by more than this, are dropped before "
                                               "their fits are compared; a low inlier share under a pose within it "
                                               "is a gap's low overlap, not a failure: the fit to the local map favours poses "
                                               "that overlap what is already mapped (after a gap, the place behind "
                                               "the sensor), a free-space conflict does not depend on the overlap; "
                                               "None: off")
    frame_step_growth: Optional[float] = Field(3.0, gt=1, description="without a time step (no scan times, or "
                                               "times that do not increase): a step may reach this many times the "
                                               "median of the recent trusted steps, plus step_slack_m / "
                                               "step_slack_deg, and a failed one is retried from the previous step "
                                               "stretched by fixed factors; None: no step bound without times")
    untrusted_degenerate_m: Optional[float] = Field(100.0, gt=0, description="m; a stretch of consecutive "
                                                    "degenerate scans (degenerate_ratio) longer than this makes the "
                                                    "run untrusted: along it the translation in the weak direction "
                                                    "rests on the motion prior alone; None: degenerate stretches are "
                                                    "only reported")
    degenerate_ratio: Optional[float] = Field(0.3, gt=0, lt=1, description="a scan whose surfaces constrain its "
                                              "horizontal translation this many times less in the weakest direction "
                                              "than in the strongest is degenerate (a street between blank walls, an "
                                              "open field): ICP can slide along that direction; reported in the health "
                                              "report (degenerate_scans, degenerate_stretches); None: no check (a "
                                              "narrow field of view sees few surface directions in any scene)")

    @model_validator(mode="after")
    def _positive_yaws(self):
        if any(not 0 < y <= 180 for y in self.yaw_search_deg):
            raise ValueError("yaw_search_deg values must lie in (0, 180]")
        return self


class OdometryPriorsConfig(BaseModel):
    """First guesses for a registration besides KISS-ICP's constant velocity (tried before the health check).

    KISS-ICP predicts each scan at the previous pose times the previous step. On keyframe data the time step
    varies (gaps of tens of metres, stops) and the sensor turns between keyframes, so that guess can be
    metres and degrees off; point-to-point ICP along a street then stays where it starts. When ``mode``
    says so, the scan is also registered from (a) the previous step scaled by the actual time step (without
    scan times: by the fixed factors the recovery uses too) and
    (b) a coarse alignment to the previous scan that needs no motion model (Scan Context yaw
    hypotheses, then the bird's-eye-view correlation shift for each, as loop verification does); the
    result with the most inliers against the local map is kept.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["off", "gaps", "always"] = Field(
        "gaps", description="off: constant velocity only (KISS-ICP); gaps: the other guesses too when the time "
        "step is a gap; always: on every scan (keyframe data)")
    gap_ratio: float = Field(1.5, gt=1, description="a time step this many times longer or shorter than the "
                             "previous one (or the scan period) is a gap")
    max_velocity_scale: float = Field(5.0, gt=1, description="most the previous step is stretched by (stops)")
    coarse: bool = Field(True, description="include the coarse alignment to the previous scan")
    coarse_cell_m: float = Field(1.0, gt=0, description="m; cell of the bird's-eye-view structure images")
    coarse_radius_m: Optional[float] = Field(None, gt=0, description="m; range of the coarse alignment's images "
                                             "and Scan Context; None = data.max_range (long gaps need the far overlap)")
    coarse_max_shift_m: float = Field(30.0, gt=0, description="m; largest shift the coarse alignment searches")
    coarse_yaw_range_deg: float = Field(30.0, ge=0, le=180, description="deg; yaws searched either side of none")
    coarse_yaw_step_deg: float = Field(2.0, gt=0, description="deg; step of the yaw grid")
    coarse_candidates: int = Field(2, ge=1, description="distinct coarse alignments registered with ICP")
    max_reverse_mps: Optional[float] = Field(2.0, gt=0, description="m/s; a guess whose step runs backwards along "
                                             "the previous step's direction faster than this (plus 1 m) is dropped: "
                                             "after a gap, a place behind the sensor that it has mapped densely fits "
                                             "better than the right one ahead, whose far part is new; None: no bound")
    switch_margin: float = Field(0.02, ge=0, description="inlier share another guess needs over the constant "
                                 "velocity's to replace it")

    @field_validator("mode", mode="before")
    @classmethod
    def _yaml_off(cls, v):
        return "off" if v is False else v  # YAML reads a bare `off` as false


class OdometryConfig(BaseModel):
    """KISS-ICP's own configuration sections; voxel_size None means max_range / 100 as in kiss-icp."""

    model_config = ConfigDict(extra="forbid")

    data: OdometryData = Field(default_factory=OdometryData)
    mapping: OdometryMapping = Field(default_factory=OdometryMapping)
    registration: OdometryRegistration = Field(default_factory=OdometryRegistration)
    adaptive_threshold: OdometryThreshold = Field(default_factory=OdometryThreshold)
    health: OdometryHealthConfig = Field(default_factory=OdometryHealthConfig)
    priors: OdometryPriorsConfig = Field(default_factory=OdometryPriorsConfig)
    rebase_every_m: Optional[float] = Field(100.0, gt=0, description="m; when the sensor is this far from the local "
                                            "map's origin, the local map is re-expressed in the sensor's frame (and "
                                            "so re-sampled into new voxels) and registration goes on from the "
                                            "identity, as KISS-SLAM does at each of its local-map splits (100 m); the "
                                            "poses returned stay in one frame; None: never")
    deterministic: bool = Field(False, description="bit-identical reruns: one thread for KISS-ICP, Open3D, FAISS and "
                                "torch (slower: KISS-ICP then registers on one core only)")
    process: Literal["auto", "child", "same"] = Field(
        "auto", description="where scans are registered: a child process, beside loop closing (the same poses; "
        "pgat_slam.odometry.process), or this process; auto: a child where more than one core is available, the "
        "sequence has at least 200 scans (starting a child is a fixed delay that a short run does not win back: "
        "docs/results/frame_rate.md) and the keynode clouds do not come from the "
        "odometry's local map")

    def to_kiss(self) -> KISSConfig:
        registration = self.registration.model_dump()
        if self.deterministic:
            registration["max_num_threads"] = 1
        cfg = KISSConfig(
            data=DataConfig(**self.data.model_dump()),
            mapping=MappingConfig(**self.mapping.model_dump()),
            registration=RegistrationConfig(**registration),
            adaptive_threshold=AdaptiveThresholdConfig(**self.adaptive_threshold.model_dump()),
        )
        if cfg.mapping.voxel_size is None:  # the same rule as kiss_icp.config.load_config
            cfg.mapping.voxel_size = float(cfg.data.max_range / 100.0)
        return cfg


_process_threads: int | None = None  # KISS-ICP's thread count, fixed by the first KissICP of this process


def scan_period(times) -> float | None:
    """The sensor's nominal scan period: the median positive step of per-scan ``times`` (s), None without one."""
    if times is None or len(times) < 2:
        return None
    steps = np.diff(np.asarray(times, dtype=np.float64))
    steps = steps[steps > 0]
    return float(np.median(steps)) if len(steps) else None


def pin_threads() -> None:
    """One thread for every library that sums in parallel (Open3D, FAISS, torch): reruns give the same bits."""
    import faiss
    import open3d as o3d

    o3d.utility.set_max_threads(1)
    faiss.omp_set_num_threads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # torch is only needed by the P-GAT detector
        pass


def _make_kiss(cfg: KISSConfig, deterministic: bool) -> "KissICP":
    """A KissICP; in deterministic mode, refuses a process whose KISS-ICP already runs on several threads."""
    global _process_threads
    threads = int(cfg.registration.max_num_threads or 0)
    if _process_threads is None:
        _process_threads = threads
    elif deterministic and _process_threads != 1:
        raise RuntimeError("deterministic odometry needs one KISS-ICP thread, but this process already runs KISS-ICP "
                           f"with {_process_threads or 'all'} threads (kiss-icp fixes it per process): start a fresh one")
    from kiss_icp.kiss_icp import KissICP  # the C++ extension: loaded only when odometry runs

    return KissICP(cfg)


def scale_motion(T: np.ndarray, s: float) -> np.ndarray:
    """The rigid motion ``T`` (4, 4) stretched to ``s`` times its amount (rotation vector and translation scaled)."""
    out = np.eye(4)
    out[:3, :3] = transform.Rotation.from_rotvec(transform.Rotation.from_matrix(T[:3, :3]).as_rotvec() * s).as_matrix()
    out[:3, 3] = T[:3, 3] * s
    return out


def _yaw(deg: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = transform.Rotation.from_euler("z", deg, degrees=True).as_matrix()
    return T


def step_size(T: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (deg) of a relative pose (4, 4)."""
    return pose_difference(_IDENTITY, T)


def _tree(points: np.ndarray) -> "spatial.cKDTree":
    """A KD-tree of ``points`` (N, 3) for the inlier counts, built for one query pass: sliding-midpoint splits
    and uncompacted nodes build faster than scipy's defaults and find the same neighbours
    (docs/results/frame_rate.md)."""
    return spatial.cKDTree(points, balanced_tree=False, compact_nodes=False)


def _inlier_share(tree: "spatial.cKDTree", points: np.ndarray, tol: float) -> float:
    if len(points) == 0 or tree.n == 0:
        return 0.0
    dist, _ = tree.query(points, k=1, distance_upper_bound=tol)
    return float(np.mean(np.isfinite(dist)))


def voxel_centroids(points: np.ndarray, cell: float, radius: float) -> np.ndarray:
    """(M, 3) centroids of the ``cell``-voxels occupied by ``points`` (N, 3) within ``radius`` (m, horizontal)."""
    points = points[np.einsum("ij,ij->i", points[:, :2], points[:, :2]) <= radius * radius]
    if len(points) == 0:
        return np.zeros((0, 3))
    _, inverse, counts = np.unique(np.floor(points / cell).astype(np.int64), axis=0, return_inverse=True,
                                   return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def coarse_alignments(query: np.ndarray, match: np.ndarray, config: OdometryPriorsConfig,
                      yaws: list[float] = (), centers: list[np.ndarray] = (),
                      admissible: Callable[[np.ndarray], bool] | None = None) -> list[np.ndarray]:
    """Candidate T_match_query (4, 4) of two scans (N, 3) and (M, 3), each in its own sensor frame, from no motion
    model, best first: a grid of yaws (``coarse_yaw_range_deg`` in ``coarse_yaw_step_deg`` steps, plus ``yaws``,
    rad, and the Scan Context hypotheses), each with the shift of the bird's-eye-view correlation of structure
    above the ground (pgat_slam.verification.verify's bev_translation) within ``coarse_max_shift_m`` of no shift and of
    each of ``centers`` ((2,) predicted xy shifts, m: a long gap); ranked by the share of the query's structure
    voxels that land within a cell of the match's, ``coarse_candidates`` distinct ones returned among those
    ``admissible`` accepts (the caller's motion bounds: a place behind the sensor that both scans see well must
    not use up the candidates that the caller would drop anyway).

    A grid and not Scan Context alone: between consecutive scans metres apart, near structure moves between
    Scan Context sectors, which pulls its best shift off the true yaw even on a straight road
    (docs/results/suite_notimes.md, "Notes carried from the code")."""
    from pgat_slam.verification.verify import VerificationConfig, bev_translation, structure_mask, yaw_hypotheses

    cell, radius = config.coarse_cell_m, config.coarse_radius_m or 100.0
    q, m = voxel_centroids(query, cell, radius), voxel_centroids(match, cell, radius)
    qs = q[structure_mask(q, 2.0 * cell, 0.3)]
    ms = m[structure_mask(m, 2.0 * cell, 0.3)]
    if min(len(qs), len(ms)) < 10:
        return []
    grid = np.radians(np.arange(-config.coarse_yaw_range_deg, config.coarse_yaw_range_deg + 1e-9,
                                config.coarse_yaw_step_deg))
    sc = VerificationConfig(yaw_max_range=radius, num_yaw_hypotheses=2)
    tree = spatial.cKDTree(ms[:, :2])
    # bev_translation's image counts voxels per column minus one (the ground); structure columns given twice
    # make it their binary occupancy, what the ranking below counts, so tall walls do not outweigh the rest
    q2, m2 = (np.repeat(np.unique(np.floor(x[:, :2] / cell), axis=0) * cell + cell / 2, 2, axis=0) for x in (qs, ms))
    scored = []
    for yaw in [*grid, *yaws, *yaw_hypotheses(q, m, sc)]:
        for c in [np.zeros(2), *centers]:
            T = np.eye(4)
            T[:3, :3] = transform.Rotation.from_euler("z", yaw).as_matrix()
            T[:2, 3] = c + bev_translation(q2 @ T[:2, :2].T + c, m2, cell, radius, config.coarse_max_shift_m)
            xy = qs[:, :2] @ T[:2, :2].T + T[:2, 3]
            scored.append((_inlier_share(tree, xy, cell), T))
    scored.sort(key=lambda c: -c[0])
    out: list[np.ndarray] = []
    for _, T in scored:
        if admissible is not None and not admissible(T):
            continue
        if all(max(pose_difference(T, U)[0] / 2.0, pose_difference(T, U)[1] / 5.0) > 1.0 for U in out):
            out.append(T)  # distinct: more than 2 m or 5 deg from every one kept
        if len(out) == config.coarse_candidates:
            break
    return out


def _structure_points(points: np.ndarray) -> np.ndarray:
    """The points (N, 3) above the ground (all of them when fewer than 20 are): what candidate poses are scored
    on, since the ground alone fits anywhere on a road, and best where the map is densest (no motion)."""
    from pgat_slam.verification.verify import structure_mask

    keep = structure_mask(points, 2.0, 0.3)
    return points[keep] if keep.sum() >= 20 else points


def horizontal_constraint(points: np.ndarray, radius: float) -> tuple[float, np.ndarray]:
    """How well the surfaces of a scan (N, 3) pin down its horizontal translation, as point-to-plane ICP sees them:
    the eigenvalues of the 2x2 information sum(n_xy n_xy^T) over the points' unit normals (from neighbours within
    ``radius``). Returns (weakest / strongest eigenvalue, the weakest direction (2,) in the scan's frame); a ratio
    near 0 means the scan can slide along that direction without any point leaving its surface."""
    import open3d as o3d

    if len(points) < 10:
        return 1.0, np.array([1.0, 0.0])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=20))
    n = np.asarray(cloud.normals)[:, :2]  # (N, 2): the ground's normals add nothing here, walls' add most
    w, v = np.linalg.eigh(n.T @ n)
    return (float(w[0] / w[1]) if w[1] > 0 else 0.0), v[:, 0]


def range_image(points: np.ndarray, cell_deg: float = FREE_SPACE_CELL_DEG) -> tuple[np.ndarray, int]:
    """The nearest return per (elevation, azimuth) cell of a scan ``points`` (N, 3) in its own sensor frame, m
    (inf where it saw nothing); and the elevation index of the image's first row."""
    rows, cols = _cells(points, cell_deg)
    first = int(rows.min()) if len(rows) else 0
    image = np.full((int(rows.max()) - first + 1 if len(rows) else 1, int(round(360 / cell_deg))), np.inf)
    np.minimum.at(image, (rows - first, cols), np.linalg.norm(points, axis=1))
    return image, first


def _cells(points: np.ndarray, cell_deg: float) -> tuple[np.ndarray, np.ndarray]:
    r = np.maximum(np.linalg.norm(points, axis=1), 1e-9)
    elevation = np.degrees(np.arcsin(np.clip(points[:, 2] / r, -1.0, 1.0)))
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0])) + 180.0
    cols = (azimuth / cell_deg).astype(np.int64) % int(round(360 / cell_deg))
    return np.floor(elevation / cell_deg).astype(np.int64), cols


def free_space_share(image: tuple[np.ndarray, int], points: np.ndarray, cell_deg: float = FREE_SPACE_CELL_DEG) -> float:
    """Share of ``points`` (N, 3), in the frame of the scan that made ``image`` (:func:`range_image`), that lie in
    space that scan saw empty: nearer than its return in the same cell by ``FREE_SPACE_MARGIN_M`` plus 5 % of that
    return's range. Points in cells it has no return in are not counted (what it did not see says nothing); NaN when
    fewer than ``FREE_SPACE_MIN_JUDGED`` of the points can be judged (a pose that puts the scan where the other one
    saw nothing is not thereby consistent with it)."""
    img, first = image
    rows, cols = _cells(points, cell_deg)
    rows = rows - first
    seen = np.full(len(points), np.inf)
    inside = (rows >= 0) & (rows < img.shape[0])
    seen[inside] = img[rows[inside], cols[inside]]
    judged = np.isfinite(seen)
    if judged.sum() < max(FREE_SPACE_MIN_JUDGED * len(points), 1):
        return float("nan")
    r = np.linalg.norm(points, axis=1)
    return float(np.sum(judged & (r < 0.95 * seen - FREE_SPACE_MARGIN_M)) / judged.sum())


def _fields_dict(record) -> dict:
    """A record dataclass as a dict: its fields in their declared order (the metrics.json key order), values as
    they are (no copies, no conversion)."""
    return {f.name: getattr(record, f.name) for f in fields(record)}


@dataclass
class FailureRecord:
    """One registration that failed a check (``OdometryHealth.records``; metrics.json ``failure_records``)."""

    scan: int  # index of the scan (``OdometryHealth.scans`` before it was counted)
    why: str  # the checks the first registration failed, "; "-joined
    prior: str  # the motion prior whose registration was kept ("velocity": KISS-ICP's own result)
    recovered: bool  # whether the kept registration passed the checks
    step_m: float  # the kept step from the previous pose: translation, m
    step_deg: float  # and rotation, deg

    def as_dict(self) -> dict:
        """metrics.json's form: {"scan", "why", "prior", "recovered", "step_m", "step_deg"}."""
        return _fields_dict(self)


@dataclass
class StepRecord:
    """A registered step against the motion bounds it was judged by (``OdometryHealth.worst_step``)."""

    scan: int  # index of the scan
    step_m: float  # the step from the previous pose: translation, m
    step_deg: float  # and rotation, deg
    dt_s: float | None  # time step from the previous scan, s (None: no scan times)
    bound_m: float  # the translation bound for that time step, m
    bound_deg: float  # the rotation bound, deg
    bound_ratio: float  # the step's largest ratio to its bounds (above 1: beyond them)

    def as_dict(self) -> dict:
        """metrics.json's form: {"scan", "step_m", "step_deg", "dt_s", "bound_m", "bound_deg", "bound_ratio"}."""
        return _fields_dict(self)


@dataclass
class DegenerateStretch:
    """A run of consecutive degenerate scans (``OdometryHealth.degenerate_stretches``), grown scan by scan."""

    first_scan: int  # index of its first scan
    last_scan: int  # index of its last scan so far
    travel_m: float  # the odometry's travel over it, m (the part the weak direction may have got wrong)
    min_ratio: float  # its weakest horizontal constraint (:func:`horizontal_constraint`'s ratio)

    def as_dict(self) -> dict:
        """metrics.json's form: {"first_scan", "last_scan", "travel_m", "min_ratio"}."""
        return _fields_dict(self)


@dataclass
class OdometryHealth:
    """How far a run's odometry can be trusted; ``as_dict`` is what metrics.json holds."""

    scans: int = 0
    failures: int = 0  # registrations that failed a check
    recovered: int = 0  # of them, retried to a candidate that passed
    unrecovered: int = 0  # of them, no candidate passed (the best one was kept)
    records: list[FailureRecord] = field(default_factory=list)  # the first failures, one by one
    worst_step: StepRecord | None = None  # the step closest to (or furthest beyond) its bound (None: none judged)
    path_m: float = 0.0  # travelled, m
    turn_deg: float = 0.0  # turned, deg
    still: bool = False  # set by the pipeline: the trajectory never moved while the scans changed
    degenerate_scans: int = 0  # scans whose surfaces constrain the horizontal translation weakly in one direction
    degenerate_stretches: list[DegenerateStretch] = field(default_factory=list)  # their runs, longest travel first
    degenerate_limit_m: float | None = None  # a stretch longer than this makes the run untrusted (None: never)

    @property
    def long_degenerate(self) -> DegenerateStretch | None:
        """The longest degenerate stretch when it is beyond ``degenerate_limit_m``, else None."""
        if self.degenerate_limit_m is None or not self.degenerate_stretches:
            return None
        longest = self.degenerate_stretches[0]
        return longest if longest.travel_m > self.degenerate_limit_m else None

    @property
    def trusted(self) -> bool:
        return self.unrecovered == 0 and not self.still and self.long_degenerate is None

    def as_dict(self) -> dict:
        """metrics.json's ``odometry_health``: the counts, with the records as plain dicts (``worst_step`` {} when
        no step was judged, ``long_degenerate_stretch`` None when there is none)."""
        long = self.long_degenerate
        return {"trusted": self.trusted, "scans": self.scans, "failures": self.failures, "recovered": self.recovered,
                "unrecovered": self.unrecovered, "path_m": self.path_m, "turn_deg": self.turn_deg, "still": self.still,
                "worst_step": {} if self.worst_step is None else self.worst_step.as_dict(),
                "failure_records": [r.as_dict() for r in self.records],
                "degenerate_scans": self.degenerate_scans,
                "degenerate_stretches": [r.as_dict() for r in self.degenerate_stretches],
                "long_degenerate_stretch": None if long is None else long.as_dict(),
                "degenerate_limit_m": self.degenerate_limit_m}


class Odometry:
    """Registers scans one by one (KISS-ICP plus the failure check); poses are T_world_sensor, odometry frame."""

    def __init__(self, config: Optional[OdometryConfig] = None):
        self.config = config or OdometryConfig()
        self._kiss = _make_kiss(self.config.to_kiss(), self.config.deterministic)
        self.health = OdometryHealth(degenerate_limit_m=self.config.health.untrusted_degenerate_m)
        self._voxel = float(self._kiss.config.mapping.voxel_size)
        self._last_time: float | None = None
        self._last_dt: float | None = None  # time step of the previous registration, s
        self._period: float | None = None  # the sensor's scan period, s (for deskewing across gaps)
        self._prev_tree = None  # scipy cKDTree of the previous scan's registration points, world frame
        self._inliers: list[float] = []  # recent inlier shares
        self._structure_inliers: list[float] = []  # the same for the points above the ground
        self._map_fits: list[float] = []  # recent fits to the local map (health.map_fit_drop)
        self._conflicts: list[float] = []  # recent free-space conflicts with the previous scan (trusted scans)
        self._trusted_step = np.eye(4)  # the last step that passed the checks (or was recovered)
        self._trusted_sizes: list[tuple[float, float]] = []  # (m, deg) of the recent trusted steps
        self._prev_points: np.ndarray | None = None  # (N, 3) the previous scan, sensor frame (coarse alignment,
        # free-space check)
        self._free_space: tuple[int, tuple[np.ndarray, int]] | None = None  # (scan count, the previous scan's range image)
        self.last_prior = "velocity"  # the first guess the last registration started from
        self.last_guesses: list[dict] = []  # every first guess of the last scan: name, step, map fit, free-space conflict
        self._map_tree = None  # (scan count, KD-tree of the local map near the sensor) of one scan
        self._structure: tuple[int, np.ndarray] | None = None  # (scan count, that scan's structure points (M, 3))
        self._degenerate_run: DegenerateStretch | None = None  # the degenerate stretch the previous scan belonged to
        self._base = np.eye(4)  # T_world_kiss: the local map's frame in the odometry frame (rebase_every_m)

    def set_scan_period(self, period: float | None) -> None:
        """The sensor's nominal scan period (median time step); deskewing uses it across time gaps."""
        self._period = period if period and period > 0 else None

    def register(self, points: np.ndarray, timestamps: np.ndarray | None = None, time: float | None = None) -> np.ndarray:
        """Register one scan ((N, 3) float64, sensor frame; ``timestamps`` per point, ``time`` of the scan, s).

        Returns its pose (4, 4).
        """
        kiss, health = self._kiss, self.health
        stamps = np.asarray([] if timestamps is None else timestamps, dtype=np.float64)
        if stamps.size != len(points):
            stamps = np.array([])  # no per-point times: deskewing is off for this scan
        dt = None
        if time is not None and self._last_time is not None and time > self._last_time:
            dt = float(time - self._last_time)
        last_pose, last_delta = kiss.last_pose, kiss.last_delta

        # deskew with the motion over one scan period, not over a time gap between keyframes
        deskew_delta = last_delta
        if self._period and self._last_dt and self._last_dt > 1.5 * self._period:
            deskew_delta = scale_motion(last_delta, self._period / self._last_dt)
        frame = kiss.preprocessor.preprocess(np.ascontiguousarray(points, dtype=np.float64), stamps, deskew_delta)
        source, frame_downsample = kiss.voxelize(frame)
        sigma = kiss.adaptive_threshold.get_threshold()
        prior, pose = self._register_from_priors(frame, source, last_pose, last_delta, sigma, dt)
        if self.config.health.enabled and len(source):
            if not kiss.local_map.empty():
                pose = self._check_and_recover(source, pose, last_pose, last_delta, sigma, dt)
                self._note_degenerate(source, pose, last_pose)
            self._prev_tree = _tree(source @ pose[:3, :3].T + pose[:3, 3])

        self._prev_points = frame
        kiss.adaptive_threshold.update_model_deviation(np.linalg.inv(prior) @ pose)
        kiss.local_map.update(frame_downsample, pose)
        kiss.last_delta = np.linalg.inv(last_pose) @ pose
        kiss.last_pose = pose
        health.scans += 1
        m, deg = step_size(kiss.last_delta)
        health.path_m += m
        health.turn_deg += deg
        if time is not None:
            self._last_dt = dt if dt is not None else self._last_dt
            self._last_time = float(time)
        world_pose = self._base @ pose
        if self.config.rebase_every_m is not None and np.linalg.norm(pose[:3, 3]) > self.config.rebase_every_m:
            self._rebase(pose)
        return world_pose

    def _rebase(self, pose: np.ndarray) -> None:
        """Re-express the local map (and the previous scan's points) in the frame of ``pose`` (4, 4, local-map frame);
        the constant-velocity step is relative and carries over."""
        kiss, inv = self._kiss, np.linalg.inv(pose)
        points = kiss.local_map.point_cloud()
        kiss.local_map.clear()
        kiss.local_map.add_points(np.ascontiguousarray(points @ inv[:3, :3].T + inv[:3, 3]))
        if self._prev_tree is not None:
            self._prev_tree = _tree(self._prev_tree.data @ inv[:3, :3].T + inv[:3, 3])
        self._map_tree = None
        kiss.last_pose = np.eye(4)
        self._base = self._base @ pose

    # -- first guesses -------------------------------------------------------------------------------------
    def _is_gap(self, dt: float | None) -> bool:
        """Whether the time step ``dt`` breaks the constant-velocity assumption (a sensor at a constant rate never
        does: its registrations are KISS-ICP's own)."""
        r = self.config.priors.gap_ratio
        refs = [x for x in (self._last_dt, self._period) if x]
        return dt is not None and any(not ref / r <= dt <= ref * r for ref in refs)

    def _first_guesses(self, frame: np.ndarray, last_pose: np.ndarray, last_delta: np.ndarray,
                       dt: float | None) -> list[tuple[str, np.ndarray]]:
        """Named first guesses (4, 4), world frame; the constant-velocity one first."""
        c = self.config.priors
        guesses = [("velocity", last_pose @ last_delta)]
        if c.mode == "off" or self._kiss.local_map.empty():
            return guesses
        if c.mode == "gaps" and not self._is_gap(dt):
            return guesses
        if dt is not None and self._last_dt and self.health.scans > 1:
            s = float(np.clip(dt / self._last_dt, 1.0 / c.max_velocity_scale, c.max_velocity_scale))
            if abs(s - 1.0) > 0.05:
                guesses.append(("velocity_x_dt", last_pose @ scale_motion(last_delta, s)))
        elif dt is None and self._frame_mode() and self.health.scans > 1:  # no time step: the step may be longer
            for k in FRAME_VELOCITY_SCALES:
                guesses.append((f"velocity_x{k:g}", last_pose @ scale_motion(last_delta, k)))
        if c.coarse and self._prev_points is not None:
            yaw_v = float(transform.Rotation.from_matrix(last_delta[:3, :3]).as_euler("zyx")[0])
            centers = self._gap_centers(last_delta, dt)
            if c.coarse_radius_m is None:
                c = c.model_copy(update={"coarse_radius_m": self.config.data.max_range})
            forward = lambda T: not self._reverses(T, last_delta, dt)  # noqa: E731
            for k, T in enumerate(coarse_alignments(frame, self._prev_points, c, yaws=[yaw_v], centers=centers,
                                                    admissible=forward)):
                guesses.append((f"coarse{k}", last_pose @ T))
        return guesses

    def _gap_centers(self, last_delta: np.ndarray, dt: float | None) -> list[np.ndarray]:
        """(2,) xy shifts, m, around which the coarse alignment also searches: every ``coarse_max_shift_m`` along the
        previous step's direction, out to where the previous speed would carry the sensor in ``dt`` (at most
        max_range). Along a straight line, not the previous step's arc: after a gap the turn is unknown."""
        c = self.config.priors
        t = last_delta[:2, 3]
        norm = float(np.linalg.norm(t))
        if norm < 0.1:
            return []
        if dt is None and self._frame_mode():  # no time step: the gap may be as long as the sensor sees
            reach = self.config.data.max_range
        elif dt is None or not self._last_dt:
            return []
        else:
            reach = min(norm * dt / self._last_dt, self.config.data.max_range)
        return [t / norm * d for d in np.arange(c.coarse_max_shift_m, reach + c.coarse_max_shift_m / 2,
                                                 c.coarse_max_shift_m)]

    def _reverses(self, step: np.ndarray, last_delta: np.ndarray, dt: float | None) -> bool:
        """Whether ``step`` (4, 4) runs backwards along the previous step's direction beyond ``max_reverse_mps``."""
        bound = self.config.priors.max_reverse_mps
        t = last_delta[:3, 3]
        if bound is None or np.linalg.norm(t) < 0.5:
            return False
        if dt is None:  # no time step: never further back than one typical recent step
            if not self._frame_mode() or len(self._trusted_sizes) < MIN_INLIER_HISTORY:
                return False
            back = float(np.median([m for m, _ in self._trusted_sizes])) + 1.0
        else:
            back = bound * dt + 1.0
        return float(-step[:3, 3] @ t / np.linalg.norm(t)) > back

    def _align(self, source: np.ndarray, prior: np.ndarray, sigma: float) -> np.ndarray:
        """KISS-ICP's registration of ``source`` (N, 3) against the local map from ``prior`` (4, 4)."""
        kiss = self._kiss
        return kiss.registration.align_points_to_map(points=source, voxel_map=kiss.local_map, initial_guess=prior,
                                                     max_correspondance_distance=3 * sigma, kernel=sigma)

    def _map_score(self, source: np.ndarray, last_pose: np.ndarray):
        """pose -> share of ``source``'s structure points within a voxel of the local map near ``last_pose``: how
        candidate poses of one scan are compared (first guesses and recovery alike). The local map's tree is built
        once per scan and shared by both."""
        if self._map_tree is None or self._map_tree[0] != self.health.scans:
            map_points = self._kiss.local_map.point_cloud()
            near = np.linalg.norm(map_points - last_pose[:3, 3], axis=1) <= self.config.data.max_range
            self._map_tree = (self.health.scans, _tree(map_points[near]))
        tree, scored = self._map_tree[1], self._scan_structure(source)
        return lambda pose: _inlier_share(tree, scored @ pose[:3, :3].T + pose[:3, 3], self._voxel)

    def _free_space_conflict(self, source: np.ndarray, last_pose: np.ndarray):
        """pose (4, 4) -> how much this scan and the previous one contradict each other's free space under it: the
        larger of the share of ``source``'s points in space the previous scan saw empty and the share of the previous
        scan's points in space this one saw empty (:func:`free_space_share`; both ways, so that a step too short and
        one too long are both seen; NaN when neither can be judged). None when the check is off or there is no
        previous scan. The range images are built once per scan and shared by the first guesses and the health
        check."""
        if self.config.health.free_space_margin is None or self._prev_points is None or not len(self._prev_points) \
                or not len(source):
            return None
        if self._free_space is None or self._free_space[0] != self.health.scans:
            prev = self._prev_points
            self._free_space = (self.health.scans,
                                (range_image(prev), range_image(source), self._sample(prev), self._sample(source)))
        prev_image, image, prev_sample, sample = self._free_space[1]
        inv = np.linalg.inv(last_pose)

        def conflict(pose: np.ndarray) -> float:
            T = inv @ pose  # this scan's pose in the previous scan's sensor frame
            Ti = np.linalg.inv(T)
            shares = (free_space_share(prev_image, sample @ T[:3, :3].T + T[:3, 3]),
                      free_space_share(image, prev_sample @ Ti[:3, :3].T + Ti[:3, 3]))
            return float("nan") if np.isnan(shares).all() else float(np.nanmax(shares))
        return conflict

    def _free_of_conflict(self, candidates: list, source: np.ndarray, last_pose: np.ndarray,
                          pose_of) -> tuple[list, np.ndarray]:
        """``candidates`` (in order) less those whose pose (``pose_of(candidate)``, (4, 4)) contradicts the previous
        scan's free space by more than ``health.free_space_margin`` beyond the level of the recent trusted scans
        (before there are enough of them: beyond the cleanest candidate). A candidate that cannot be judged (it puts
        the scan where the previous one saw nothing) is kept, and never sets the level; at least one is kept.
        Returns (the kept candidates, every candidate's conflict share (NaN: not judged or check off))."""
        conflict = self._free_space_conflict(source, last_pose) if len(candidates) > 1 else None
        if conflict is None:
            return candidates, np.full(len(candidates), np.nan)
        shares = np.array([conflict(pose_of(c)) for c in candidates])
        judged = shares[np.isfinite(shares)]
        if not len(judged):
            return candidates, shares
        level = self._recent(self._conflicts)
        floor = (level if level is not None else float(judged.min())) + self.config.health.free_space_margin
        kept = [c for c, share in zip(candidates, shares) if not share > floor]  # NaN: kept
        return kept or [candidates[int(np.nanargmin(shares))]], shares

    def _scan_structure(self, source: np.ndarray) -> np.ndarray:
        """The scan's points above the ground (:func:`_structure_points`), found once per scan: the first guesses,
        the health check and the recovery all score poses on them."""
        if self._structure is None or self._structure[0] != self.health.scans:
            self._structure = (self.health.scans, _structure_points(source))
        return self._structure[1]

    def _register_from_priors(self, frame, source, last_pose, last_delta, sigma, dt) -> tuple[np.ndarray, np.ndarray]:
        """ICP against the local map from each first guess; returns (the guess, the pose) with the most inliers."""
        guesses = self._first_guesses(frame, last_pose, last_delta, dt)
        self.last_prior = "velocity"
        self.last_guesses = []
        if len(guesses) == 1 or not len(source):
            return guesses[0][1], self._align(source, guesses[0][1], sigma)
        score = self._map_score(source, last_pose)
        results = []
        for name, prior in guesses:
            pose = self._align(source, prior, sigma)
            if name != "velocity" and self._reverses(np.linalg.inv(last_pose) @ pose, last_delta, dt):
                continue
            results.append((name, prior, pose, score(pose)))
        kept, conflicts = self._free_of_conflict(results, source, last_pose, lambda c: c[2])
        self.last_guesses = [{"name": name, "step": np.linalg.inv(last_pose) @ pose, "map_fit": share,
                              "conflict": float(c), "kept": any(k[0] == name for k in kept)}
                             for (name, _, pose, share), c in zip(results, conflicts)]
        best = None
        for name, prior, pose, share in kept:
            margin = 0.0 if best is None or best[0] != "velocity" else self.config.priors.switch_margin
            if best is None or share > best[3] + margin:
                best = (name, prior, pose, share)
        self.last_prior = best[0]
        return best[1], best[2]

    # -- the failure check ---------------------------------------------------------------------------------
    def _bounds(self, dt: float | None) -> tuple[float, float] | None:
        """(m, deg) a step may reach in time ``dt``; without a time step, from the frames themselves: a multiple
        of the recent trusted steps' median (``health.frame_step_growth``); None until there are enough of them."""
        h = self.config.health
        if dt is None:
            if h.frame_step_growth is None or len(self._trusted_sizes) < MIN_INLIER_HISTORY:
                return None
            m, deg = np.median(np.asarray(self._trusted_sizes), axis=0)
            return h.frame_step_growth * m + h.step_slack_m, h.frame_step_growth * deg + h.step_slack_deg
        return h.max_speed_mps * dt + h.step_slack_m, h.max_turn_rate_dps * dt + h.step_slack_deg

    def _frame_mode(self) -> bool:
        """Whether steps without a time step are judged from the frames themselves (health.frame_step_growth)."""
        return self.config.health.frame_step_growth is not None

    def _plausible(self, step: np.ndarray, bounds) -> tuple[bool, float]:
        """Whether a step fits the bounds, and its largest ratio to them."""
        if bounds is None:
            return True, 0.0
        m, deg = step_size(step)
        ratio = max(m / bounds[0], deg / bounds[1])
        return ratio <= 1.0, ratio

    def _sample(self, source: np.ndarray) -> np.ndarray:
        if len(source) <= INLIER_SAMPLE:
            return source
        return source[np.linspace(0, len(source) - 1, INLIER_SAMPLE).astype(np.int64)]  # even, deterministic

    def _note_degenerate(self, source: np.ndarray, pose: np.ndarray, last_pose: np.ndarray) -> None:
        """Flag the scan when its surfaces leave its horizontal translation weakly constrained
        (``health.degenerate_ratio``): ICP then slides along the weak direction (a street between blank walls,
        an open field) scan after scan, which neither the step bounds nor the inlier share see.
        Only reported (``degenerate_scans``, ``degenerate_stretches``): with no other sensor there is nothing to
        take the weak direction's motion from (the constant velocity lags as much as ICP does)."""
        h, health = self.config.health, self.health
        if h.degenerate_ratio is None:
            return
        ratio, _ = horizontal_constraint(source, 3.0 * self._voxel)
        if ratio >= h.degenerate_ratio:
            self._degenerate_run = None
            return
        m = step_size(np.linalg.inv(last_pose) @ pose)[0]
        health.degenerate_scans += 1
        run = self._degenerate_run
        if run is None:  # a new stretch of consecutive degenerate scans
            run = DegenerateStretch(first_scan=health.scans, last_scan=health.scans, travel_m=m, min_ratio=ratio)
            self._degenerate_run = run
            health.degenerate_stretches.append(run)
        else:
            run.last_scan, run.travel_m, run.min_ratio = health.scans, run.travel_m + m, min(run.min_ratio, ratio)
        health.degenerate_stretches.sort(key=lambda r: -r.travel_m)
        del health.degenerate_stretches[MAX_FAILURE_RECORDS:]
        if not any(r is run for r in health.degenerate_stretches):  # dropped from the list: start a new one
            self._degenerate_run = None

    def _check_and_recover(self, source, pose, last_pose, last_delta, sigma, dt) -> np.ndarray:
        h, health = self.config.health, self.health
        tol = 1.5 * self._voxel  # registration points are 1.5 voxels apart
        bounds = self._bounds(dt)
        frame_bounds = dt is None and bounds is not None
        sample = self._sample(source)
        step = np.linalg.inv(last_pose) @ pose
        ok_motion, ratio = self._plausible(step, bounds)
        recent = self._recent(self._inliers)
        recent_structure = self._recent(self._structure_inliers)
        # after a gap the scan overlaps the previous one less however right its pose is, so a low share there is no
        # sign of failure as long as the two scans do not contradict each other's free space (with no free-space
        # check: after a time gap); the step bounds still apply
        gap = self._is_gap(dt)
        conflict = self._free_space_conflict(source, last_pose)
        recent_conflict = self._recent(self._conflicts) if conflict is not None else None

        def free(pose) -> bool | None:
            """Whether the pose keeps to the previous scan's free space (None: not judged)."""
            share = float("nan") if conflict is None or recent_conflict is None else conflict(pose)
            return None if np.isnan(share) else bool(share <= recent_conflict + h.free_space_margin)

        def low_overlap(pose) -> bool:
            clean = free(pose)
            return gap if clean is None else clean
        # the share of all points is mostly ground, which fits under a wrong heading too (a corner whose turn the
        # constant velocity missed keeps most of it); the share of the structure above the ground collapses
        structure = self._sample(self._scan_structure(source))

        def inliers(pose) -> tuple[float | None, float | None, bool]:
            if self._prev_tree is None:
                return None, None, True
            R, t = pose[:3, :3], pose[:3, 3]
            share = _inlier_share(self._prev_tree, sample @ R.T + t, tol)
            s_share = _inlier_share(self._prev_tree, structure @ R.T + t, tol)
            ok = ((recent is None or share >= h.inlier_collapse_ratio * recent)
                  and (recent_structure is None or s_share >= h.inlier_collapse_ratio * recent_structure))
            return share, s_share, ok or low_overlap(pose)

        share, s_share, ok_inliers = inliers(pose)
        # the map-fit check (health.map_fit_drop): a pose's fit to the local map against the recent median
        map_fit = self._map_score(source, last_pose) if h.map_fit_drop is not None else None
        recent_fit = self._recent(self._map_fits) if map_fit is not None else None

        def fits(fit: float | None) -> bool:
            return recent_fit is None or fit >= recent_fit - h.map_fit_drop

        fit = None if map_fit is None else map_fit(pose)
        ok_fit = fits(fit)
        trusted = ok_motion and ok_inliers and ok_fit
        if not trusted:
            m, deg = step_size(step)
            span = f"for {dt:.3f} s" if dt is not None else "for one frame (no scan times)"
            why = [] if ok_motion else [f"step {m:.2f} m / {deg:.1f} deg beyond {bounds[0]:.2f} m / {bounds[1]:.1f} deg "
                                        f"{span}"]
            if not ok_inliers and recent is not None and share < h.inlier_collapse_ratio * recent:
                why.append(f"inlier share {share:.2f} < {h.inlier_collapse_ratio:g} x recent {recent:.2f}")
            if not ok_inliers and recent_structure is not None and s_share < h.inlier_collapse_ratio * recent_structure:
                why.append(f"structure inlier share {s_share:.2f} < {h.inlier_collapse_ratio:g} x recent "
                           f"{recent_structure:.2f}")
            if not ok_inliers and free(pose) is False:
                why.append(f"free-space conflict {conflict(pose):.2f} > recent {recent_conflict:.2f} + "
                           f"{h.free_space_margin:g}")
            if not ok_fit:
                why.append(f"map fit {fit:.2f} < recent {recent_fit:.2f} - {h.map_fit_drop:g}")
            first, first_motion_ok = (pose, share, s_share), ok_motion
            pose, chosen, _, candidates = self._recover(source, pose, last_pose, last_delta, sigma, dt, bounds)
            step = np.linalg.inv(last_pose) @ pose
            ok_motion, ratio = self._plausible(step, bounds)
            share, s_share, ok_inliers = inliers(pose)
            fit = None if map_fit is None else map_fit(pose)
            # a bound read from the frames sends a long step to the search, but does not fail the one that fits
            # best (a keyframe after a gap): only the evidence of the scan itself does
            ok = (ok_motion or frame_bounds) and ok_inliers and fits(fit)
            if not ok and first_motion_ok:  # no candidate passes: replace KISS-ICP's own result only to fix motion
                (pose, share, s_share), chosen = first, "velocity"
            elif not ok and frame_bounds:
                # bounds read from the frames are a guess, not physics: the candidate that fits the map best
                score = self._map_score(source, last_pose)
                chosen, pose = max(candidates, key=lambda c: score(c[1]))
            elif not ok:  # nothing passes and KISS-ICP's motion is implausible: the candidate whose step is
                # closest to the last step that passed (the best-fitting one was no evidence: it failed a check)
                chosen, pose = min(candidates, key=lambda c: self._step_change(c[1], last_pose, bounds))
                share, s_share, _ = inliers(pose)
                step = np.linalg.inv(last_pose) @ pose
                ratio = self._plausible(step, bounds)[1]
            if map_fit is not None and not ok:  # a fallback pose: its own fit goes into the history
                fit = map_fit(pose)
            health.failures += 1
            trusted = ok
            if ok:
                health.recovered += 1
            else:
                health.unrecovered += 1
            if len(health.records) < MAX_FAILURE_RECORDS:
                health.records.append(FailureRecord(scan=health.scans, why="; ".join(why), prior=chosen, recovered=ok,
                                                    step_m=step_size(step)[0], step_deg=step_size(step)[1]))
        worst = health.worst_step
        if bounds is not None and ratio >= (-1.0 if worst is None else worst.bound_ratio):
            m, deg = step_size(step)
            health.worst_step = StepRecord(scan=health.scans, step_m=m, step_deg=deg, dt_s=dt, bound_m=bounds[0],
                                           bound_deg=bounds[1], bound_ratio=ratio)
        if trusted:  # this scan passed or was recovered
            self._trusted_step = np.linalg.inv(last_pose) @ pose
            self._trusted_sizes = (self._trusted_sizes + [step_size(self._trusted_step)])[-INLIER_WINDOW:]
        if fit is not None:
            self._map_fits = (self._map_fits + [fit])[-INLIER_WINDOW:]
        final_conflict = conflict(pose) if conflict is not None and trusted else float("nan")
        if np.isfinite(final_conflict):
            self._conflicts = (self._conflicts + [final_conflict])[-INLIER_WINDOW:]
        if share is not None and not gap:
            self._inliers = (self._inliers + [share])[-INLIER_WINDOW:]
            self._structure_inliers = (self._structure_inliers + [s_share])[-INLIER_WINDOW:]
        return pose

    def _step_change(self, pose: np.ndarray, last_pose: np.ndarray, bounds) -> float:
        """How far the step to ``pose`` (4, 4) is from the last trusted step, as a fraction of the step bounds."""
        m, deg = pose_difference(self._trusted_step, np.linalg.inv(last_pose) @ pose)
        return m / bounds[0] + deg / bounds[1]

    @staticmethod
    def _recent(shares: list[float]) -> float | None:
        """The median of the recent inlier shares, once there are enough of them."""
        return float(np.median(shares)) if len(shares) >= MIN_INLIER_HISTORY else None

    def _recover(self, source, first, last_pose, last_delta, sigma, dt, bounds) -> tuple[np.ndarray, str, bool, list]:
        """Register ``source`` from every other motion prior; returns (pose, prior name, plausible, every candidate
        as (name, pose))."""
        h = self.config.health
        priors = {"identity": last_pose}
        if dt is not None and self._last_dt:
            priors["velocity_x_dt"] = last_pose @ scale_motion(last_delta, min(dt / self._last_dt, 10.0))
        elif dt is None and self._frame_mode():  # no time step: the previous step shorter and longer
            for s in FRAME_VELOCITY_SCALES:
                priors[f"velocity_x{s:g}"] = last_pose @ scale_motion(last_delta, s)
        for y in h.yaw_search_deg:
            for sign in (1, -1):
                priors[f"yaw{sign * y:+g}"] = last_pose @ _yaw(sign * y)
        for y in h.yaw_search_deg:  # a turn that began since the last scan: the constant velocity, turned
            for sign in (1, -1):
                priors[f"velocity_yaw{sign * y / 2:+g}"] = last_pose @ last_delta @ _yaw(sign * y / 2)
        score = self._map_score(source, last_pose)

        def ratio(pose):
            return self._plausible(np.linalg.inv(last_pose) @ pose, bounds)[1]

        candidates = [("velocity", first, score(first), ratio(first))]
        for name, prior in priors.items():
            pose = self._align(source, prior, sigma)
            candidates.append((name, pose, score(pose), ratio(pose)))
        candidates = self._free_of_conflict(candidates, source, last_pose, lambda c: c[1])[0]
        if h.recovery_fit_margin is not None:  # only candidates that fit about as well as the best one
            floor = max(c[2] for c in candidates) - h.recovery_fit_margin
            candidates = [c for c in candidates if c[2] >= floor]
        named = [(c[0], c[1]) for c in candidates]
        plausible = [c for c in candidates if c[3] <= 1.0]
        if not plausible and dt is None:  # bounds read from the frames: the candidate that fits the map best
            best = max(candidates, key=lambda c: c[2])
            return best[1], best[0], False, named
        if not plausible:  # nothing fits the motion bounds: the least implausible step
            best = min(candidates, key=lambda c: c[3])
            return best[1], best[0], False, named
        best = plausible[0]
        for c in plausible[1:]:  # more inliers win, by a margin over the earlier (simpler) priors
            if c[2] > best[2] + SWITCH_MARGIN:
                best = c
        return best[1], best[0], True, named

    @property
    def pose(self) -> np.ndarray:
        return self._base @ self._kiss.last_pose

    def local_map(self) -> np.ndarray:
        """The local map's points (M, 3) in the odometry (world) frame."""
        points = np.asarray(self._kiss.local_map.point_cloud(), dtype=np.float64)
        return points @ self._base[:3, :3].T + self._base[:3, 3]
