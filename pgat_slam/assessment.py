"""Assessment of a finished run against a reference: drift per trajectory, loop decisions judged by the
reference poses, loop statistics per back end (the content of ``metrics.json``).
"""

from __future__ import annotations

import numpy as np

from pgat_slam.metrics import detection_stats, pose_difference, trajectory_metrics


def trajectory_rows(gt, trajectories: dict[str, np.ndarray]) -> dict[str, dict]:
    if gt is None:
        return {}
    valid = np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)
    if valid.sum() < 3:
        return {}
    return {name: trajectory_metrics(gt[valid], est[valid]) for name, est in trajectories.items()}


POSE_CONSISTENT_M, POSE_CONSISTENT_DEG = 1.0, 3.0


def annotate_decisions(decisions: list[dict], keynode_gt: np.ndarray) -> None:
    """Add the reference's view to every candidate: keynode distance and the error of the measured pose.

    ``gt_pose_consistent``: the registration's relative pose agrees with the reference (within 1 m and
    3 deg), which is what matters to the pose graph; a kept closure without it counts as *false*.
    ``gt_distance_m`` feeds the place-recognition view (keynodes within ``true_closure_radius``: near).
    """
    for d in decisions:
        T_gt = np.linalg.inv(keynode_gt[d["match_id"]]) @ keynode_gt[d["query_id"]]
        err_m, err_deg = pose_difference(T_gt, np.asarray(d["T_match_query"]))
        d["gt_distance_m"] = float(np.linalg.norm(T_gt[:3, 3]))
        d["gt_pose_error_m"], d["gt_pose_error_deg"] = err_m, err_deg
        d["gt_pose_consistent"] = err_m <= POSE_CONSISTENT_M and err_deg <= POSE_CONSISTENT_DEG


def evaluate(pipeline, trajectories: dict[str, np.ndarray]) -> dict:
    """metrics.json's content: drift per trajectory and loop statistics per back end.

    ``pipeline``: a finished run (``pipelines.slam.SlamPipeline`` or anything with its ``sequence``,
    ``front``, ``config`` and ``backends``); ``trajectories``: name -> (N, 4, 4) scan poses.
    """
    seq, front, cfg = pipeline.sequence, pipeline.front, pipeline.config
    n = len(front.odom_poses)
    gt = None if seq.gt_poses is None else np.asarray(seq.gt_poses)[:n]
    result = {"sequence": seq.name, "scans": n, "keynodes": len(front.keynode_scans),
              "complete": not front.interrupted, "events": front.events,
              "trajectories": trajectory_rows(gt, trajectories), "loops": {}}
    keynode_gt = None
    if gt is not None:
        keynode_gt = gt[front.keynode_scans][:, :3, 3]
        if not np.all(np.isfinite(keynode_gt)):
            keynode_gt = None
    keynode_gt_poses = None if keynode_gt is None else gt[front.keynode_scans]
    for b in pipeline.backends:
        if b.name == "none":
            continue
        if keynode_gt_poses is not None:
            annotate_decisions(b.closer.decisions, keynode_gt_poses)
        kept = [(c.query_id, c.match_id) for c in b.graph.loop_closures]
        row = {"candidates_verified": len(b.closer.decisions),
               "accepted_by_verification": len(b.closures),
               "rejected_by_gnc": len(b.rejected_by_gnc),
               "kept": len(kept)}
        if keynode_gt is not None:
            # false = a kept closure whose measured relative pose disagrees with the reference (what harms
            # the graph); near / far = the place-recognition view (keynodes within true_closure_radius or not)
            stats = detection_stats(kept, keynode_gt, radius=cfg.output.true_closure_radius,
                                    min_gap_m=cfg.detector.exclude_recent_m)
            consistent = {(d["query_id"], d["match_id"]): d["gt_pose_consistent"] for d in b.closer.decisions}
            verified = [(c.query_id, c.match_id) for c in b.closures]
            row.update({"true": sum(consistent.get(k, False) for k in kept),
                        "false": sum(not consistent.get(k, False) for k in kept),
                        "near": stats["true"], "far": stats["false"], "revisits": stats["revisits"],
                        "recall": stats["recall"],
                        "false_before_gnc": sum(not consistent.get(k, False) for k in verified)})
        result["loops"][b.name] = row
    return result
