"""``pgat-slam run``: one sequence through the pipeline, outputs written atomically to one folder.

Outputs in OUT_DIR (built in a hidden sibling folder and renamed into place when complete; a run stopped
early lands in OUT_DIR.partial with an INCOMPLETE file; see pgat_slam.output_folder):
    .pgat-slam-output                    marker: pgat-slam wrote this folder (and may replace it)
    config.yaml                          the full configuration used
    <seq>_<backend>_poses_kitti.txt      one pose per scan, KITTI 3x4 (T_world_sensor); backend = odometry,
    <seq>_<backend>_poses_tum.txt        descriptor or pgat; same in TUM format (t x y z qx qy qz qw)
    loop_candidates.json                 every verified candidate: scores, verification figures, decision
    metrics.json                         drift per trajectory, closures accepted/true/false, recall, timings
    trajectories.png                     top-down plot, every back end's kept (solid) and rejected (dotted) edges
    recording.rrd                        with --rrd (or the path given)
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import resource
import sys
import time
from pathlib import Path

import numpy as np

from pgat_slam.config import Config, dump_config
from pgat_slam.metrics import detection_stats, pose_difference, trajectory_metrics
from pgat_slam.output_folder import check_output, clean_stale, make_staging, publish, remove_staging
from pgat_slam.poses_io import write_json_atomic, write_kitti, write_text_atomic, write_tum
from pipelines.slam import SlamPipeline


def prepare_output(out_dir: Path, overwrite: bool, sequence: Path | None = None,
                   reference: Path | None = None) -> tuple[Path, list[str]]:
    """Check OUT_DIR (see pgat_slam.output_folder), clean stale staging folders; returns the marked staging
    folder to write into and notes about what was cleaned."""
    check_output(out_dir, overwrite, sequence=sequence, reference=reference)
    notes = clean_stale(out_dir)
    return make_staging(out_dir), notes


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


def judge_loops(kept: list[tuple[int, int]], verified: list[tuple[int, int]], decisions: list[dict],
                keynode_gt: np.ndarray, radius: float, min_gap_m: float) -> dict:
    """The reference's verdict on one back end's closures (keynode index pairs, query first).

    ``keynode_gt``: (K, 4, 4) reference pose per keynode, NaN where the reference has none. A closure is
    judged only when both its keynodes have a reference pose; the others are counted as ``unjudged`` and
    leave the rest of the count intact. Decisions with both poses get the annotations of annotate_decisions.
    """
    valid = np.all(np.isfinite(keynode_gt.reshape(len(keynode_gt), -1)), axis=1)  # (K,)
    if valid.sum() < 2:
        return {"unjudged": len(kept)}
    annotate_decisions([d for d in decisions if valid[d["query_id"]] and valid[d["match_id"]]], keynode_gt)
    judged = [(q, m) for q, m in kept if valid[q] and valid[m]]
    remap = np.full(len(keynode_gt), -1)
    remap[valid] = np.arange(int(valid.sum()))  # keynode id -> index among the keynodes with a reference
    # false = a kept closure whose measured relative pose disagrees with the reference (what harms the graph);
    # near / far = the place-recognition view (keynodes within true_closure_radius or not)
    stats = detection_stats([(remap[q], remap[m]) for q, m in judged], keynode_gt[valid][:, :3, 3], radius=radius,
                            min_gap_m=min_gap_m)
    consistent = {(d["query_id"], d["match_id"]): d["gt_pose_consistent"] for d in decisions
                  if "gt_pose_consistent" in d}
    return {"true": sum(consistent.get(k, False) for k in judged),
            "false": sum(not consistent.get(k, False) for k in judged),
            "unjudged": len(kept) - len(judged),
            "near": stats["true"], "far": stats["false"], "revisits": stats["revisits"], "recall": stats["recall"],
            "false_before_gnc": sum(not consistent[k] for k in verified if k in consistent)}


def trace_decisions(decisions: list[dict], keynode_scans: list[int], times: np.ndarray | None) -> None:
    """Give every decision both keynodes' scan indices and scan times (None without times)."""
    for d in decisions:
        for end in ("query", "match"):
            scan = int(keynode_scans[d[f"{end}_id"]])
            d[f"{end}_scan"] = scan
            d[f"{end}_time"] = None if times is None else float(times[scan])


def evaluate(pipeline: SlamPipeline, trajectories: dict[str, np.ndarray]) -> dict:
    """metrics.json's content: drift per trajectory and loop statistics per back end."""
    seq, front, cfg = pipeline.sequence, pipeline.front, pipeline.config
    n = len(front.odom_poses)
    gt = None if seq.gt_poses is None else np.asarray(seq.gt_poses)[:n]
    result = {"sequence": seq.name, "scans": n, "keynodes": len(front.keynode_scans),
              "complete": not front.interrupted, "events": front.events,
              "trajectories": _trajectory_rows(gt, trajectories), "loops": {}}
    if front.interrupted:
        result["interrupted_by"] = front.stop_signal
    reference = getattr(seq, "reference", None)
    if reference is not None and gt is not None:
        with_ref = int(np.all(np.isfinite(gt.reshape(n, -1)), axis=1).sum())
        result["reference"] = {**reference, "scans_with_reference": with_ref, "scans": n}
    keynode_gt = None if gt is None else gt[front.keynode_scans]  # (K, 4, 4), NaN rows without a reference
    odom = trajectories.get("odometry")
    for b in pipeline.backends:
        if b.name == "none":
            continue
        kept = [(c.query_id, c.match_id) for c in b.graph.loop_closures]
        row = {"candidates_verified": len(b.closer.decisions),
               "accepted_by_verification": len(b.closures),
               "rejected_by_gnc": len(b.rejected_by_gnc),
               "kept": len(kept)}
        if odom is not None and b.name in trajectories:
            # how far the closures moved any scan from its odometry pose (< 1 cm: they changed nothing)
            moved = np.linalg.norm(trajectories[b.name][:, :3, 3] - odom[:, :3, 3], axis=1)  # (N,)
            row["max_correction_m"] = float(moved.max())
        if keynode_gt is not None:
            row.update(judge_loops(kept, [(c.query_id, c.match_id) for c in b.closures], b.closer.decisions,
                                   keynode_gt, cfg.output.true_closure_radius, cfg.detector.exclude_recent_m))
        result["loops"][b.name] = row
    return result


SCHEMA_VERSION = 2  # metrics.json: 2 adds schema_version, versions, command, config hash, reference, unjudged


def _package_version() -> str:
    try:
        return importlib.metadata.version("pgat-slam")
    except importlib.metadata.PackageNotFoundError:
        import pgat_slam

        return pgat_slam.__version__


def peak_rss_mb() -> float:
    """The process's peak resident memory so far (the high-water mark, not the current size), MiB."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


def loop_edges(pipeline: SlamPipeline, trajectories: dict[str, np.ndarray]) -> list[tuple]:
    """Every back end's loop edges for the plot: (position (3,), position (3,), kept, back end name)."""
    front, edges = pipeline.front, []
    for b in pipeline.backends:
        if b.name == "none":
            continue
        kp = trajectories[b.name][front.keynode_scans][:, :3, 3]
        edges += [(kp[c.query_id], kp[c.match_id], True, b.name) for c in b.graph.loop_closures]
        edges += [(kp[c.query_id], kp[c.match_id], False, b.name) for c in b.rejected_by_gnc]
    return edges


def write_outputs(pipeline: SlamPipeline, staging: Path, wall_s: float) -> dict:
    seq, front, cfg = pipeline.sequence, pipeline.front, pipeline.config
    config_text = dump_config(cfg)
    write_text_atomic(staging / "config.yaml", config_text)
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
    metrics = {"schema_version": SCHEMA_VERSION, "pgat_slam_version": _package_version(), "command": list(sys.argv),
               "config_sha256": hashlib.sha256(config_text.encode()).hexdigest()}
    metrics.update(evaluate(pipeline, trajectories))  # also annotates the decisions with the reference's view
    decisions = {b.name: b.closer.decisions for b in pipeline.backends if b.name != "none"}
    for records in decisions.values():
        trace_decisions(records, front.keynode_scans, times)
    write_json_atomic(staging / "loop_candidates.json", decisions)
    timings = dict(front.timings)
    for b in pipeline.backends:
        for stage, t in b.timings.items():
            timings[f"{b.name}.{stage}"] = t
    metrics["timing_s"] = {"wall": wall_s, **timings}
    metrics["fps"] = len(odom) / wall_s if wall_s > 0 else None
    metrics["peak_rss_mb"] = peak_rss_mb()
    write_json_atomic(staging / "metrics.json", metrics)

    if cfg.output.plot:
        from pgat_slam.plots import plot_trajectories

        gt = None if seq.gt_poses is None else np.asarray(seq.gt_poses)[: len(odom)]
        if gt is not None and np.all(np.isfinite(gt[0])):
            gt = np.linalg.inv(gt[0]) @ gt  # the reference in the odometry frame (both start at the first scan)
        elif gt is not None:
            gt = None  # no reference pose at the first scan: no common frame to draw it in
        plot_trajectories(staging / "trajectories.png", trajectories, reference=gt,
                          loops=loop_edges(pipeline, trajectories),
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
    """Run and write everything; returns the metrics dict (also in OUT_DIR/metrics.json).

    A run stopped by Ctrl-C or SIGTERM is published as OUT_DIR.partial (see pgat_slam.output_folder);
    ``metrics["out_dir"]`` says where the files went.
    """
    out_dir = Path(out_dir)
    reference = (getattr(sequence, "reference", None) or {}).get("file")
    staging, notes = prepare_output(out_dir, overwrite, sequence=getattr(sequence, "source", None),
                                    reference=reference)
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
        front = pipeline.front
        why = f"stopped by {front.stop_signal} after {len(front.odom_poses)} of {len(sequence)} scans"
        final = publish(staging, out_dir, complete=not front.interrupted, why=why)
    except BaseException:
        if logger is not None:
            logger.close(complete=False)
        remove_staging(staging)
        raise
    metrics["out_dir"] = str(final)
    metrics["notes"] = notes
    return metrics
