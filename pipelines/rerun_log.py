"""What the pipeline shows in Rerun: scans, trajectories, keynodes, loop edges, P-GAT decisions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pgat_slam.config import Config
from pgat_slam.place.detectors import detector_spec
from pgat_slam.io.visualization import RerunConfig, RerunLogger, dense_to_edges

COLORS = {"reference": (160, 160, 160), "odometry": detector_spec("none").color}


def color(name: str) -> tuple[int, int, int]:
    """The colour of a trajectory: the reference, odometry, or a registered detector's."""
    return COLORS[name] if name in COLORS else detector_spec(name.removesuffix("_alone")).color  # twins: see multisession


class PipelineRerunLogger:
    """Adapts the pipeline's events to ``RerunLogger`` calls (loop edges of the last back end are drawn)."""

    def __init__(self, rrd_path: Path | None, spawn: bool, config: Config):
        self.cfg = config
        out = config.output
        self.rr = RerunLogger(rrd_path, spawn=spawn, config=RerunConfig(max_scan_points=out.rerun_scan_points))
        # (every n-th scan, points per scan, points per keynode scan); 0 points = all of them
        self.scans = (1, 0, 0) if out.rerun_everything else (out.rerun_scan_every, out.rerun_scan_points,
                                                               out.rerun_keynode_points)
        self._logged_decision_for = -1
        self._logged_edges: dict[str, tuple[int, int]] = {}  # back end -> (decisions, accepted) last drawn

    def log_scan_step(self, pipeline, i: int, pose: np.ndarray, points: np.ndarray, is_keynode: bool) -> None:
        self.rr.set_frame(i)
        every, scan_points, keynode_points = self.scans
        if is_keynode:
            self.rr.log_scan(pose, points, keynode_points, entity="world/keynode_scan")
        elif i % every == 0:
            self.rr.log_scan(pose, points, scan_points)
        if is_keynode or i % every == 0:
            self.rr.log_pose(pose)
        if is_keynode:
            front = pipeline.front
            if len(front.keynode_scans) % 5 == 0:  # growing lines and point sets are re-logged whole: not every keynode
                odom = np.asarray([front.odom_poses[s] for s in front.keynode_scans])
                self.rr.log_keynodes(odom[:, :3, 3])
                self.rr.log_trajectory("odometry", odom, COLORS["odometry"])
                for b in pipeline.backends:
                    if b.closes_loops:
                        self.rr.log_trajectory(b.name, np.asarray(list(b.graph.poses().values())), color(b.name))

    def log_closures(self, backend, closures, force: bool = False) -> None:
        """After a back end handled a keynode: its loop edges and, for P-GAT, the decision it made.

        The edges are re-logged whole (at the current, optimised poses), so only when a closure was accepted,
        every 5th keynode with new rejections, or when ``force``d: otherwise they grow the recording with the
        square of the run's length.
        """
        if not backend.closes_loops:
            return
        db = backend.closer.db
        decisions = backend.closer.decisions
        count = (len(decisions), sum(bool(d.accepted) for d in decisions))
        before = self._logged_edges.get(backend.name, (0, 0))
        if force or count[1] != before[1] or (count[0] != before[0] and len(db) % 5 == 0):
            self._logged_edges[backend.name] = count
            pos = {i: p[:3, 3] for i, p in zip(db.ids, db.poses)}
            accepted = [(pos[d.match_id], pos[d.query_id]) for d in decisions if d.accepted]
            rejected = [(pos[d.match_id], pos[d.query_id]) for d in decisions if not d.accepted]
            self.rr.log_loop_edges(accepted, rejected)
        last = getattr(backend.closer.detector, "last", None)
        if last is None or last["query"] == self._logged_decision_for:
            return
        self._logged_decision_for = last["query"]
        att = {k: v.mean(axis=0) for k, v in last["attention"].items()}  # heads averaged: (N, N), (N, M), ...
        self.rr.log_pgat_decision(
            np.asarray([db.poses[i][:3, 3] for i in last["query_nodes"]]),
            np.asarray([db.poses[j][:3, 3] for j in last["match_nodes"]]),
            dense_to_edges(att["intra_a"]) if "intra_a" in att else (np.zeros((0, 2), int), np.zeros(0)),
            dense_to_edges(att["intra_b"]) if "intra_b" in att else (np.zeros((0, 2), int), np.zeros(0)),
            dense_to_edges(att["inter_ab"]) if "inter_ab" in att else (np.zeros((0, 2), int), np.zeros(0)),
            last["similarity"],
            last["best_probability"],
        )

    def finish(self, pipeline) -> None:
        """Final trajectories (reference, odometry, every optimised one) at the last frame."""
        front, seq = pipeline.front, pipeline.sequence
        if seq.gt_poses is not None:
            gt = np.asarray(seq.gt_poses)[: len(front.odom_poses)]
            gt = gt[np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)]
            if len(gt):
                # shown in the odometry frame: the reference's first pose moved onto the first scan's
                gt = np.linalg.inv(gt[0]) @ gt
                self.rr.log_trajectory("reference", gt, COLORS["reference"])
        self.rr.log_trajectory("odometry", np.asarray(front.odom_poses), COLORS["odometry"])
        if front.keynode_scans:
            self.rr.log_keynodes(np.asarray([front.odom_poses[s][:3, 3] for s in front.keynode_scans]))
        for b in pipeline.backends:
            if b.closes_loops:
                poses = front.scan_poses([b.graph.pose(k) for k in range(len(front.keynode_scans))])
                self.rr.log_trajectory(b.name, poses, color(b.name))
                self.log_closures(b, [], force=True)

    def close(self, complete: bool = True) -> None:
        self.rr.close(complete=complete)
