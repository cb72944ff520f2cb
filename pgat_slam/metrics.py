"""Trajectory error and loop-closure truth.

Trajectory error (``trajectory_metrics``):
- ATE / ARE: kiss-icp's ``absolute_trajectory_error`` (SE(3) Umeyama alignment of the positions, no scale;
  RMSE of the position error in m, rotation error in rad, reported here in deg).
- KITTI relative error: kiss-icp's ``sequence_error`` (translation % and rotation deg/m averaged over
  100-800 m segments). It returns NaN when the trajectory is not longer than 100 m; reported here as None.
- Short-segment RPE (our own, for sequences too short for the KITTI numbers): for every pose i, the pose j
  whose reference path distance from i is closest to ``delta_m`` (skipped when off by more than
  ``rel_tol * delta_m``), error E = inv(inv(Q_i) Q_j) inv(P_i) P_j with Q the reference and P the estimate;
  RMSE of |t(E)| in m and of angle(R(E)) in deg. This is evo's ``RPE(delta_unit=meters, all_pairs=True,
  pairs_from_reference=True, rel_delta_tol=rel_tol)``; tests/test_metrics.py checks the agreement.

Loop-closure truth uses reference positions: a closure is true when the two places are within ``radius``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from kiss_icp.metrics import absolute_trajectory_error, sequence_error
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree


class MetricsConfig(BaseModel):
    """Evaluation against a reference trajectory."""

    model_config = ConfigDict(extra="forbid")

    rpe_delta_m: float = Field(10.0, gt=0, description="m of reference travel per short-segment RPE pair")
    rpe_rel_tol: float = Field(
        0.1, gt=0, description="accepted |path distance - delta| as a fraction of delta"
    )
    loop_radius_m: float = Field(
        5.0, gt=0, description="a closure / revisit is true within this distance (m)"
    )
    revisit_min_gap_m: float = Field(
        30.0,
        ge=0,
        description="m of travel between a keynode and an older one before a return counts as a revisit",
    )
    revisit_min_gap_nodes: int = Field(
        1, ge=1, description="keynodes between a keynode and an older one before a return counts as a revisit"
    )


_CFG = MetricsConfig()
KITTI_MIN_LENGTH_M = 100.0  # sequence_error has no segment shorter than this


def _as_poses(name: str, poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name} poses must have shape (N, 4, 4), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError(f"{name} poses contain NaN or inf")
    return poses


def _as_positions(name: str, x: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses or (N, 3) positions -> (N, 3) positions."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 3 and x.shape[1:] == (4, 4):
        return x[:, :3, 3]
    if x.ndim == 2 and x.shape[1] == 3:
        return x
    raise ValueError(f"{name} must be (N, 4, 4) poses or (N, 3) positions, got shape {x.shape}")


def _check_pair(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, est = _as_poses("ground-truth", gt), _as_poses("estimated", est)
    if len(gt) != len(est):
        raise ValueError(f"ground truth has {len(gt)} poses but the estimate has {len(est)}")
    if len(gt) < 3:
        raise ValueError(f"trajectory error needs at least 3 poses, got {len(gt)}")
    return gt, est


def path_distances(positions: np.ndarray) -> np.ndarray:
    """(N, 3) positions -> (N,) distance travelled from the first one, m."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) rotation angle in rad."""
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of inv(T_a) @ T_b for two (4, 4) poses."""
    E = np.linalg.inv(T_a) @ np.asarray(T_b)
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(_rotation_angle(E[:3, :3])))


def relative_pose_error(
    gt: np.ndarray, est: np.ndarray, delta_m: float = _CFG.rpe_delta_m, rel_tol: float = _CFG.rpe_rel_tol
) -> tuple[float, float, int]:
    """Short-segment RPE over ``delta_m`` of reference travel -> (trans RMSE m, rot RMSE deg, pairs).

    Returns (nan, nan, 0) when no pair spans ``delta_m`` within the tolerance (trajectory too short).
    """
    gt, est = _check_pair(gt, est)
    dist = path_distances(gt[:, :3, 3])
    n = len(gt)
    i = np.arange(n - 1)
    target = dist[i] + delta_m
    hi = np.searchsorted(dist, target).clip(0, n - 1)  # first j with dist[j] >= target
    lo = np.maximum(np.searchsorted(dist, dist[hi - 1]), i + 1)  # first j with the last dist below target
    j = np.where(np.abs(dist[lo] - target) <= np.abs(dist[hi] - target), lo, hi)
    keep = np.abs(dist[j] - target) <= rel_tol * delta_m
    i, j = i[keep], j[keep]
    if i.size == 0:
        return float("nan"), float("nan"), 0
    inv = np.linalg.inv
    E = inv(inv(gt[i]) @ gt[j]) @ (inv(est[i]) @ est[j])  # (P, 4, 4)
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(_rotation_angle(E[:, :3, :3]))
    return float(np.sqrt(np.mean(trans**2))), float(np.sqrt(np.mean(rot**2))), int(i.size)


def trajectory_metrics(
    gt: np.ndarray,
    est: np.ndarray,
    rpe_delta_m: float = _CFG.rpe_delta_m,
    rpe_rel_tol: float = _CFG.rpe_rel_tol,
) -> dict[str, float | int | None]:
    """Errors of ``est`` against ``gt`` (both (N, 4, 4), same N, pose k of each for the same scan).

    Keys: n_poses, length_m (reference path), ate_m, are_deg, rpe_trans_pct, rpe_rot_deg_per_m (KITTI,
    None when length_m <= 100), rpe_delta_m, rpe_trans_m, rpe_rot_deg, rpe_pairs (short-segment RPE, None
    when no pair spans rpe_delta_m).
    """
    gt, est = _check_pair(gt, est)
    length = float(path_distances(gt[:, :3, 3])[-1])
    are_rad, ate_m = absolute_trajectory_error(gt, est)
    kitti_t, kitti_r = sequence_error(gt, est) if length > KITTI_MIN_LENGTH_M else (np.nan, np.nan)
    rpe_t, rpe_r, pairs = relative_pose_error(gt, est, rpe_delta_m, rpe_rel_tol)

    def finite(v: float) -> float | None:
        return float(v) if np.isfinite(v) else None

    return {
        "n_poses": len(gt),
        "length_m": length,
        "ate_m": float(ate_m),
        "are_deg": float(np.degrees(are_rad)),
        "rpe_trans_pct": finite(kitti_t),
        "rpe_rot_deg_per_m": finite(kitti_r),
        "rpe_delta_m": float(rpe_delta_m),
        "rpe_trans_m": finite(rpe_t),
        "rpe_rot_deg": finite(rpe_r),
        "rpe_pairs": pairs,
    }


# ----------------------------------------------------------------------------------------------------------
# Loop-closure truth


def reference_revisits(
    gt_keynode_positions: np.ndarray,
    radius: float = _CFG.loop_radius_m,
    min_gap_m: float = _CFG.revisit_min_gap_m,
    min_gap_nodes: int = _CFG.revisit_min_gap_nodes,
) -> set[int]:
    """Keynodes (indices into the array) within ``radius`` of an older keynode that is at least
    ``min_gap_nodes`` keynodes and ``min_gap_m`` m of reference travel back: the closures a detector
    could find. Set the gaps to the detector's exclusion window so recall is fair.
    """
    pos = _as_positions("gt_keynode_positions", gt_keynode_positions)
    pairs = cKDTree(pos).query_pairs(radius, output_type="ndarray")  # (P, 2), older index first
    dist = path_distances(pos)
    old, new = pairs[:, 0], pairs[:, 1]
    far_enough = (new - old >= min_gap_nodes) & (dist[new] - dist[old] >= min_gap_m)
    return set(new[far_enough].tolist())


def detection_stats(
    accepted_pairs: Iterable[tuple[int, int]],
    gt_positions: np.ndarray,
    radius: float = _CFG.loop_radius_m,
    min_gap_m: float = _CFG.revisit_min_gap_m,
    min_gap_nodes: int = _CFG.revisit_min_gap_nodes,
) -> dict[str, float | int | None]:
    """Score accepted closures (keynode index pairs) against reference keynode positions (K, 3).

    true/false: accepted pairs within / beyond ``radius``. recall: fraction of ``reference_revisits``
    keynodes that are the newer end of at least one true accepted pair (None when there are no revisits).
    precision: true / accepted (None when nothing was accepted).
    """
    pos = _as_positions("gt_positions", gt_positions)
    pairs = [(int(a), int(b)) for a, b in accepted_pairs]
    for a, b in pairs:
        if not (0 <= a < len(pos) and 0 <= b < len(pos)):
            raise ValueError(f"accepted pair ({a}, {b}) refers to a keynode outside the {len(pos)} positions")
    true_pairs = [(a, b) for a, b in pairs if np.linalg.norm(pos[a] - pos[b]) <= radius]
    revisits = reference_revisits(pos, radius, min_gap_m, min_gap_nodes)
    found = {max(a, b) for a, b in true_pairs} & revisits
    return {
        "accepted": len(pairs),
        "true": len(true_pairs),
        "false": len(pairs) - len(true_pairs),
        "precision": len(true_pairs) / len(pairs) if pairs else None,
        "revisits": len(revisits),
        "recall": len(found) / len(revisits) if revisits else None,
    }
