"""``pgat-slam run``: one sequence through the pipeline, outputs written atomically to one folder.

Outputs in OUT_DIR (built in a hidden sibling folder and renamed into place when complete; a run stopped
early lands in OUT_DIR.partial with an INCOMPLETE file; see pgat_slam.io.output_folder):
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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pgat_slam.assessment import assessed_decisions, evaluate
from pgat_slam.config import Config, dump_config
from pgat_slam.io.output_files import Input, Output, claim_outputs, partial_file
from pgat_slam.io.output_folder import clean_stale, is_ours, make_staging, partial_path, publish, remove_staging
from pgat_slam.io.poses import write_json_atomic, write_kitti, write_text_atomic, write_tum
from pgat_slam.types import ScanEvent
from pipelines.slam import SlamPipeline


def run_outputs(out_dir: Path, rrd: Path | None = None, save_map: Path | None = None) -> list[Output]:
    """The paths ``run`` writes, named by their options."""
    return [Output(Path(out_dir), "--out", folder=True), Output(rrd, "--rrd", kind="recording"),
            Output(save_map, "--save-map", kind="map")]


def run_inputs(sequence, map_path: Path | None = None, extra: list[Input] = ()) -> list[Input]:
    """The paths ``run`` reads: the sequence (its folder or file), its times and reference files, the map."""
    reference = (getattr(sequence, "reference", None) or {}).get("file")
    return [Input(getattr(sequence, "source", None), "SEQUENCE"), Input(reference, "reference (--gt)"),
            Input((getattr(sequence, "times_source", None) or {}).get("file"), "times"), Input(map_path, "--map"), *extra]


def compared_detectors(config: Config) -> tuple[list[str], dict[str, str]]:
    """``--compare``: odometry only and every registered detector that can run with ``config``;
    returns (names, {skipped name: why})."""
    from pgat_slam.place.detectors import available_detectors, why_unavailable

    names, skipped = ["none"], {}
    for name in available_detectors():
        if name != "none":
            why = why_unavailable(name, config)
            if why is None:
                names.append(name)
            else:
                skipped[name] = why
    return names, skipped


def odometry_warning(metrics: dict) -> str | None:
    """One line saying why the run's odometry cannot be trusted; None when it can."""
    h = metrics.get("odometry_health") or {}
    if h.get("trusted", True):
        return None
    if h.get("still"):
        return (f"odometry UNTRUSTED: the trajectory never moved over {h['scans']} registered scans although the scans "
                "changed (check units, range limits and the scan frame)")
    long = h.get("long_degenerate_stretch")
    if long and not h.get("unrecovered"):
        return (f"odometry UNTRUSTED: scans {long['first_scan']}-{long['last_scan']} ({long['travel_m']:.0f} m) leave the "
                f"horizontal translation weakly constrained in one direction (more than "
                f"{h.get('degenerate_limit_m'):g} m in a row): ICP may slide along it there")
    first = next((r for r in h.get("failure_records", []) if not r["recovered"]), None)
    where = f" (first at scan {first['scan']}: {first['why']})" if first else ""
    return (f"odometry UNTRUSTED: {h['unrecovered']} of {h['scans']} registrations failed and could not be recovered"
            f"{where}; {h['recovered']} more were recovered")


@dataclass(frozen=True)
class TrajectoryErrors:
    """One trajectory's drift against the reference (metrics.json ``trajectories``); None without a reference."""

    ate_m: float | None = None  # aligned position error, RMSE
    rpe_trans_pct: float | None = None  # KITTI relative error, %
    rpe_trans_m: float | None = None  # relative position error over 10 m, m


@dataclass(frozen=True)
class LoopCounts:
    """One back end's closures (metrics.json ``loops``); the reference's verdicts are None without a reference."""

    kept: int = 0
    max_correction_m: float | None = None  # how far the closures moved any scan from its odometry pose
    true: int | None = None
    false: int | None = None
    unjudged: int | None = None  # kept closures with a keynode the reference has no pose for
    near: int | None = None
    far: int | None = None
    recall: float | None = None


@dataclass(frozen=True)
class RunSummary:
    """What the console says about a finished run, read once from its metrics (``metrics.json``'s content plus
    ``out_dir``): the drift table, the notes and events, the odometry verdict, what was saved."""

    sequence: str
    scans: int
    keynodes: int
    out_dir: str
    complete: bool = True
    interrupted_by: str | None = None  # "SIGINT" or "SIGTERM" on an interrupted run
    trajectories: dict[str, TrajectoryErrors] = field(default_factory=dict)
    loops: dict[str, LoopCounts] = field(default_factory=dict)
    times: dict = field(default_factory=dict)  # where the scan times came from (metrics.json ``times``)
    notes: list[str] = field(default_factory=list)
    events: list[ScanEvent] = field(default_factory=list)
    odometry_warning: str | None = None  # why the odometry cannot be trusted; None when it can
    multisession: dict | None = None  # the session against a map (metrics.json ``multisession``)
    saved_map: dict | None = None  # the map written by --save-map

    @property
    def trusted(self) -> bool:
        return self.odometry_warning is None

    @classmethod
    def from_metrics(cls, m: dict) -> "RunSummary":
        def pick(kind, row: dict):
            return kind(**{k: row[k] for k in kind.__dataclass_fields__ if k in row})

        return cls(sequence=m["sequence"], scans=m["scans"], keynodes=m["keynodes"], out_dir=m.get("out_dir", ""),
                   complete=m.get("complete", True), interrupted_by=m.get("interrupted_by"),
                   trajectories={k: pick(TrajectoryErrors, v) for k, v in m.get("trajectories", {}).items()},
                   loops={k: pick(LoopCounts, v) for k, v in m.get("loops", {}).items()},
                   times=dict(m.get("times") or {}), notes=list(m.get("notes", [])),
                   events=[pick(ScanEvent, e) for e in m.get("events", [])], odometry_warning=odometry_warning(m),
                   multisession=m.get("multisession"), saved_map=m.get("saved_map"))


def decision_records(decisions: list, keynode_scans: list[int], rejected_by_gnc: list,
                     times: np.ndarray | None = None) -> list[dict]:
    """loop_candidates.json's records of one back end: each decision, both keynodes' scan indices and times, and
    ``rejected_by_gnc`` on an accepted closure the graph's GNC pass then dropped."""
    dropped = {(c.query_id, c.match_id) for c in rejected_by_gnc}
    records = []
    for d in decisions:
        r = d.to_dict() | {"query_scan": int(keynode_scans[d.query_id]), "match_scan": int(keynode_scans[d.match_id])}
        if times is not None:  # the scans' own times (else the keynode timestamps the loop closer was given)
            r |= {"query_time": float(times[r["query_scan"]]), "match_time": float(times[r["match_scan"]])}
        if d.accepted and (d.query_id, d.match_id) in dropped:
            r["rejected_by_gnc"] = True
        records.append(r)
    return records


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
        if not b.closes_loops:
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
        if b.closes_loops:
            trajectories[b.name] = front.scan_poses([b.graph.pose(k) for k in range(len(front.keynode_scans))])
    times = None if seq.times is None else np.asarray(seq.times)[: len(odom)]
    for name, poses in trajectories.items():
        if cfg.output.kitti:
            write_kitti(staging / f"{seq.name}_{name}_poses_kitti.txt", poses)
        if cfg.output.tum:
            write_tum(staging / f"{seq.name}_{name}_poses_tum.txt", poses, times)
    run = pipeline.result()
    decisions = assessed_decisions(run)
    metrics = {"schema_version": SCHEMA_VERSION, "pgat_slam_version": _package_version(), "command": list(sys.argv),
               "config_sha256": hashlib.sha256(config_text.encode()).hexdigest()}
    metrics.update(evaluate(run, trajectories, decisions))
    metrics["notes"] = list(pipeline.notes)
    metrics["times"] = dict(getattr(seq, "times_source", None) or {"source": "none" if seq.times is None else "given"})
    write_json_atomic(staging / "loop_candidates.json", {
        b.name: decision_records(decisions[b.name], front.keynode_scans, b.rejected_by_gnc, times)
        for b in pipeline.backends if b.closes_loops})
    timings = dict(front.timings)
    for b in pipeline.backends:
        for stage, t in b.timings.items():
            timings[f"{b.name}.{stage}"] = t
    metrics["timing_s"] = {"wall": wall_s, **timings}
    # prepared keynode clouds and registrations made once and reused by the other back ends (or a repeat)
    metrics["verification_cache"] = dict(pipeline.features.stats)
    metrics["fps"] = len(odom) / wall_s if wall_s > 0 else None
    metrics["peak_rss_mb"] = peak_rss_mb()
    write_json_atomic(staging / "metrics.json", metrics)

    if cfg.output.plot:
        from pgat_slam.io.plots import plot_trajectories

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
                 max_scans: int | None = None, prior_map=None, map_path: Path | None = None,
                 save_map: Path | None = None, single_session_too: bool = False, inputs: list[Input] = ()) -> dict:
    """Run and write everything; returns the metrics dict (also in OUT_DIR/metrics.json).

    ``prior_map`` (a ``pgat_slam.multisession.map_file.PriorMap`` read from ``map_path``): the session is run against
    it (``pipelines.multisession``); ``save_map``: the run's map (merged with the prior one) is written there;
    ``single_session_too``: with a prior map, every loop-closing back end also runs without it (``<name>_alone``).
    ``inputs``: further files the command read (``--config``), never to be written over.

    Every output path is checked and locked before the run (``pgat_slam.io.output_files``). A run stopped by
    Ctrl-C or SIGTERM is published as OUT_DIR.partial (see pgat_slam.io.output_folder) and its files outside
    OUT_DIR under their partial names (``map.partial.npz``); ``metrics["out_dir"]`` says where the files went.
    """
    out_dir = Path(out_dir)
    with claim_outputs(run_outputs(out_dir, rrd, save_map), run_inputs(sequence, map_path, inputs), overwrite):
        notes = clean_stale(out_dir)
        staging = make_staging(out_dir)
        return _run_into(staging, notes, sequence, out_dir, config, detectors, rrd, spawn_viewer, progress, max_scans,
                         prior_map, map_path, save_map, single_session_too)


def _run_into(staging: Path, notes: list[str], sequence, out_dir: Path, config: Config, detectors: list[str],
              rrd, spawn_viewer, progress, max_scans, prior_map, map_path, save_map, single_session_too) -> dict:
    logger = None
    try:
        if rrd is not None or spawn_viewer:
            from pipelines.rerun_log import PipelineRerunLogger

            logger = PipelineRerunLogger(_staged(rrd, out_dir, staging), spawn=spawn_viewer, config=config)
        pipeline = SlamPipeline(sequence, config, detectors, logger=logger, progress=progress)
        if prior_map is not None:
            from pipelines.multisession import attach_prior_map

            attach_prior_map(pipeline, prior_map, single_session_too)
        t0 = time.perf_counter()
        pipeline.run(max_scans=max_scans)
        wall = time.perf_counter() - t0
        front = pipeline.front
        complete = not front.interrupted
        metrics = write_outputs(pipeline, staging, wall)
        if prior_map is not None or save_map is not None:
            from pipelines.multisession import write_multisession_outputs

            map_to = _staged(save_map, out_dir, staging)
            if map_to is not None and not complete and map_to == Path(save_map):  # outside OUT_DIR: not the real name
                map_to = partial_file(save_map)
            write_multisession_outputs(pipeline, staging, metrics, prior_map, map_path, map_to,
                                       _published(save_map, out_dir, complete, map_to))
        if logger is not None:
            logger.finish(pipeline)
            if prior_map is not None:
                from pipelines.multisession import log_prior_map

                log_prior_map(logger.rr, pipeline, prior_map)
            # a recording inside OUT_DIR is complete within OUT_DIR.partial; one outside keeps its partial name
            logger.close(complete=complete or _staged(rrd, out_dir, staging) != Path(rrd or ""))
            logger = None
        why = f"stopped by {front.stop_signal} after {len(front.odom_poses)} of {len(sequence)} scans"
        earlier_partial = partial_path(out_dir)
        if complete and is_ours(earlier_partial):
            notes.append(f"removed {earlier_partial}, the partial results of an earlier interrupted run, now "
                         f"superseded by this complete run")
        final = publish(staging, out_dir, complete=complete, why=why)
    except BaseException:
        if logger is not None:
            logger.close(complete=False)
        remove_staging(staging)
        raise
    metrics["out_dir"] = str(final)
    metrics["notes"] = pipeline.notes + notes
    return metrics


def _published(path: Path | None, out_dir: Path, complete: bool, written: Path | None) -> Path | None:
    """Where a file written to ``written`` is once the run is published (inside OUT_DIR or OUT_DIR.partial)."""
    if path is None:
        return None
    if Path(written) != Path(path) and Path(written) != partial_file(path):  # staged inside OUT_DIR
        rel = Path(path).resolve().relative_to(out_dir.resolve())
        return (out_dir if complete else partial_path(out_dir)) / rel
    return Path(written)
