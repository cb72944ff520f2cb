"""Assessment of a finished run against a reference: drift per trajectory, loop decisions judged by the
reference poses, loop statistics per back end (the content of ``metrics.json``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pgat_slam.metrics import detection_stats, pose_difference, trajectory_metrics
from pgat_slam.types import LoopClosure, LoopDecision, ReferenceCheck, ScanEvent


@dataclass
class BackEndRun:
    """One loop-closing back end's part of a finished run."""

    name: str
    decisions: list[LoopDecision]  # every verified candidate, as the loop closer decided it
    accepted: list[LoopClosure]  # accepted by verification and consistency, handed to the graph
    kept: list[LoopClosure]  # in the graph after its GNC pass
    rejected_by_gnc: list[LoopClosure]  # accepted, then dropped by GNC


@dataclass
class RunResult:
    """A finished run as the assessment reads it: what the odometry pass left behind, the reference, and each
    loop-closing back end's decisions and closures (``pipelines.slam.SlamPipeline.result`` makes one)."""

    sequence: str
    odom_poses: np.ndarray  # (N, 4, 4) odometry pose per scan
    keynode_scans: list[int]  # per keynode: the scan it was taken at
    gt_poses: np.ndarray | None = None  # (N, 4, 4) reference pose per scan, NaN rows where it has none
    reference: dict | None = None  # where the reference came from and how it was aligned (``Sequence.reference``)
    events: list[ScanEvent] = field(default_factory=list)
    odometry_health: dict = field(default_factory=dict)  # ``OdometryHealth.as_dict()``
    odometry_process: str = ""  # "child" or "same"
    interrupted: bool = False
    stop_signal: str | None = None
    true_closure_radius: float = 5.0  # m; keynodes this close count as the same place (output.true_closure_radius)
    min_gap_m: float = 0.0  # m; travel between keynodes below which a revisit is not counted (detector.exclude_recent_m)
    backends: list[BackEndRun] = field(default_factory=list)

    @property
    def scans(self) -> int:
        return len(self.odom_poses)


def trajectory_rows(gt, trajectories: dict[str, np.ndarray]) -> dict[str, dict]:
    if gt is None:
        return {}
    valid = np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)
    if valid.sum() < 3:
        return {}
    return {name: trajectory_metrics(gt[valid], est[valid]) for name, est in trajectories.items()}


POSE_CONSISTENT_M, POSE_CONSISTENT_DEG = 1.0, 3.0


def check_decision(decision: LoopDecision, keynode_gt: np.ndarray) -> ReferenceCheck:
    """The reference's view of one decision: keynode distance and the error of the measured pose.

    ``pose_consistent``: the registration's relative pose agrees with the reference (within 1 m and
    3 deg), which is what matters to the pose graph; a kept closure without it counts as *false*.
    ``distance_m`` feeds the place-recognition view (keynodes within ``true_closure_radius``: near).
    """
    T_gt = np.linalg.inv(keynode_gt[decision.match_id]) @ keynode_gt[decision.query_id]
    err_m, err_deg = pose_difference(T_gt, np.asarray(decision.T_match_query))
    return ReferenceCheck(float(np.linalg.norm(T_gt[:3, 3])), err_m, err_deg,
                          err_m <= POSE_CONSISTENT_M and err_deg <= POSE_CONSISTENT_DEG)


def annotate_decisions(decisions: list[LoopDecision], keynode_gt: np.ndarray | None) -> list[LoopDecision]:
    """Copies of ``decisions`` with the reference's view (``keynode_gt``: (K, 4, 4) reference poses of the
    keynodes by id, NaN rows where the reference has none); the decisions themselves are left as the loop
    closer wrote them. A decision with a keynode lacking a reference pose stays unjudged (reference None)."""
    if keynode_gt is None:
        return list(decisions)
    valid = _valid_rows(keynode_gt)
    return [replace(d, reference=check_decision(d, keynode_gt)) if valid[d.query_id] and valid[d.match_id] else d
            for d in decisions]


def _valid_rows(poses: np.ndarray) -> np.ndarray:
    """(K,) bool: rows of a (K, 4, 4) pose array that are finite."""
    return np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)


def keynode_reference(run: RunResult) -> np.ndarray | None:
    """(K, 4, 4) reference poses of a run's keynodes (NaN rows where the reference has none), or None
    when fewer than two keynodes have one."""
    if run.gt_poses is None:
        return None
    gt = np.asarray(run.gt_poses)[run.keynode_scans]
    return gt if len(gt) and _valid_rows(gt).sum() >= 2 else None


def assessed_decisions(run: RunResult) -> dict[str, list[LoopDecision]]:
    """Every loop-closing back end's decisions, annotated with the reference's view when there is one."""
    keynode_gt = keynode_reference(run)
    return {b.name: annotate_decisions(b.decisions, keynode_gt) for b in run.backends}


def judge_loops(kept: list[tuple[int, int]], verified: list[tuple[int, int]], decisions: list[LoopDecision],
                keynode_gt: np.ndarray, radius: float, min_gap_m: float) -> dict:
    """The reference's verdict on one back end's closures (keynode id pairs, query first).

    ``decisions``: the back end's decisions as :func:`annotate_decisions` returns them; ``keynode_gt``:
    (K, 4, 4) reference pose per keynode, NaN rows where the reference has none. A closure is judged only
    when both its keynodes have a reference pose; the others are counted as ``unjudged``. false = a kept
    closure whose measured relative pose disagrees with the reference (what harms the graph); near / far =
    the place-recognition view (keynodes within ``radius`` or not).
    """
    valid = _valid_rows(keynode_gt)
    judged = [(q, m) for q, m in kept if valid[q] and valid[m]]
    remap = np.full(len(keynode_gt), -1)
    remap[valid] = np.arange(int(valid.sum()))  # keynode id -> index among the keynodes with a reference
    stats = detection_stats([(int(remap[q]), int(remap[m])) for q, m in judged], keynode_gt[valid][:, :3, 3],
                            radius=radius, min_gap_m=min_gap_m)
    consistent = {(d.query_id, d.match_id): d.reference.pose_consistent for d in decisions if d.reference is not None}
    return {"true": sum(consistent.get(k, False) for k in judged),
            "false": sum(not consistent.get(k, False) for k in judged),
            "unjudged": len(kept) - len(judged),
            "near": stats["true"], "far": stats["false"], "revisits": stats["revisits"], "recall": stats["recall"],
            "false_before_gnc": sum(not consistent[k] for k in verified if k in consistent)}


def evaluate(run: RunResult, trajectories: dict[str, np.ndarray],
             decisions: dict[str, list[LoopDecision]] | None = None) -> dict:
    """metrics.json's content: drift per trajectory and loop statistics per back end.

    ``trajectories``: name -> (N, 4, 4) scan poses; ``decisions``: ``assessed_decisions(run)``, computed here when
    not given.
    """
    n = run.scans
    gt = run.gt_poses
    result = {"sequence": run.sequence, "scans": n, "keynodes": len(run.keynode_scans),
              "complete": not run.interrupted, "events": [e.as_dict() for e in run.events],
              "odometry_health": run.odometry_health, "odometry_process": run.odometry_process,
              "trajectories": trajectory_rows(gt, trajectories), "loops": {}}
    if run.interrupted:
        result["interrupted_by"] = run.stop_signal
    if run.reference is not None and gt is not None:
        result["reference"] = {**run.reference, "scans_with_reference": int(_valid_rows(gt).sum()), "scans": n}
    keynode_gt = keynode_reference(run)
    decisions = assessed_decisions(run) if decisions is None else decisions
    odom_xyz = np.asarray(run.odom_poses).reshape(-1, 4, 4)[:, :3, 3]
    for b in run.backends:
        kept = [(c.query_id, c.match_id) for c in b.kept]
        moved = (np.linalg.norm(trajectories[b.name][:, :3, 3] - odom_xyz, axis=1)
                 if b.name in trajectories and len(odom_xyz) else np.zeros(1))
        row = {"candidates_verified": len(b.decisions),
               "accepted_by_verification": len(b.accepted),
               "rejected_by_gnc": len(b.rejected_by_gnc),
               "kept": len(kept),
               # how far the closures moved any scan from its odometry pose (< 1 cm: they changed nothing)
               "max_correction_m": float(np.max(moved))}
        if keynode_gt is not None:
            row.update(judge_loops(kept, [(c.query_id, c.match_id) for c in b.accepted], decisions[b.name],
                                   keynode_gt, run.true_closure_radius, run.min_gap_m))
        result["loops"][b.name] = row
    return result
