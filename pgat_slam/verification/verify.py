"""Geometric verification of a loop candidate: register the query keynode cloud to the match's.

Both clouds are (N, 3) float64 in their own sensor frames, each built from its own keynode's scans
(pgat_slam.keynodes); no odometry pose enters, so the result is evidence independent of the
odometry's relative pose. Steps:

1. Voxel-downsample both clouds (``voxel_size``); estimate the match cloud's normals. Cheap
   rejections first: too few points, too little structure above the ground.
2. Initial alignment hypotheses, never from odometry. Yaw: the candidate's ``yaw_guess`` and (with
   ``initial_alignment: auto``, or without a guess) the ``num_yaw_hypotheses`` best local minima of
   the Scan Context distance over column shifts (:func:`pgat_slam.place.descriptors.shift_distances`),
   optionally the first turned by 180 deg. For each yaw the xy translation is the peak of the
   cross-correlation of bird's-eye-view structure images (:func:`bev_translation`). Global
   registration (FPFH features + RANSAC, open3d) is added when configured, or under ``auto`` only
   when the yaw hypotheses fit badly (coarse fitness below min_fitness) or are ambiguous (a distinct
   rival within ``min_margin``), which keeps it off most candidates.
3. Point-to-plane ICP (open3d, Tukey kernel) over the ``icp_distances`` schedule (max
   correspondence distances, coarse to fine): every hypothesis gets ``hypothesis_iterations`` of
   the first stage on ``coarse_voxel_size`` clouds; the one with the highest fitness there runs
   all but the last stage on the coarse clouds (rejected if its coarse fitness, which is measured
   at the wider coarse_voxel_size distance, is already below min_fitness) and the last stage on
   the ``voxel_size`` clouds.
4. One more ICP iteration from the result must barely move it ("icp did not converge" otherwise).
   Fitness (fraction of the query's structure points with a match structure point within the last
   ICP distance), inlier RMSE and voxel overlap are measured on structure (non-ground) points only.
5. Acceptance, each test meaningful on sparse clouds too (fitness alone is not): converged; the
   best hypothesis beats every distinct rival by ``min_margin`` (self-similar roads and corridors
   give several almost equal alignments); fine ICP stays within ``max_refinement_m`` /
   ``max_refinement_deg`` of the coarse estimate it started from (coarse and fine agree);
   |translation| <= max_translation; fitness >= min_fitness; inlier RMSE <= max_inlier_rmse;
   overlap >= min_overlap; and (``basin_shift_m``) the solution is the one minimum within reach along its
   weakest translation direction: ICP from the solution shifted both ways along that direction
   (:func:`weakest_direction`) must come back, or end where it fits clearly worse (:func:`basin_rival`).
   A registration that slid along a corridor or a row of facades sits in one of several minima that fit
   about equally; the closure itself then carries no evidence which one is right. The first failed test is
   the rejection reason.

:func:`refine_on_scans` re-registers an accepted submap closure on the two keynodes' own scans (a
submap composed with bad short-range odometry is warped; the bare scans are not) under the same tests.
:class:`PreparedCloud` holds what one cloud contributes (downsampled clouds, normals, ground mask,
Scan Context, FPFH features, k-d tree), so a caller that keeps it computes each keynode's share once;
every function here takes (N, 3) points or a PreparedCloud.

:func:`information_from_icp` gives the 6x6 information matrix of an accepted registration in
GTSAM's tangent order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from pgat_slam.place.descriptors import (
    check_points,
    scan_context,
    shift_distances,
    shift_to_yaw,
)
from pgat_slam.keynodes import cell_keys
from pgat_slam.lazy import LazyModule
from pgat_slam.metrics import pose_difference
from pgat_slam.types import Verification

o3d = LazyModule("open3d")  # imported when a registration first runs
reg = LazyModule("open3d.pipelines.registration")
spatial = LazyModule("scipy.spatial")


class VerificationConfig(BaseModel):
    """ICP verification of loop candidates and the acceptance tests."""

    model_config = ConfigDict(extra="forbid")

    voxel_size: float = Field(0.5, gt=0, description="metres; both clouds are voxel-downsampled to this first")
    coarse_voxel_size: float = Field(
        1.0, gt=0, description="metres; clouds of the first ICP stage, where all initial hypotheses compete"
    )
    min_points: int = Field(100, ge=3, description="reject when either downsampled cloud has fewer points")
    max_correction_rate: float = Field(
        0.1, gt=0, description="reject a closure whose implied correction of the current graph estimate exceeds "
        "this fraction of the travel between its keynodes (odometry drift is a small fraction of the travel, "
        "an aliased match is off by far more)")
    min_correction_m: float = Field(10.0, ge=0, description="metres; the correction always allowed, whatever the travel")
    ground_cell: float = Field(2.0, gt=0, description="metres; column size of the ground filter (see structure_mask)")
    ground_height: float = Field(0.3, ge=0, description="metres above a column's lowest point that count as structure")
    min_structure_points: int = Field(50, ge=1, description="reject when either cloud has fewer structure points")
    initial_alignment: Literal["auto", "scancontext_yaw", "fpfh_ransac", "both"] = Field(
        "auto",
        description="coarse alignment: yaw hypotheses from the yaw guess / Scan Context column shifts, "
        "an FPFH + RANSAC global registration, or both (all hypotheses compete on ICP fitness); auto: the "
        "yaw guess and the Scan Context shifts, and FPFH + RANSAC only when they fit badly or are ambiguous",
    )
    min_margin: float = Field(
        0.1, ge=0, lt=1, description="reject when a distinct alignment's coarse fitness is within this fraction "
        "of the best's (self-similar scenes: roads, corridors)")
    distinct_m: float = Field(2.0, gt=0, description="m; alignments farther apart than this are distinct hypotheses")
    distinct_deg: float = Field(10.0, gt=0, description="deg; alignments turned more than this are distinct hypotheses")
    max_refinement_m: float = Field(
        3.0, gt=0, description="m; reject when fine ICP moves the coarse estimate (yaw + BEV or RANSAC) farther")
    max_refinement_deg: float = Field(10.0, gt=0, description="deg; the same bound for rotation")
    num_yaw_hypotheses: int = Field(2, ge=1, description="Scan Context shifts tried when no yaw guess is given")
    try_opposite_yaw: bool = Field(False, description="also try the first yaw hypothesis turned by 180 deg")
    yaw_num_sectors: int = Field(
        120, ge=4, description="Scan Context sectors for the yaw search (360/n deg resolution)"
    )
    yaw_num_rings: int = Field(20, gt=0, description="Scan Context rings for the yaw search")
    yaw_max_range: float = Field(80.0, gt=0, description="metres; Scan Context range for the yaw search")
    bev_radius: float = Field(
        50.0,
        gt=0,
        description="metres; extent of the bird's-eye-view images whose correlation gives the initial translation",
    )
    fpfh_max_iterations: int = Field(
        100_000, gt=0, description="most RANSAC iterations of the FPFH registration; it stops as soon as a hypothesis "
        "reaches 0.999 confidence, so a matching pair ends early and a pair that does not match runs them all "
        "(a lower cap also cuts off matching pairs that need more: docs/results/speed_second_pass.md)")
    fpfh_max_nn: int = Field(100, ge=5, description="neighbours (within 5 coarse voxels) of one FPFH feature")
    fpfh_mutual: bool = Field(True, description="FPFH correspondences must be mutual nearest neighbours")
    fpfh_seed: int = Field(0, ge=0, description="seed of open3d's random generator for the FPFH RANSAC")
    icp_distances: list[float] = Field(
        [2.0, 1.0, 0.5], description="metres; ICP max correspondence distance per stage, coarse to fine"
    )
    icp_max_iterations: int = Field(30, gt=0, description="ICP iterations per stage")
    hypothesis_iterations: int = Field(
        10, gt=0, description="first-stage ICP iterations each initial hypothesis gets before the best is chosen"
    )
    converged_translation: float = Field(0.05, gt=0, description="metres; max move of one extra ICP iteration")
    converged_rotation_deg: float = Field(0.5, gt=0, description="deg; max turn of one extra ICP iteration")
    min_fitness: float = Field(
        0.5, ge=0, le=1,
        description="min fraction of downsampled query points with a match point within the last icp_distances entry",
    )
    max_inlier_rmse: float = Field(0.3, gt=0, description="metres; max RMSE over the inlier correspondences")
    overlap_voxel_size: float = Field(1.0, gt=0, description="metres; voxel size of the overlap test")
    min_overlap: float = Field(
        0.4,
        ge=0,
        le=1,
        description="min shared occupied voxels / occupied voxels of the smaller cloud, after alignment",
    )
    max_translation: float = Field(30.0, gt=0, description="metres; reject alignments that move the query farther")
    track_travel_m: float = Field(
        20.0, ge=0, description="metres; a candidate whose query lies within this travel after the query of a committed "
        "closure, and whose match within this distance of that closure's match in the graph, is first registered from "
        "the estimate that closure carries over (one ICP, no global search), and rejected if that fails. 0: never")
    refine_on_scans: bool = Field(
        True, description="where keynode clouds are submaps, re-register an accepted closure on the two keynodes' own "
        "scans (undistorted by the odometry that composed the submaps); it must pass the same tests")
    scans_first: bool = Field(
        True, description="with refine_on_scans, a candidate registered from a carried-over estimate is first "
        "registered on the two keynodes' scans from it (the test it must pass anyway, on a few thousand points "
        "instead of the submaps' tens of thousands): one the scans reject costs no submap registration")
    basin_shift_m: float = Field(
        1.0, ge=0, description="metres; an accepted registration is re-run from its solution shifted this far both ways "
        "along its weakest translation direction (the largest axis of the translation covariance of its point-to-plane "
        "information, information_from_icp); 0: no such test")
    basin_distinct_m: float = Field(
        0.4, gt=0, description="metres; a shifted start whose ICP ends farther than this from the solution, with a "
        "fitness within min_margin of the solution's (or above it), is a rival: the registration is rejected as "
        "ambiguous along its weakest direction (a corridor, a row of facades: ICP slides)")
    sigma_translation: float = Field(
        0.1,
        gt=0,
        description="metres; information_from_icp's translation sigma for a scene constrained equally in x, y, z",
    )

    @field_validator("icp_distances")
    @classmethod
    def _non_empty_positive(cls, v: list[float]) -> list[float]:
        if not v or min(v) <= 0:
            raise ValueError(f"icp_distances must be a non-empty list of positive distances, got {v}")
        return v


def _rz(yaw: float) -> np.ndarray:
    """(4, 4) rotation about z by yaw (rad)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _downsample(points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)


def _with_normals(pcd: o3d.geometry.PointCloud, voxel: float) -> o3d.geometry.PointCloud:
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=10))
    return pcd


class PreparedCloud:
    """One keynode cloud made ready for verification, so that each keynode's share is computed once however
    many candidates it takes part in (as query or as match): the ``voxel_size`` cloud with normals, the
    structure (non-ground) mask and count, and, when first asked for, the ``coarse_voxel_size`` cloud with
    normals, the Scan Context of the yaw search, the coarse cloud's FPFH features and a k-d tree of the structure
    points.
    """

    def __init__(self, points: np.ndarray, config: VerificationConfig, name: str = "points"):
        self.voxels = (config.voxel_size, config.coarse_voxel_size, config.ground_cell, config.ground_height)
        self.fine = _with_normals(_downsample(check_points(points, name), config.voxel_size), config.voxel_size)
        self.xyz = np.asarray(self.fine.points)  # (n, 3)
        self.structure = structure_mask(self.xyz, config.ground_cell, config.ground_height)  # (n,) bool
        self.n_structure = int(self.structure.sum())
        self._coarse_voxel = config.coarse_voxel_size
        self._coarse = None
        self._context: np.ndarray | None = None
        self._fpfh = None
        self._tree = None

    @property
    def coarse(self) -> o3d.geometry.PointCloud:
        """The ``coarse_voxel_size`` cloud with normals, made when first asked for (keynode scans, which only
        refine a registration, never need it)."""
        if self._coarse is None:
            self._coarse = _with_normals(self.fine.voxel_down_sample(self._coarse_voxel), self._coarse_voxel)
        return self._coarse

    def __len__(self) -> int:
        return len(self.xyz)

    def fits(self, config: VerificationConfig) -> bool:
        return self.voxels == (config.voxel_size, config.coarse_voxel_size, config.ground_cell, config.ground_height)

    def context(self, config: VerificationConfig) -> np.ndarray:
        """(rings, sectors) Scan Context of the fine cloud for the yaw search."""
        if self._context is None:
            self._context = scan_context(self.xyz, config.yaw_num_rings, config.yaw_num_sectors, config.yaw_max_range, None)
        return self._context

    def fpfh(self, config: VerificationConfig):
        """open3d FPFH features of the coarse cloud (33 x n_coarse)."""
        if self._fpfh is None:
            radius = 5 * config.coarse_voxel_size
            self._fpfh = reg.compute_fpfh_feature(
                self.coarse, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=config.fpfh_max_nn))
        return self._fpfh

    def structure_tree(self):
        """scipy k-d tree of the structure points (match side of the fitness test)."""
        if self._tree is None:
            self._tree = spatial.cKDTree(self.xyz[self.structure])
        return self._tree


def prepare(points: np.ndarray | PreparedCloud, config: VerificationConfig, name: str = "points") -> PreparedCloud:
    """``points`` (N, 3) made ready for verification; a PreparedCloud made with the same voxel sizes is returned as is."""
    if isinstance(points, PreparedCloud) and points.fits(config):
        return points
    if isinstance(points, PreparedCloud):
        raise ValueError("a PreparedCloud made with other voxel sizes than this verification config")
    return PreparedCloud(points, config, name)


def yaw_hypotheses(query_points: np.ndarray | PreparedCloud, match_points: np.ndarray | PreparedCloud,
                   config: VerificationConfig) -> list[float]:
    """The yaws (rad) of the ``num_yaw_hypotheses`` lowest local minima of the Scan Context shift distance.

    Heights are measured from each cloud's lowest point (no sensor height needed); best first.
    """
    def context(points: np.ndarray | PreparedCloud) -> np.ndarray:
        if isinstance(points, PreparedCloud):
            return points.context(config)
        return scan_context(points, config.yaw_num_rings, config.yaw_num_sectors, config.yaw_max_range, None)

    d = shift_distances(context(query_points), context(match_points))  # (S,)
    is_min = (d <= np.roll(d, 1)) & (d <= np.roll(d, -1))
    minima = np.flatnonzero(is_min)
    minima = minima[np.argsort(d[minima], kind="stable")][: config.num_yaw_hypotheses]
    return [shift_to_yaw(int(s), config.yaw_num_sectors) for s in minima]


def _structure_image(xy: np.ndarray, cell: float, radius: float) -> np.ndarray:
    """(n, n) bird's-eye view of a ``cell``-voxelised cloud: occupied voxels per column minus 1 (the ground)."""
    n = int(np.ceil(2 * radius / cell))
    ij = np.floor((xy + radius) / cell).astype(np.int64)  # (N, 2)
    ij = ij[((ij >= 0) & (ij < n)).all(axis=1)]
    img = np.bincount(ij[:, 0] * n + ij[:, 1], minlength=n * n).reshape(n, n).astype(np.float64)
    return np.maximum(img - 1.0, 0.0)


def bev_translation(query_xy: np.ndarray, match_xy: np.ndarray, cell: float, radius: float,
                    max_shift: float) -> np.ndarray:
    """(2,) shift t with |t| <= max_shift maximising the overlap of ``query_xy + t`` with ``match_xy``.

    Both (N, 2) are xy of voxel centroids (voxel size ``cell``) within ``radius``, the query already
    turned into the match's orientation; the score is the FFT cross-correlation of their structure
    images, so the search is global over shifts (ICP alone gets stuck on long, self-similar roads).
    """
    a = _structure_image(query_xy, cell, radius)
    b = _structure_image(match_xy, cell, radius)
    size = 2 * a.shape[0]  # zero padding: no wrap-around
    corr = np.fft.irfft2(np.fft.rfft2(b, (size, size)) * np.conj(np.fft.rfft2(a, (size, size))), (size, size))
    shifts = np.fft.fftfreq(size, 1.0 / size)  # signed cell shifts of corr's rows / columns
    corr[shifts[:, None] ** 2 + shifts[None, :] ** 2 > (max_shift / cell) ** 2] = -np.inf
    i, j = np.unravel_index(np.argmax(corr), corr.shape)
    return np.array([shifts[i], shifts[j]]) * cell


def _fpfh_ransac(query: PreparedCloud, match: PreparedCloud, config: "VerificationConfig") -> np.ndarray:
    """(4, 4) T_match_query from FPFH feature matching + RANSAC on the coarse clouds."""
    o3d.utility.random.seed(config.fpfh_seed)  # open3d's global generator: reproducible RANSAC
    voxel = config.coarse_voxel_size
    result = reg.registration_ransac_based_on_feature_matching(
        query.coarse, match.coarse, query.fpfh(config), match.fpfh(config), config.fpfh_mutual, 1.5 * voxel,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(config.fpfh_max_iterations, 0.999),
    )
    return np.asarray(result.transformation)


def _icp(query: o3d.geometry.PointCloud, match: o3d.geometry.PointCloud, init: np.ndarray,
         distance: float, iterations: int) -> reg.RegistrationResult:
    """Point-to-plane ICP (Tukey kernel of width ``distance``); fitness and RMSE are at ``distance``."""
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=distance))
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-4, relative_rmse=1e-4, max_iteration=iterations)
    return reg.registration_icp(query, match, distance, init, est, criteria)


def voxel_overlap(a: np.ndarray, b: np.ndarray, voxel: float) -> float:
    """Shared occupied voxels / occupied voxels of the smaller set, for two (N, 3) clouds in one frame."""
    keys = []
    for p in (a, b):
        ijk = np.floor(p / voxel).astype(np.int64) + (1 << 20)  # non-negative for |coordinates| < 2^20 voxels
        keys.append(np.unique((ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]))
    if min(len(k) for k in keys) == 0:
        return 0.0
    return len(np.intersect1d(keys[0], keys[1], assume_unique=True)) / min(len(k) for k in keys)


def structure_mask(points: np.ndarray, cell: float, height: float) -> np.ndarray:
    """(N,) bool: points more than ``height`` above the lowest point of their ``cell`` x ``cell`` column.

    A ground filter that needs no plane model (slopes and kerbs are fine): what it removes is the
    road surface, which every two nearby scans share and which would make any pair "overlap".
    """
    if len(points) == 0:
        return np.zeros(0, bool)
    _, column = np.unique(cell_keys(points[:, :2], cell), return_inverse=True)
    column = column.ravel()
    lowest = np.full(column.max() + 1, np.inf)
    np.minimum.at(lowest, column, points[:, 2])
    return points[:, 2] - lowest[column] > height


def threshold_reason(name: str, value: float, op: str, limit: float, unit: str = "") -> str:
    """``"fitness 0.498 < 0.500"``: a failed threshold with as many decimals (2 to 6) as it takes for the
    value and the limit to read differently."""
    for decimals in range(2, 7):
        a, b = f"{value:.{decimals}f}", f"{limit:.{decimals}f}"
        if a != b:
            break
    return f"{name} {a} {op} {b}{unit}"


@dataclass(frozen=True, eq=False)  # eq=False: compared by identity (arrays have no single truth value)
class Hypothesis:
    """One initial alignment of the query to the match, and where the first coarse ICP stage took it.

    - ``yaw``: rad, the query's heading in the match frame the alignment was built from (for an FPFH + RANSAC
      or a carried-over estimate, the yaw of its rotation).
    - ``init``: (4, 4) T_match_query the ICP started from: yaw + BEV translation, FPFH + RANSAC, or the
      carried-over estimate.
    - ``T``: (4, 4) T_match_query after ``hypothesis_iterations`` of the widest ICP stage on the coarse clouds
      (``init`` itself for a carried-over estimate).
    - ``fitness``: open3d fitness of ``T`` on the coarse clouds at ``coarse_voxel_size`` (1.0 for a carried-over
      estimate); the hypotheses compete on it.
    """

    yaw: float
    init: np.ndarray
    T: np.ndarray
    fitness: float


def _best_and_rival(hypotheses: list[Hypothesis], config: VerificationConfig
                    ) -> tuple[Hypothesis | None, Hypothesis | None]:
    """The hypothesis with the best coarse fitness, and the best one that ended distinctly elsewhere
    (more than ``distinct_m`` or ``distinct_deg`` from it); None where there is none."""
    if not hypotheses:
        return None, None
    ranked = sorted(hypotheses, key=lambda h: -h.fitness)
    best = ranked[0]
    for h in ranked[1:]:
        d_m, d_deg = pose_difference(best.T, h.T)
        if d_m > config.distinct_m or d_deg > config.distinct_deg:
            return best, h
    return best, None


def rejected(reason: str, T: np.ndarray | None = None, yaw_init: float = 0.0, **metrics: float) -> Verification:
    """A rejection with its reason (and the pose reached, where registration got that far)."""
    return Verification(False, reason, np.eye(4) if T is None else T, yaw_init=yaw_init, **metrics)


def _search_hypotheses(prepared_query: PreparedCloud, prepared_match: PreparedCloud, config: VerificationConfig,
                       yaw_guess: float | None) -> list[Hypothesis]:
    """The global search's initial alignments (:class:`Hypothesis`, in the order tried): yaws (the guess,
    Scan Context shifts) with the BEV correlation's translation; FPFH + RANSAC when configured, or ("auto") when
    the yaw hypotheses are ambiguous or fit badly. Each gets a few iterations of the widest ICP stage on the
    coarse clouds."""
    query_coarse, match_coarse = prepared_query.coarse, prepared_match.coarse
    widest = (config.icp_distances[:-1] or config.icp_distances)[0]
    hypotheses: list[Hypothesis] = []

    def try_hypothesis(yaw: float, init: np.ndarray) -> None:
        result = _icp(query_coarse, match_coarse, init, widest, config.hypothesis_iterations)
        T_i = np.asarray(result.transformation)
        fitness = reg.evaluate_registration(query_coarse, match_coarse, config.coarse_voxel_size, T_i).fitness
        hypotheses.append(Hypothesis(yaw=float(yaw), init=init, T=T_i, fitness=fitness))

    if config.initial_alignment in ("scancontext_yaw", "both", "auto"):
        yaws = [] if yaw_guess is None else [float(yaw_guess)]
        if yaw_guess is None or config.initial_alignment == "auto":
            yaws += yaw_hypotheses(prepared_query, prepared_match, config)
        if config.try_opposite_yaw:
            yaws.append(yaws[0] + np.pi)
        xy_query, xy_match = np.asarray(query_coarse.points)[:, :2], np.asarray(match_coarse.points)[:, :2]
        seen: list[float] = []
        for yaw in yaws:
            if any(abs(np.angle(np.exp(1j * (yaw - y)))) < np.radians(1e-3) for y in seen):
                continue  # the same yaw twice (a guess equal to a Scan Context shift)
            seen.append(yaw)
            init = _rz(yaw)
            init[:2, 3] = bev_translation(xy_query @ init[:2, :2].T, xy_match, config.coarse_voxel_size,
                                          config.bev_radius, config.max_translation)
            try_hypothesis(yaw, init)
    used_global = config.initial_alignment in ("fpfh_ransac", "both")
    if not used_global and config.initial_alignment == "auto":
        best, second = _best_and_rival(hypotheses, config)
        used_global = best is None or best.fitness < config.min_fitness or (
            second is not None and second.fitness > (1 - config.min_margin) * best.fitness)
    if used_global:
        T_g = _fpfh_ransac(prepared_query, prepared_match, config)
        try_hypothesis(float(np.arctan2(T_g[1, 0], T_g[0, 0])), T_g)
    return hypotheses


def verify(
    query_points: np.ndarray,
    match_points: np.ndarray,
    config: VerificationConfig | None = None,
    yaw_guess: float | None = None,
    initial: np.ndarray | None = None,
) -> Verification:
    """Register the query cloud to the match cloud and decide whether they show the same place.

    ``yaw_guess`` (rad) is the query's heading in the match frame, e.g. from a Scan Context candidate.
    Raises ValueError on malformed or non-finite points (drop NaN rows first); empty or tiny
    clouds are rejected with a reason. ``T_match_query`` of the result maps query points into the
    match frame (identity when no registration was attempted).

    ``initial`` (4, 4): an estimate of T_match_query carried over from an accepted registration nearby
    (LoopCloser: a committed closure a few metres back, chained with the odometry on both sides). It is then the
    only hypothesis: no yaw search and no global registration, and so no rival alignment for the margin test
    (margin 1); every other test is the same, including the bound on how far ICP may move the estimate.
    """
    config = config or VerificationConfig()
    prepared_query = prepare(query_points, config, "query_points")
    prepared_match = prepare(match_points, config, "match_points")
    nq, nm = len(prepared_query), len(prepared_match)
    if min(nq, nm) < config.min_points:
        return rejected(f"too few points (query {nq}, match {nm} < {config.min_points} after downsampling)")

    # Cheap test first: both clouds need structure above the ground (the ground alone aligns anywhere).
    nsq, nsm = prepared_query.n_structure, prepared_match.n_structure
    if min(nsq, nsm) < config.min_structure_points:
        return rejected(f"too little structure above the ground (query {nsq}, match {nsm} < "
                        f"{config.min_structure_points} points)")

    query, match = prepared_query.fine, prepared_match.fine
    query_coarse, match_coarse = prepared_query.coarse, prepared_match.coarse
    # Initial hypotheses, none from odometry: the carried-over estimate alone, where given (no rival: margin 1),
    # else the global search (_search_hypotheses).
    coarse_stages = config.icp_distances[:-1] or config.icp_distances
    if initial is not None:
        initial = np.asarray(initial, dtype=np.float64)
        if initial.shape != (4, 4) or not np.isfinite(initial).all():
            raise ValueError(f"initial must be a finite 4x4 pose, got shape {initial.shape}")
        hypotheses = [Hypothesis(yaw=float(np.arctan2(initial[1, 0], initial[0, 0])), init=initial, T=initial,
                                 fitness=1.0)]
    else:
        hypotheses = _search_hypotheses(prepared_query, prepared_match, config, yaw_guess)

    best, second = _best_and_rival(hypotheses, config)
    yaw_init, T_init, T, coarse_fitness = best.yaw, best.init, best.T, best.fitness
    margin = 1.0 - (second.fitness / coarse_fitness if second is not None and coarse_fitness > 0 else 0.0)
    for distance in coarse_stages:
        T = np.asarray(_icp(query_coarse, match_coarse, T, distance, config.icp_max_iterations).transformation)
    coarse_fitness = reg.evaluate_registration(query_coarse, match_coarse, config.coarse_voxel_size, T).fitness
    if coarse_fitness < config.min_fitness:  # the coarse fitness (at a wider distance) is the larger one
        return rejected(threshold_reason("fitness", coarse_fitness, "<", config.min_fitness) + " (coarse)", T, yaw_init,
                        fitness=coarse_fitness)
    T = np.asarray(_icp(query, match, T, config.icp_distances[-1], config.icp_max_iterations).transformation)
    return _final_checks(prepared_query, prepared_match, T, T_init, margin, yaw_init, config)


def _final_checks(prepared_query: PreparedCloud, prepared_match: PreparedCloud, T: np.ndarray, T_init: np.ndarray,
                  margin: float, yaw_init: float, config: VerificationConfig) -> Verification:
    """Steps 4-5 of :func:`verify` for a fine ICP result ``T`` that started from the estimate ``T_init``:
    one more iteration (convergence), the structure-point metrics and the acceptance tests."""
    query, match = prepared_query.fine, prepared_match.fine
    if not np.isfinite(T).all():
        return rejected("icp did not converge (non-finite transform)", yaw_init=yaw_init)

    # One more iteration: a converged ICP barely moves; its result also gives fitness and RMSE.
    final = _icp(query, match, T, config.icp_distances[-1], 1)
    step_m, step_deg = pose_difference(T, final.transformation)
    T = np.asarray(final.transformation)
    metrics = {**_structure_metrics(prepared_query, prepared_match, T, config), "margin": margin}
    translation = float(np.linalg.norm(T[:3, 3]))
    refine_m, refine_deg = pose_difference(T_init, T)  # how far ICP moved the coarse estimate
    checks = [
        (step_m <= config.converged_translation and step_deg <= config.converged_rotation_deg,
         f"icp did not converge (last step {step_m:.3f} m, {step_deg:.2f} deg)"),
        (margin >= config.min_margin, "ambiguous: a distinct alignment fits almost as well ("
         + threshold_reason("margin", margin, "<", config.min_margin) + ")"),
        (refine_m <= config.max_refinement_m and refine_deg <= config.max_refinement_deg,
         f"coarse and fine estimates disagree (ICP moved {refine_m:.1f} m, {refine_deg:.1f} deg)"),
        (translation <= config.max_translation, threshold_reason("translation", translation, ">", config.max_translation, " m")),
        (metrics["fitness"] >= config.min_fitness, threshold_reason("fitness", metrics["fitness"], "<", config.min_fitness)),
        (metrics["inlier_rmse"] <= config.max_inlier_rmse,
         threshold_reason("rmse", metrics["inlier_rmse"], ">", config.max_inlier_rmse, " m")),
        (metrics["overlap"] >= config.min_overlap, threshold_reason("overlap", metrics["overlap"], "<", config.min_overlap)),
    ]
    for ok, reason in checks:
        if not ok:
            return rejected(reason, T, yaw_init, **metrics)
    rival = basin_rival(prepared_query, prepared_match, T, metrics["fitness"], config)
    if rival is not None:
        shift, distance, fitness = rival
        return rejected(f"ambiguous along its weakest direction: ICP from {shift:+.1f} m along it ends {distance:.2f} m "
                        f"away with fitness {fitness:.3f} (solution {metrics['fitness']:.3f})", T, yaw_init, **metrics)
    return Verification(True, "accepted", T, yaw_init=yaw_init, **metrics)


def _structure_metrics(prepared_query: PreparedCloud, prepared_match: PreparedCloud, T: np.ndarray,
                       config: VerificationConfig) -> dict[str, float]:
    """Fitness, inlier RMSE and voxel overlap of the query under ``T``, measured on structure (non-ground) points
    only: the road surface alone lines up for any two places and would pass any threshold."""
    aligned = prepared_query.xyz @ T[:3, :3].T + T[:3, 3]  # (n, 3) downsampled query in the match frame
    sq = aligned[prepared_query.structure]
    sm = prepared_match.xyz[prepared_match.structure]
    near, _ = prepared_match.structure_tree().query(sq, distance_upper_bound=config.icp_distances[-1])
    inliers = np.isfinite(near)
    return {
        "fitness": float(inliers.mean()) if len(inliers) else 0.0,
        "inlier_rmse": float(np.sqrt(np.mean(near[inliers] ** 2))) if inliers.any() else float("inf"),
        "overlap": voxel_overlap(sq, sm, config.overlap_voxel_size),
    }


def weakest_direction(query_points: np.ndarray | PreparedCloud, match_points: np.ndarray | PreparedCloud,
                      T_match_query: np.ndarray, config: VerificationConfig | None = None) -> np.ndarray:
    """(3,) unit vector in the query frame along which the registration ``T_match_query`` is least constrained:
    the largest axis of the translation block of the inverse of its point-to-plane information
    (:func:`information_from_icp`; rotation marginalised, so a translation that a rotation can absorb counts as weak)."""
    info = information_from_icp(query_points, match_points, T_match_query, config)
    w, V = np.linalg.eigh(np.linalg.inv(info)[3:, 3:])
    return V[:, -1]


def basin_rival(query_points: np.ndarray | PreparedCloud, match_points: np.ndarray | PreparedCloud,
                T_match_query: np.ndarray, fitness: float, config: VerificationConfig | None = None
                ) -> tuple[float, float, float] | None:
    """A rival minimum of the registration along its weakest direction, or None.

    ICP (the last two ``icp_distances`` stages, fine clouds) from ``T_match_query`` shifted by +-``basin_shift_m``
    along :func:`weakest_direction` (in the query frame: ``T @ [I | s v]``). A start that ends more than
    ``basin_distinct_m`` from the solution with a structure fitness at least ``(1 - min_margin) * fitness`` is a rival:
    returns (shift, its distance from the solution, its fitness). A start that ends near the solution, or somewhere
    that fits clearly worse, is none.
    """
    config = config or VerificationConfig()
    if config.basin_shift_m <= 0:
        return None
    prepared_query = prepare(query_points, config, "query_points")
    prepared_match = prepare(match_points, config, "match_points")
    T = np.asarray(T_match_query, dtype=np.float64)
    v = weakest_direction(prepared_query, prepared_match, T, config)
    for shift in (-config.basin_shift_m, config.basin_shift_m):
        T_i = T.copy()
        T_i[:3, 3] += T[:3, :3] @ (shift * v)
        for distance in config.icp_distances[-2:]:
            T_i = np.asarray(_icp(prepared_query.fine, prepared_match.fine, T_i, distance,
                                  config.icp_max_iterations).transformation)
        if not np.isfinite(T_i).all():
            continue
        distance_m = pose_difference(T, T_i)[0]
        if distance_m <= config.basin_distinct_m:
            continue
        rival_fitness = _structure_metrics(prepared_query, prepared_match, T_i, config)["fitness"]
        if rival_fitness >= (1 - config.min_margin) * fitness:
            return shift, distance_m, rival_fitness
    return None


def refine_on_scans(query_scan: np.ndarray | PreparedCloud, match_scan: np.ndarray | PreparedCloud, T_submaps: np.ndarray,
                    config: VerificationConfig | None = None, margin: float = 1.0, yaw_init: float = 0.0) -> Verification:
    """Re-register the two keynodes' own scans ((N, 3) each, sensor frames) from a submap registration.

    A keynode submap is composed with the short-range odometry around the keynode; where that odometry
    is off by a few degrees (jittery handheld motion) the submap is warped, and two warped submaps
    register with a high fitness to a relative pose several degrees wrong, which agrees with the
    (equally wrong) odometry, so neither PCM nor the acceptance tests can see it. The bare scans are
    undistorted by construction: fine ICP between them, started from ``T_submaps`` (the submaps'
    wide view gives the coarse alignment), gives the closure's pose, and must pass the same tests as
    :func:`verify` (convergence, moved at most ``max_refinement_m`` / ``_deg`` from ``T_submaps``,
    fitness, RMSE, overlap on structure points).
    """
    config = config or VerificationConfig()
    prepared_query, prepared_match = prepare(query_scan, config, "query_scan"), prepare(match_scan, config, "match_scan")
    query, match = prepared_query.fine, prepared_match.fine
    nq, nm = len(prepared_query), len(prepared_match)
    if min(nq, nm) < config.min_points:
        return rejected(f"too few points in the keynode scans (query {nq}, match {nm} < {config.min_points})",
                        np.asarray(T_submaps), yaw_init)
    T = np.asarray(T_submaps, dtype=np.float64)
    for distance in config.icp_distances[-2:]:
        T = np.asarray(_icp(query, match, T, distance, config.icp_max_iterations).transformation)
    return _final_checks(prepared_query, prepared_match, T, np.asarray(T_submaps, dtype=np.float64), margin, yaw_init,
                         config)

def information_from_icp(
    query_points: np.ndarray | PreparedCloud,
    match_points: np.ndarray | PreparedCloud,
    T_match_query: np.ndarray,
    config: VerificationConfig | None = None,
) -> np.ndarray:
    """6x6 information of T_match_query in GTSAM's Pose3 tangent order [rx ry rz tx ty tz].

    The point-to-plane Gauss-Newton Hessian at the solution, for GTSAM's right perturbation
    ``T_match_query * Exp(xi)`` (xi in the query frame): per inlier query point q with match
    normal n (rotated into the query frame, n_q = R^T n) the residual Jacobian is
    J = [q x n_q, n_q]. The mean of J^T J over the inliers keeps the geometry (a corridor
    constrains little along its axis; far points constrain rotation more) but not the point count,
    which would make ICP absurdly confident; it is scaled by 3 / sigma_translation^2, so a scene
    constraining x, y, z equally gets a translation sigma of ``sigma_translation``, and by the
    fitness. A floor of 1e-6 on the eigenvalues (sigma <= 1000 m / rad) keeps it positive definite.

    (open3d's ``get_information_matrix_from_point_clouds`` uses the same [rx ry rz tx ty tz] order
    but is point-to-point, about the match-frame (left) perturbation, and sums over points.)
    """
    config = config or VerificationConfig()
    query = prepare(query_points, config, "query_points").fine
    match = prepare(match_points, config, "match_points").fine
    T = np.asarray(T_match_query, dtype=np.float64)
    result = reg.evaluate_registration(query, match, config.icp_distances[-1], T)
    corr = np.asarray(result.correspondence_set)  # (K, 2) query index, match index
    info = np.eye(6) * 1e-6
    if len(corr) == 0:
        return info
    q = np.asarray(query.points)[corr[:, 0]]  # (K, 3) query frame
    n_q = np.asarray(match.normals)[corr[:, 1]] @ T[:3, :3]  # (K, 3) match normals in the query frame
    J = np.hstack([np.cross(q, n_q), n_q])  # (K, 6) d residual / d [omega, v]
    H = J.T @ J / len(J) * (3.0 / config.sigma_translation**2) * result.fitness
    w, V = np.linalg.eigh(H)
    info = (V * np.maximum(w, 1e-6)) @ V.T
    return (info + info.T) / 2
