"""``pgat-slam run``: one sequence through the pipeline, outputs written atomically to one folder.

Outputs in OUT_DIR (built in a hidden sibling folder and renamed into place when complete):
    config.yaml                          the full configuration used
    <seq>_<backend>_poses_kitti.txt      one pose per scan, KITTI 3x4 (T_world_sensor); backend = odometry,
    <seq>_<backend>_poses_tum.txt        descriptor or pgat; same in TUM format (t x y z qx qy qz qw)
    loop_candidates.json                 every verified candidate: scores, verification figures, decision
    metrics.json                         drift per trajectory, closures accepted/true/false, recall, timings
    trajectories.png                     top-down plot, accepted (green) and rejected (red) loop edges
    recording.rrd                        with --rrd (or the path given)
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import psutil

from pgat_slam.config import Config, dump_config
from pgat_slam.metrics import detection_stats, pose_difference, trajectory_metrics
from pgat_slam.poses_io import write_json_atomic, write_kitti, write_text_atomic, write_tum
from pipelines.slam import OutputExistsError, SlamPipeline


def prepare_output(out_dir: Path, overwrite: bool) -> Path:
    """Check OUT_DIR and return the hidden staging folder to write into."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise OutputExistsError(f"output folder exists: {out_dir} (pass --overwrite to replace it)")
    staging = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    return staging


def publish_output(staging: Path, out_dir: Path) -> None:
    """Move the finished staging folder into place. An old OUT_DIR is renamed aside first and deleted last,
    so a crash at any moment leaves a complete folder: the old one (maybe under its hidden name) or the new."""
    old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
    if out_dir.exists():
        os.replace(out_dir, old)
    os.replace(staging, out_dir)
    if old.exists():
        shutil.rmtree(old) if old.is_dir() else old.unlink()


def odometry_warning(metrics: dict) -> str | None:
    """One line saying why the run's odometry cannot be trusted; None when it can."""
    h = metrics.get("odometry_health") or {}
    if h.get("trusted", True):
        return None
    if h.get("still"):
        return (f"odometry UNTRUSTED: the trajectory never moved over {h['scans']} registered scans although the scans "
                "changed (check units, range limits and the scan frame)")
    first = next((r for r in h.get("failure_records", []) if not r["recovered"]), None)
    where = f" (first at scan {first['scan']}: {first['why']})" if first else ""
    return (f"odometry UNTRUSTED: {h['unrecovered']} of {h['scans']} registrations failed and could not be recovered"
            f"{where}; {h['recovered']} more were recovered")


def _trajectory_rows(gt, trajectories: dict[str, np.ndarray]) -> dict[str, dict]:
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


def evaluate(pipeline: SlamPipeline, trajectories: dict[str, np.ndarray]) -> dict:
    """metrics.json's content: drift per trajectory and loop statistics per back end."""
    seq, front, cfg = pipeline.sequence, pipeline.front, pipeline.config
    n = len(front.odom_poses)
    gt = None if seq.gt_poses is None else np.asarray(seq.gt_poses)[:n]
    result = {"sequence": seq.name, "scans": n, "keynodes": len(front.keynode_scans),
              "complete": not front.interrupted, "events": front.events,
              "odometry_health": front.odometry_health,
              "trajectories": _trajectory_rows(gt, trajectories), "loops": {}}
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


def write_outputs(pipeline: SlamPipeline, staging: Path, wall_s: float) -> dict:
    seq, front, cfg = pipeline.sequence, pipeline.front, pipeline.config
    write_text_atomic(staging / "config.yaml", dump_config(cfg))
    odom = np.asarray(front.odom_poses)
    trajectories = {"odometry": odom}
    for b in pipeline.backends:
        if b.name != "none":
            trajectories[b.name] = front.scan_poses([b.graph.pose(k) for k in range(len(front.keynode_scans))])
    times = None if seq.times is None else np.asarray(seq.times)[: len(odom)]
    for name, poses in trajectories.items():
        if cfg.output.kitti:
            write_kitti(staging / f"{seq.name}_{name}_poses_kitti.txt", poses)
        if cfg.output.tum:
            write_tum(staging / f"{seq.name}_{name}_poses_tum.txt", poses, times)
    metrics = evaluate(pipeline, trajectories)  # also annotates the decisions with the reference's view
    decisions = {b.name: b.closer.decisions for b in pipeline.backends if b.name != "none"}
    write_json_atomic(staging / "loop_candidates.json", decisions)
    timings = dict(front.timings)
    for b in pipeline.backends:
        for stage, t in b.timings.items():
            timings[f"{b.name}.{stage}"] = t
    metrics["timing_s"] = {"wall": wall_s, **timings}
    metrics["fps"] = len(odom) / wall_s if wall_s > 0 else None
    metrics["peak_rss_mb"] = psutil.Process().memory_info().rss / 2**20  # current RSS at the end
    write_json_atomic(staging / "metrics.json", metrics)

    if cfg.output.plot:
        from pgat_slam.plots import plot_trajectories

        loops = []
        for b in pipeline.backends[-1:]:  # the last back end's loop edges: kept green, rejected by GNC red
            if b.name == "none":
                continue
            kp = trajectories[b.name][front.keynode_scans][:, :3, 3]
            loops += [(kp[c.query_id], kp[c.match_id], True) for c in b.graph.loop_closures]
            loops += [(kp[c.query_id], kp[c.match_id], False) for c in b.rejected_by_gnc]
        gt = None if seq.gt_poses is None else np.asarray(seq.gt_poses)[: len(odom)]
        if gt is not None and np.all(np.isfinite(gt[0])):
            gt = np.linalg.inv(gt[0]) @ gt  # the reference in the odometry frame (both start at the first scan)
        plot_trajectories(staging / "trajectories.png", trajectories, reference=gt, loops=loops,
                          title=f"{seq.name}: {len(front.keynode_scans)} keynodes")
    return metrics


def _staged(path: Path | None, out_dir: Path, staging: Path) -> Path | None:
    """A file meant to land inside OUT_DIR is written into the staging folder instead."""
    if path is None:
        return None
    try:
        return staging / Path(path).resolve().relative_to(out_dir.resolve())
    except ValueError:
        return Path(path)


def run_sequence(sequence, out_dir: Path, config: Config, detectors: list[str], overwrite: bool = False,
                 rrd: Path | None = None, spawn_viewer: bool = False, progress: bool = True,
                 max_scans: int | None = None) -> dict:
    """Run and write everything; returns the metrics dict (also in OUT_DIR/metrics.json)."""
    out_dir = Path(out_dir)
    staging = prepare_output(out_dir, overwrite)
    logger = None
    try:
        if rrd is not None or spawn_viewer:
            from pipelines.rerun_log import PipelineRerunLogger

            logger = PipelineRerunLogger(_staged(rrd, out_dir, staging), spawn=spawn_viewer, config=config)
        pipeline = SlamPipeline(sequence, config, detectors, logger=logger, progress=progress)
        t0 = time.perf_counter()
        pipeline.run(max_scans=max_scans)
        wall = time.perf_counter() - t0
        metrics = write_outputs(pipeline, staging, wall)
        if logger is not None:
            logger.finish(pipeline)
            logger.close()
            logger = None
        publish_output(staging, out_dir)
    except BaseException:
        if logger is not None:
            logger.close(complete=False)
        shutil.rmtree(staging, ignore_errors=True)
        raise
    metrics["out_dir"] = str(out_dir)
    return metrics
