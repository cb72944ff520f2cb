"""The GTSAM pose graph: keynodes, odometry and loop between-factors, iSAM2 updates, a GNC pass.

Noise models (GTSAM's Pose3 tangent order is [rx ry rz tx ty tz]):
- prior on the first keynode: sigmas 1e-6 (it anchors the gauge);
- odometry between consecutive keynodes: Gaussian with sigmas that grow with the distance d travelled
  between them, sigma_rot = max(rot_floor, rot_per_m * d), sigma_trans = max(trans_floor, trans_per_m * d);
  the defaults (0.05 deg/m, 1 % of distance) match the drift rate KISS-ICP shows on driving data;
- loop closures: Gaussian sigmas from the configuration, wrapped in a robust M-estimator (Huber by
  default: convex, so a true closure after a long drift is not trapped, but its pull is bounded), or the
  registration's information matrix when ``loop_information="icp"``.
The optional GNC pass (``finalize``) re-solves the whole graph with GTSAM's GncLMOptimizer (TLS or
Geman-McClure), odometry and prior factors as known inliers; loop factors whose weight drops to zero are
reported as rejected after the fact.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pgat_slam.lazy import LazyModule
from pgat_slam.types import LoopClosure

gtsam = LazyModule("gtsam")  # imported when a graph or factor is first built


class GraphConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    odom_rot_sigma_per_m: float = Field(0.05 * np.pi / 180, gt=0, description="rad of rotation noise per metre travelled")
    odom_trans_sigma_per_m: float = Field(0.01, gt=0, description="metres of translation noise per metre travelled")
    odom_rot_sigma_floor: float = Field(1e-3, gt=0, description="rad, lower bound of the odometry rotation sigma")
    odom_trans_sigma_floor: float = Field(0.02, gt=0, description="m, lower bound of the odometry translation sigma")
    loop_rot_sigma: float = Field(0.02, gt=0, description="rad, loop-closure rotation sigma")
    loop_trans_sigma: float = Field(0.2, gt=0, description="m, loop-closure translation sigma")
    loop_information: Literal["fixed", "icp"] = Field("fixed", description="loop noise: fixed sigmas, or the registration's information matrix")
    robust_kernel: Literal["huber", "cauchy", "none"] = Field("huber", description="M-estimator on loop factors in iSAM2")
    robust_kernel_k: float = Field(1.345, gt=0, description="kernel width in whitened units")
    relinearize_threshold: float = Field(0.01, gt=0, description="iSAM2 relinearisation threshold")
    isam2_extra_iterations: int = Field(2, ge=0, description="extra iSAM2 update() calls after each loop closure")
    gnc: bool = Field(True, description="run a GNC pass over the full graph at the end and drop closures it rejects")
    gnc_loss: Literal["tls", "gm"] = Field("tls", description="GNC loss: truncated least squares or Geman-McClure")
    gnc_inlier_probability: float = Field(0.99, gt=0, lt=1, description="chi-square probability that sets the GNC inlier threshold")


def X(i: int) -> int:
    """The GTSAM key of keynode ``i``."""
    return gtsam.symbol("x", i)


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def odometry_noise(cfg: GraphConfig, distance: float) -> gtsam.noiseModel.Base:
    rot = max(cfg.odom_rot_sigma_floor, cfg.odom_rot_sigma_per_m * distance)
    trans = max(cfg.odom_trans_sigma_floor, cfg.odom_trans_sigma_per_m * distance)
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3))


def loop_noise(cfg: GraphConfig, closure: LoopClosure, robust: bool = True) -> gtsam.noiseModel.Base:
    if cfg.loop_information == "icp":
        base = gtsam.noiseModel.Gaussian.Information(np.asarray(closure.information, dtype=np.float64))
    else:
        base = gtsam.noiseModel.Diagonal.Sigmas(np.array([cfg.loop_rot_sigma] * 3 + [cfg.loop_trans_sigma] * 3))
    if not robust or cfg.robust_kernel == "none":
        return base
    kernel = {
        "huber": gtsam.noiseModel.mEstimator.Huber,
        "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    }[cfg.robust_kernel].Create(cfg.robust_kernel_k)
    return gtsam.noiseModel.Robust.Create(kernel, base)


def loop_factor(cfg: GraphConfig, closure: LoopClosure, robust: bool = True, key=X) -> gtsam.BetweenFactorPose3:
    """BetweenFactorPose3 from the match keynode to the query keynode (measurement T_match_query)."""
    return gtsam.BetweenFactorPose3(
        key(closure.match_id), key(closure.query_id), _pose3(closure.T_match_query), loop_noise(cfg, closure, robust)
    )


@dataclass
class PoseGraph:
    """Keynode pose graph optimised incrementally with iSAM2."""

    config: GraphConfig = field(default_factory=GraphConfig)

    def __post_init__(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        # The estimate of every keynode is computed when asked for (poses(), finalize): converting all of them
        # after each keynode costs O(keynodes) per keynode; a single pose is read from iSAM2 directly.
        self._estimate = gtsam.Values()
        self._stale = False  # iSAM2 moved on since _estimate was computed
        self._ids: list[int] = []  # keynode ids in insertion order
        self._odom_pose: dict[int, np.ndarray] = {}  # keynode id -> the odometry pose it was added at
        self._odometry: list[tuple[int, int, np.ndarray, float]] = []  # (id_a, id_b, T_a_b, distance)
        self._loops: list[LoopClosure] = []
        self.rejected_by_gnc: list[LoopClosure] = []

    # -- building -------------------------------------------------------------------------------------
    def add_keynode(self, keynode_id: int, pose: np.ndarray, distance: float | None = None) -> None:
        """Add a keynode at its odometry pose; it is chained to the previous keynode by an odometry factor."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if not self._ids:
            graph.add(gtsam.PriorFactorPose3(X(keynode_id), _pose3(pose), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
            values.insert(X(keynode_id), _pose3(pose))
        else:
            prev = self._ids[-1]
            T_prev_cur = np.linalg.inv(self._odom_pose[prev]) @ pose
            d = float(np.linalg.norm(T_prev_cur[:3, 3])) if distance is None else float(distance)
            graph.add(gtsam.BetweenFactorPose3(X(prev), X(keynode_id), _pose3(T_prev_cur), odometry_noise(self.config, d)))
            # initial guess: the current estimate of the previous keynode composed with the odometry step
            values.insert(X(keynode_id), self._pose3(prev).compose(_pose3(T_prev_cur)))
            self._odometry.append((prev, keynode_id, T_prev_cur, d))
        self._odom_pose[keynode_id] = np.asarray(pose, dtype=np.float64).copy()
        self._ids.append(keynode_id)
        self._isam.update(graph, values)
        self._stale = True

    def add_loop_closures(self, closures: list[LoopClosure]) -> None:
        """Add verified closures as robust between-factors and re-optimise."""
        if not closures:
            return
        graph = gtsam.NonlinearFactorGraph()
        for c in closures:
            graph.add(loop_factor(self.config, c))
            self._loops.append(c)
        self._isam.update(graph, gtsam.Values())
        for _ in range(self.config.isam2_extra_iterations):
            self._isam.update()
        self._stale = True

    # -- reading --------------------------------------------------------------------------------------
    @property
    def keynode_ids(self) -> list[int]:
        return list(self._ids)

    @property
    def loop_closures(self) -> list[LoopClosure]:
        return [c for c in self._loops if c not in self.rejected_by_gnc]

    def _pose3(self, keynode_id: int) -> gtsam.Pose3:
        """The current estimate of one keynode: iSAM2's linearisation point retracted by its delta, the same
        value ``calculateEstimate()`` gives it, without converting the others."""
        if self._stale:
            return self._isam.calculateEstimatePose3(X(keynode_id))
        return self._estimate.atPose3(X(keynode_id))

    def _current(self) -> gtsam.Values:
        """Every keynode's current estimate."""
        if self._stale:
            self._estimate, self._stale = self._isam.calculateEstimate(), False
        return self._estimate

    def pose(self, keynode_id: int) -> np.ndarray:
        return self._pose3(keynode_id).matrix()

    def poses(self) -> dict[int, np.ndarray]:
        estimate = self._current()
        return {i: estimate.atPose3(X(i)).matrix() for i in self._ids}

    # -- final pass -----------------------------------------------------------------------------------
    def full_graph(self, robust: bool = True) -> tuple[gtsam.NonlinearFactorGraph, int]:
        """The whole graph as a batch problem; returns it and the number of non-loop factors (listed first)."""
        graph = gtsam.NonlinearFactorGraph()
        first = self._ids[0]
        graph.add(gtsam.PriorFactorPose3(X(first), _pose3(self._odom_pose[first]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        for a, b, T, d in self._odometry:
            graph.add(gtsam.BetweenFactorPose3(X(a), X(b), _pose3(T), odometry_noise(self.config, d)))
        n_fixed = graph.size()
        for c in self._loops:
            graph.add(loop_factor(self.config, c, robust=robust))
        return graph, n_fixed

    def finalize(self) -> list[LoopClosure]:
        """Run the GNC pass (if configured and there are loops); returns the closures it rejected."""
        if not self.config.gnc or not self._loops:
            return []
        graph, n_fixed = self.full_graph(robust=False)
        params = gtsam.GncLMParams()
        params.setLossType(gtsam.GncLossType.TLS if self.config.gnc_loss == "tls" else gtsam.GncLossType.GM)
        params.setKnownInliers(list(range(n_fixed)))
        optimizer = gtsam.GncLMOptimizer(graph, self._current(), params)
        optimizer.setInlierCostThresholdsAtProbability(self.config.gnc_inlier_probability)
        result = optimizer.optimize()
        weights = np.asarray(optimizer.getWeights())[n_fixed:]
        self.rejected_by_gnc = [c for c, w in zip(self._loops, weights) if w < 0.5]
        # Re-solve with the survivors only, robust as in the live graph, so the result is a plain optimum.
        self._loops = [c for c, w in zip(self._loops, weights) if w >= 0.5] + self.rejected_by_gnc
        graph, _ = self.full_graph(robust=True)
        graph_kept = gtsam.NonlinearFactorGraph()
        for k in range(graph.size() - len(self.rejected_by_gnc)):
            graph_kept.add(graph.at(k))
        self._estimate, self._stale = gtsam.LevenbergMarquardtOptimizer(graph_kept, result).optimize(), False
        return list(self.rejected_by_gnc)
