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

from pgat_slam.assessment import assessed_decisions, evaluate
from pgat_slam.config import Config, dump_config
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


def compared_detectors(config: Config) -> tuple[list[str], dict[str, str]]:
    """``--compare``: odometry only and every registered detector that can run with ``config``;
    returns (names, {skipped name: why})."""
    from pgat_slam.detectors import available_detectors, why_unavailable

    names, skipped = ["none"], {}
    for name in available_detectors():
        if name != "none":
            why = why_unavailable(name, config)
            if why is None:
                names.append(name)
            else:
                skipped[name] = why
    return names, skipped


def decision_records(decisions: list, keynode_scans: list[int], rejected_by_gnc: list) -> list[dict]:
    """loop_candidates.json's records of one back end: each decision, both keynodes' scan indices, and
    ``rejected_by_gnc`` on an accepted closure the graph's GNC pass then dropped."""
    dropped = {(c.query_id, c.match_id) for c in rejected_by_gnc}
    records = []
    for d in decisions:
        r = d.to_dict() | {"query_scan": int(keynode_scans[d.query_id]), "match_scan": int(keynode_scans[d.match_id])}
        if d.accepted and (d.query_id, d.match_id) in dropped:
            r["rejected_by_gnc"] = True
        records.append(r)
    return records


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
    decisions = assessed_decisions(pipeline)
    metrics = evaluate(pipeline, trajectories, decisions)
    write_json_atomic(staging / "loop_candidates.json", {
        b.name: decision_records(decisions[b.name], front.keynode_scans, b.rejected_by_gnc)
        for b in pipeline.backends if b.name != "none"})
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
                 max_scans: int | None = None, prior_map=None, map_path: Path | None = None,
                 save_map: Path | None = None) -> dict:
    """Run and write everything; returns the metrics dict (also in OUT_DIR/metrics.json).

    ``prior_map`` (a ``pgat_slam.multisession.PriorMap`` read from ``map_path``): the session is run against
    it (``pipelines.multisession``); ``save_map``: the run's map (merged with the prior one) is written there.
    """
    out_dir = Path(out_dir)
    staging = prepare_output(out_dir, overwrite)
    logger = None
    try:
        if rrd is not None or spawn_viewer:
            from pipelines.rerun_log import PipelineRerunLogger

            logger = PipelineRerunLogger(_staged(rrd, out_dir, staging), spawn=spawn_viewer, config=config)
        pipeline = SlamPipeline(sequence, config, detectors, logger=logger, progress=progress)
        if prior_map is not None:
            from pipelines.multisession import attach_prior_map

            attach_prior_map(pipeline, prior_map)
        t0 = time.perf_counter()
        pipeline.run(max_scans=max_scans)
        wall = time.perf_counter() - t0
        metrics = write_outputs(pipeline, staging, wall)
        if prior_map is not None or save_map is not None:
            from pipelines.multisession import write_multisession_outputs

            write_multisession_outputs(pipeline, staging, metrics, prior_map, map_path,
                                       _staged(save_map, out_dir, staging), save_map)
        if logger is not None:
            logger.finish(pipeline)
            if prior_map is not None:
                from pipelines.multisession import log_prior_map

                log_prior_map(logger.rr, pipeline, prior_map)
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
