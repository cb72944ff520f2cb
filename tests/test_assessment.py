"""Loop decisions: written once by the loop closer, judged against a reference in a separate pass that
returns annotated copies; the loop_candidates.json records carry both keynodes' scans and times."""

from __future__ import annotations

import json

import numpy as np

from pgat_slam.assessment import BackEndRun, RunResult, annotate_decisions, evaluate
from pgat_slam.types import LoopClosure, LoopDecision, Verification
from pipelines.run import decision_records


def pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3] = x
    return T


def decision(q: int, m: int, T: np.ndarray, accepted: bool = True) -> LoopDecision:
    return LoopDecision(q, m, "descriptor", 0.9, {"scan_context_distance": 0.1}, 0.0, 0.8, 0.05, 0.7, accepted,
                        "accepted" if accepted else "fitness", T, query_time=float(q) / 10, match_time=float(m) / 10)


def test_annotation_returns_judged_copies_and_leaves_the_decisions_alone():
    gt = np.stack([pose(0.0), pose(2.0), pose(4.0)])  # keynodes 0, 1, 2
    good = decision(2, 0, np.linalg.inv(gt[0]) @ gt[2])  # measured as the reference has it
    bad = decision(2, 1, pose(0.0, yaw_deg=10.0))  # 2 m and 10 deg off
    annotated = annotate_decisions([good, bad], gt)
    assert good.reference is None and bad.reference is None
    assert annotated[0].reference.pose_consistent and annotated[0].reference.distance_m == 4.0
    assert not annotated[1].reference.pose_consistent and annotated[1].reference.pose_error_deg > 9.9
    assert annotate_decisions([good], None) == [good]


def test_records_keep_every_field_and_add_scans_times_and_gnc():
    gt = np.stack([pose(0.0), pose(2.0), pose(4.0)])
    d = annotate_decisions([decision(2, 0, np.linalg.inv(gt[0]) @ gt[2])], gt)[0]
    dropped = LoopClosure(2, 0, d.T_match_query, np.eye(6), 0.9, "descriptor", Verification(True, "accepted", np.eye(4)))
    (r,) = decision_records([d], keynode_scans=[0, 7, 15], rejected_by_gnc=[dropped])
    assert (r["query_id"], r["match_id"], r["query_scan"], r["match_scan"]) == (2, 0, 15, 0)
    assert (r["query_time"], r["match_time"]) == (0.2, 0.0)
    assert r["rejected_by_gnc"] is True and r["gt_pose_consistent"] is True
    assert {"score", "scan_context_distance", "yaw_init_deg", "fitness", "inlier_rmse", "overlap", "accepted", "reason",
            "T_match_query", "gt_distance_m", "gt_pose_error_m", "gt_pose_error_deg"} <= set(r)
    json.dumps(r)  # plain JSON
    back = LoopDecision.from_dict(d.to_dict())  # as LoopCloser.save / load keep them
    assert back.extras == {"scan_context_distance": 0.1} and back.reference == d.reference
    assert np.array_equal(back.T_match_query, np.asarray(d.T_match_query).round(6))


def test_evaluate_counts_false_closures_by_the_reference_pose():
    gt_scans = np.stack([pose(x) for x in (0.0, 1.0, 2.0, 3.0)])  # scans 0..3, keynodes at scans 0 and 3
    good = decision(1, 0, np.linalg.inv(gt_scans[0]) @ gt_scans[3])
    closure = LoopClosure(1, 0, good.T_match_query, np.eye(6), 0.9, "descriptor", Verification(True, "accepted", np.eye(4)))
    backend = BackEndRun("descriptor", decisions=[good], accepted=[closure], kept=[closure], rejected_by_gnc=[])
    run = RunResult("s", odom_poses=gt_scans, keynode_scans=[0, 3], gt_poses=gt_scans, backends=[backend])
    row = evaluate(run, {"odometry": gt_scans})["loops"]["descriptor"]
    assert (row["kept"], row["true"], row["false"]) == (1, 1, 0)
    assert backend.decisions[0].reference is None  # metrics never write into the decisions
