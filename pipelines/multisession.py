"""Wiring of ``pgat-slam run --map`` / ``--save-map``: the loop-closing back ends of a run become
multi-session back ends (``pgat_slam.multisession`` holds the logic), their results go to
``metrics.json`` (``multisession``), ``inter_session_candidates.json`` and the map file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pgat_slam.assessment import keynode_reference
from pgat_slam.metrics import pose_difference
from pgat_slam.multisession.localiser import JointGraph, MapDetector, SessionLocaliser
from pgat_slam.multisession.map_file import PriorMap, merge, merged_scans, save_closer_map, save_map
from pgat_slam.assessment import POSE_CONSISTENT_DEG, POSE_CONSISTENT_M
from pipelines.slam import BackEnd

INTER_COLOR = (230, 60, 200)  # inter-session edges in the Rerun recording
PRIOR_COLOR = (120, 120, 120)  # the prior map, greyed


@dataclass
class MultiSessionBackEnd(BackEnd):
    """A back end whose graph is a ``JointGraph`` with the prior map, and a ``SessionLocaliser``."""

    localiser: SessionLocaliser | None = None

    @classmethod
    def around(cls, backend: BackEnd, prior: PriorMap) -> "MultiSessionBackEnd":
        cfg = backend.closer.config
        graph = JointGraph(cfg.graph, cfg.multisession, prior)
        model = getattr(backend.closer.detector, "model", None)  # P-GAT's multi-session comparison when selected
        localiser = SessionLocaliser(prior, cfg, graph, MapDetector(prior, cfg, model))
        return cls(backend.name, backend.closer, graph, localiser=localiser)

    def add_keynode(self, keynode_id: int, pose: np.ndarray, cloud: np.ndarray, timestamp: float,
                    scan: np.ndarray | None = None):
        closures = super().add_keynode(keynode_id, pose, cloud, timestamp, scan=scan)  # odometry, intra-session closures
        inter, retracted, T_map_session = self.localiser.step(self.closer, len(self.closer.db) - 1)
        if inter or retracted:
            self.graph.add_inter_closures(inter, T_map_session, retracted)
            self.closer.update_poses(self.graph.poses())
        return closures

    def finish(self) -> None:
        self.localiser.finish(self.closer)
        super().finish()
        self.closer.update_poses(self.graph.poses())


ALONE = "_alone"  # suffix of the single-session twins of ``attach_prior_map(..., single_session_too=True)``


def attach_prior_map(pipeline, prior: PriorMap, single_session_too: bool = False) -> None:
    """Turn every loop-closing back end of ``pipeline`` into a multi-session one against ``prior``; with
    ``single_session_too`` each also keeps a single-session twin named ``<name>_alone`` on the same keynode
    stream (the same odometry), so one pass measures the session with and without the map."""
    twins = []
    if single_session_too:
        for b in pipeline.backends:
            if b.closes_loops:
                twin = BackEnd.create(b.name, pipeline.config, features=b.closer.features)
                twin.name = b.name + ALONE
                twins.append(twin)
    pipeline.backends = [MultiSessionBackEnd.around(b, prior) if b.closes_loops else b for b in pipeline.backends] + twins


def _map_frame_reference(pipeline, prior: PriorMap) -> np.ndarray | None:
    """(N, 4, 4) the session's reference poses expressed in the map frame, when both share a reference frame."""
    gt = pipeline.sequence.gt_poses
    if gt is None or prior.T_world_map is None:
        return None
    gt = np.asarray(gt)[: len(pipeline.front.odom_poses)]
    return np.linalg.inv(prior.T_world_map) @ gt


def multisession_metrics(pipeline, prior: PriorMap, trajectories: dict[str, np.ndarray], map_path: Path) -> dict:
    """metrics.json's ``multisession``: per back end, localisation, time to relocalise, inter-session
    closures kept / true / false against both references, ATE of the session in the map frame."""
    front = pipeline.front
    session_gt = keynode_reference(pipeline.result())
    gt_map = _map_frame_reference(pipeline, prior)
    out = {"map": str(map_path), "map_keynodes": len(prior.db), "map_sessions": int(len(set(prior.sessions.tolist()))),
           "prior": pipeline.config.multisession.prior, "backends": {}}
    for b in pipeline.backends:
        if not isinstance(b, MultiSessionBackEnd):
            continue
        loc, g = b.localiser, b.graph
        row = {"localised": g.localised, "status": "localised" if g.localised else "not yet localised",
               "frame": "map" if g.localised else "session (own odometry frame)",
               "inter_candidates_verified": len(loc.decisions),
               "inter_accepted": len(g.inter), "inter_rejected_by_gnc": len(g.inter_rejected_by_gnc),
               "inter_kept": len(g.inter_closures), "relocalised_at_keynode": loc.localised_at,
               "relocalised_after_keynodes": None, "relocalised_after_m": None,
               "frame_events": list(loc.events),
               "frame_redecided": sum(e["event"] == "re-decided" for e in loc.events)}
        if loc.localised_at is not None:
            k = b.closer.db.index_of(loc.localised_at)
            row["relocalised_after_keynodes"] = k + 1
            row["relocalised_after_m"] = float(b.closer.db.travel[k])
            row["relocalised_at_scan"] = int(front.keynode_scans[k])
        if session_gt is not None and prior.reference is not None:
            def true(c) -> bool:
                T_gt = np.linalg.inv(prior.reference[prior.db.index_of(c.match_id)]) @ session_gt[c.query_id]
                err_m, err_deg = pose_difference(T_gt, c.T_match_query)
                return err_m <= POSE_CONSISTENT_M and err_deg <= POSE_CONSISTENT_DEG

            row["inter_true"] = sum(true(c) for c in g.inter_closures)
            row["inter_false"] = sum(not true(c) for c in g.inter_closures)
            row["inter_false_before_gnc"] = sum(not true(c) for c in g.inter)
        row["ate_map_frame_m"] = row["ate_map_frame_raw_m"] = row["map_ate_m"] = None
        if gt_map is not None and g.localised:
            est = trajectories[b.name]
            ok = np.all(np.isfinite(gt_map[:, :3, 3]), axis=1)
            raw = np.linalg.norm(est[ok, :3, 3] - gt_map[ok, :3, 3], axis=1)
            row["ate_map_frame_raw_m"] = float(np.sqrt(np.mean(raw**2)))  # the map frame as it is, unaligned
            if prior.reference is not None:
                # The map frame fitted once to the reference by the map's own keynodes (rigid, no scale); the
                # session is judged in that frame with the same transform, never aligned on its own.
                map_est = np.asarray([g.map_poses()[i][:3, 3] for i in prior.db.ids])
                map_ref = (np.linalg.inv(prior.T_world_map) @ prior.reference)[:, :3, 3]
                R, t = rigid_fit(map_est, map_ref)
                row["map_ate_m"] = float(np.sqrt(np.mean(np.sum((map_est @ R.T + t - map_ref) ** 2, axis=1))))
                err = np.linalg.norm(est[ok, :3, 3] @ R.T + t - gt_map[ok, :3, 3], axis=1)
                row["ate_map_frame_m"] = float(np.sqrt(np.mean(err**2)))
        out["backends"][b.name] = row
    return out


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3, 3) and translation t (3,) minimising sum |R src_i + t - dst_i|^2, (N, 3) each: open3d's
    point-to-point estimate with the identity correspondences (the closed-form Umeyama fit, no scale)."""
    import open3d as o3d

    a, b = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(p, dtype=np.float64))) for p in (src, dst))
    pairs = o3d.utility.Vector2iVector(np.repeat(np.arange(len(src), dtype=np.int32)[:, None], 2, axis=1))
    T = o3d.pipelines.registration.TransformationEstimationPointToPoint(False).compute_transformation(a, b, pairs)
    return np.asarray(T)[:3, :3], np.asarray(T)[:3, 3]


def inter_session_records(pipeline) -> dict[str, list[dict]]:
    """inter_session_candidates.json: every verified inter-session candidate of each back end."""
    return {b.name: [d.to_dict() | {"query_scan": int(pipeline.front.keynode_scans[d.query_id])}
                     for d in b.localiser.decisions]
            for b in pipeline.backends if isinstance(b, MultiSessionBackEnd)}


def map_backend(pipeline) -> BackEnd:
    """The back end whose map ``--save-map`` writes: the configured detector's, else the last loop-closing one."""
    closing = [b for b in pipeline.backends if b.closes_loops]
    named = [b for b in closing if b.name == pipeline.config.detector.name]
    return (named or closing)[-1]


def write_map(path: Path, pipeline, prior: PriorMap | None = None) -> dict:
    """Write the run's map (merged with ``prior`` when the session was localised in it); returns a summary."""
    b = map_backend(pipeline)
    session_gt = keynode_reference(pipeline.result())
    b.closer.update_poses(b.graph.poses())
    intra = [(c.query_id, c.match_id, c.T_match_query) for c in b.graph.loop_closures]
    if prior is None:
        gt, front = pipeline.sequence.gt_poses, pipeline.front
        T_world_map = None
        s0 = front.keynode_scans[0]
        if gt is not None and np.all(np.isfinite(np.asarray(gt[s0]))):
            # the map frame is the odometry frame; the first keynode places it in the reference's frame
            T_world_map = np.asarray(gt[s0]) @ np.linalg.inv(front.odom_poses[s0])
        save_closer_map(path, b.closer, closures=intra, reference=session_gt, T_world_map=T_world_map)
        return {"path": str(path), "keynodes": len(b.closer.db), "merged": False}
    if not b.graph.localised:  # no common frame: the prior map is written unchanged
        save_map(path, prior.db, prior.config, prior.encoder,
                 closures=[(int(q), int(m), T) for (q, m), T in zip(prior.closures, prior.closure_poses)],
                 sessions=prior.sessions, reference=prior.reference, T_world_map=prior.T_world_map,
                 checkpoint_sha256=prior.checkpoint_sha256, scans=prior.scans or None)
        return {"path": str(path), "keynodes": len(prior.db), "merged": False,
                "note": "the session was not localised; the prior map is written unchanged"}
    db, ids = merge(prior, b.closer.db, b.graph.poses(), b.graph.map_poses())
    scans = merged_scans(prior, [b.closer._scans.get(k) for k in range(len(b.closer.db))])
    closures = [(int(q), int(m), T) for (q, m), T in zip(prior.closures, prior.closure_poses)]
    closures += [(ids[q], ids[m], T) for q, m, T in intra]
    closures += [(ids[c.query_id], c.match_id, c.T_match_query) for c in b.graph.inter_closures]
    sessions = np.concatenate([prior.sessions, np.full(len(b.closer.db), int(prior.sessions.max()) + 1)])
    reference = None
    if prior.reference is not None and session_gt is not None:
        reference = np.concatenate([prior.reference, session_gt])
    save_map(path, db, b.closer.config, b.closer.encoder.name, closures=closures, sessions=sessions,
             reference=reference, T_world_map=prior.T_world_map, scans=scans)
    return {"path": str(path), "keynodes": len(db), "merged": True}


def log_prior_map(rr_logger, pipeline, prior: PriorMap) -> None:
    """In the recording: the prior map greyed (keynodes and path, at the joint graph's poses) and the
    inter-session edges in their own colour, next to the session's trajectory the logger already drew."""
    import rerun as rr

    rec = rr_logger.rec
    for b in pipeline.backends:
        if not isinstance(b, MultiSessionBackEnd):
            continue
        map_pos = {i: p[:3, 3] for i, p in b.graph.map_poses().items()}
        pts = np.asarray([map_pos[i] for i in prior.db.ids], dtype=np.float32)  # (K, 3)
        rec.log("world/prior_map/keynodes", rr.Points3D(pts, colors=PRIOR_COLOR, radii=0.4))
        strips = [pts[prior.sessions == s] for s in np.unique(prior.sessions)]
        rec.log("world/prior_map/trajectory", rr.LineStrips3D(strips, colors=PRIOR_COLOR, radii=0.08))
        edges = [np.stack([map_pos[c.match_id], b.graph.pose(c.query_id)[:3, 3]]).astype(np.float32)
                 for c in b.graph.inter_closures]
        rec.log(f"world/loops/inter_session/{b.name}", rr.LineStrips3D(edges, colors=INTER_COLOR, radii=0.15))


def write_multisession_outputs(pipeline, staging: Path, metrics: dict, prior: PriorMap | None, map_path: Path | None,
                               save_to: Path | None, final_map: Path | None = None) -> None:
    """Add the multi-session results to the staged outputs: ``metrics.json``'s ``multisession``,
    ``inter_session_candidates.json``, and the map file (``save_to``; atomic)."""
    from pgat_slam.io.poses import write_json_atomic

    front = pipeline.front
    if prior is not None:
        trajectories = {b.name: front.scan_poses([b.graph.pose(k) for k in range(len(front.keynode_scans))])
                        for b in pipeline.backends if isinstance(b, MultiSessionBackEnd)}
        metrics["multisession"] = multisession_metrics(pipeline, prior, trajectories, map_path)
        write_json_atomic(staging / "inter_session_candidates.json", inter_session_records(pipeline))
    if save_to is not None:
        Path(save_to).parent.mkdir(parents=True, exist_ok=True)
        metrics["saved_map"] = write_map(Path(save_to), pipeline, prior)
        metrics["saved_map"]["path"] = str(final_map or save_to)
    write_json_atomic(staging / "metrics.json", metrics)
