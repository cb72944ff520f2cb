"""``python -m benchmarks.run``: pgat-slam side by side with what users would run instead, on one sequence.

Variants, each run in a fresh interpreter (so peak RSS never mixes) and alternated A B C D A B C D ...:
    kiss-icp              KissICP.register_frame over the scans, nothing else (the speed baseline)
    pgat-slam/descriptor  the full pipeline with the descriptor detector
    pgat-slam/pgat        the full pipeline with P-GAT (the shipped checkpoint, or --pgat-random: an
                          untrained small model with a low min_probability, for timing only)
    kiss-slam             KISS-SLAM's scan loop with our odometry settings (where kiss_slam is installed), or
                          with --kiss-slam-class the development suite's KISS-SLAM settings of a sensor class
                          (its defaults; hand-held walks: max_range 40 m, local maps every 10 m, no deskew)
Speed is reported as FPS and as the ratio to kiss-icp measured in the same invocation; absolute numbers
depend on the machine and its load (recorded in the results). Outputs in OUT: bench_<seq>.json, .md and
bench_<seq>_stages.png (where pgat-slam's time goes).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

# `_trajectory` and `kiss_slam_closure_truth` live in benchmarks.common, so that benchmarks.suite can import them
# without importing this module (which imports benchmarks.suite); the names stay importable from here too.
from benchmarks.common import (
    WorkerError,
    _trajectory,
    can_import,
    kiss_slam_closure_truth,
    machine_info,
    rss_mb,
    run_worker,
    sensor_rate_hz,
)
from pgat_slam.place.detectors import available_detectors, why_unavailable

console = Console(stderr=True)
DETECTOR_VARIANTS = tuple(d for d in available_detectors() if d != "none")  # pgat-slam, one per loop detector
VARIANTS = ("kiss-icp", *DETECTOR_VARIANTS, "kiss-slam")
STAGES = ("reading", "odometry", "keynode", "descriptor", "detection", "verification", "graph", "logging")
PGAT_RANDOM_MIN_PROBABILITY = 0.55  # an untrained model's probabilities sit around 0.5
QUICK_MAX_SCANS = 150  # --quick: one repeat over the first scans only


# -- the pgat-slam worker (runs in its own process, see benchmarks.common) -------------------------------
def _random_pgat_backend(cfg, min_probability: float):
    """A P-GAT back end around a randomly initialised small model (timing only: its loops mean nothing)."""
    import torch

    from pgat_slam.graph import PoseGraph
    from pgat_slam.loop_closer import LoopCloser
    from pgat_slam.place.model import PGAT, PGATConfig
    from pgat_slam.place.pgat_detector import PGATDetector
    from pipelines.slam import BackEnd

    d = cfg.detector
    if d.pgat.threads > 0:
        torch.set_num_threads(d.pgat.threads)  # as PGATDetector.from_config does
    torch.manual_seed(0)
    model = PGAT(PGATConfig.small(descriptor_dim=cfg.descriptor.dim))
    cfg = cfg.model_copy(deep=True)
    cfg.detector.name = "pgat"
    cfg.detector.pgat.min_probability = min_probability
    detector = PGATDetector.from_config(cfg, model=model)
    return BackEnd("pgat", LoopCloser(cfg, detector=detector), PoseGraph(cfg.graph))


def _time_forward(model) -> list[float]:
    """Accumulate the wall time of every forward pass of ``model`` into the returned one-element list."""
    total, start = [0.0], [0.0]
    model.register_forward_pre_hook(lambda m, args: start.__setitem__(0, time.perf_counter()))
    model.register_forward_hook(lambda m, args, out: total.__setitem__(0, total[0] + time.perf_counter() - start[0]))
    return total


def pgat_slam_worker(spec: dict) -> dict:
    """One pipeline run with one back end; returns wall time, stage timings, memory and loop statistics."""
    from benchmarks.common import children_peak_rss_mb, cpu_s, open_spec_sequence, peak_rss_mb
    from pgat_slam.assessment import evaluate
    from pgat_slam.config import Config
    from pipelines.slam import SlamPipeline

    seq, n = open_spec_sequence(spec)
    cfg = Config.model_validate(spec["config"])
    name = spec["detector"]
    pipeline = SlamPipeline(seq, cfg, [] if spec.get("pgat_random") else [name], progress=False)
    if spec.get("pgat_random"):
        pipeline.backends = [_random_pgat_backend(cfg, spec["min_probability"])]
    backend = pipeline.backends[0]
    forward = None
    if name == "pgat":
        forward = _time_forward(backend.closer.detector.model)
    tmp = None
    if spec.get("rerun"):
        from pipelines.rerun_log import PipelineRerunLogger

        tmp = tempfile.TemporaryDirectory(prefix="pgat-bench-rrd-")
        pipeline.logger = PipelineRerunLogger(Path(tmp.name) / "bench.rrd", spawn=False, config=cfg)
    rss0 = rss_mb()
    t0, c0 = time.perf_counter(), cpu_s()
    pipeline.run(max_scans=n)  # returns once its odometry process has ended: its CPU time is counted
    wall, cpu = time.perf_counter() - t0, cpu_s() - c0
    if pipeline.logger is not None:
        pipeline.logger.close()
        tmp.cleanup()
    front = pipeline.front
    poses = front.scan_poses([backend.graph.pose(k) for k in range(len(front.keynode_scans))])
    np.save(spec["poses_out"], poses)
    loops = evaluate(pipeline.result(), {})["loops"].get(name, {})
    stages = {s: float(front.timings.get(s, 0.0)) for s in ("reading", "odometry", "keynode", "logging")}
    stages |= {s: float(t) for s, t in backend.timings.items()}
    if front.odometry_process == "child":  # registration overlaps the stages here; the wait for it does not
        stages["odometry_wait"] = float(front.timings.get("odometry_wait", 0.0))
    if forward is not None:
        stages["pgat_forward"] = forward[0]
    # the odometry process has ended (pipeline.run waits for it): its peak is counted with this process's
    return {"scans": n, "wall_s": wall, "cpu_s": cpu, "rss_start_mb": rss0, "peak_rss_mb": peak_rss_mb() + children_peak_rss_mb(),
            "keynodes": len(front.keynode_scans), "stages_s": stages, "loops": loops}


# -- the parent: specs, alternation, evaluation, report ---------------------------------------------------
def _resolve(sequence: Path | None, config: Path | None, quick: bool):
    """(sequence folder, pipeline Config) for the given folder or the (tiny with --quick) demo world."""
    from pgat_slam.config import SimulationConfig, load_config

    if sequence is not None:
        return Path(sequence), load_config(config)
    from pipelines.demo import demo_config, simulated_sequence

    sim = SimulationConfig.tiny() if quick else SimulationConfig()
    path = simulated_sequence(sim, progress=True)
    return path, load_config(config) if config is not None else demo_config(sim)


def kiss_slam_settings(cfg, splitting_m: float = 100.0, sensor_class: str | None = None) -> dict:
    """KISS-SLAM's config: with our odometry settings (max_range, deskew, voxel size, thresholds) and its own
    local maps every ``splitting_m``; or, with ``sensor_class``, the development suite's KISS-SLAM settings of that
    class (``benchmarks.suite.kiss_slam_config``: its defaults; hand-held walks as issue 12's table ran it)."""
    if sensor_class is not None:
        from benchmarks.suite import KISS_SLAM_SETTINGS, kiss_slam_config

        if sensor_class not in KISS_SLAM_SETTINGS:
            raise ValueError(f"unknown --kiss-slam-class {sensor_class!r}; choose from {', '.join(KISS_SLAM_SETTINGS)}")
        return kiss_slam_config(sensor_class)
    kiss = cfg.odometry.to_kiss().model_dump()
    return {"odometry": {"preprocessing": kiss["data"], "registration": kiss["registration"],
                         "mapping": kiss["mapping"], "adaptive_threshold": kiss["adaptive_threshold"]},
            "local_mapper": {"splitting_distance": splitting_m},
            "occupancy_mapper": {"max_range": kiss["data"]["max_range"]}}


def run_benchmark(
    out: Path,
    sequence: Path | None = None,
    gt: Path | None = None,
    config: Path | None = None,
    repeats: int = 3,
    quick: bool = False,
    variants: tuple[str, ...] = VARIANTS,
    pgat_random: bool = False,
    kiss_slam_python: str | None = None,
    kiss_slam_splitting_m: float = 100.0,
    max_scans: int | None = None,
    rerun: bool = False,
    kiss_slam_class: str | None = None,
) -> dict:
    """Run the variants ``repeats`` times in alternation and write bench_<seq>.json/.md/_stages.png to OUT.

    ``quick``: one repeat over the first QUICK_MAX_SCANS scans (or ``max_scans``), on the tiny simulated world
    when no sequence is given. ``kiss_slam_class``: run KISS-SLAM as the development suite does for that sensor
    class (``benchmarks.suite.kiss_slam_config``) instead of with our odometry settings.
    """
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.io.poses import write_json_atomic, write_text_atomic
    from pipelines.slam import MIN_SCAN_POINTS

    if repeats < 1:
        raise ValueError(f"--repeats must be at least 1, got {repeats}")
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(sorted(unknown))}; choose from {', '.join(VARIANTS)}")
    if max_scans is not None and max_scans < 3:
        raise ValueError(f"--max-scans must be at least 3, got {max_scans}")
    if quick:
        repeats, max_scans = 1, max_scans or QUICK_MAX_SCANS
    machine = machine_info()  # load average before anything runs
    kiss_cfg = kiss_slam_settings(None, sensor_class=kiss_slam_class) if kiss_slam_class else None  # checked first
    path, cfg = _resolve(sequence, config, quick)
    kiss_cfg = kiss_cfg or kiss_slam_settings(cfg, kiss_slam_splitting_m)
    seq = open_sequence(path, gt=gt)
    n = len(seq) if max_scans is None else min(max_scans, len(seq))
    times = None if seq.times is None else np.asarray(seq.times)[:n]
    rate = sensor_rate_hz(times)
    gt_poses = None if seq.gt_poses is None else np.asarray(seq.gt_poses)[:n]

    tmp = tempfile.TemporaryDirectory(prefix="pgat-bench-")
    base = {"sequence": str(path), "gt": None if gt is None else str(gt), "max_scans": n}
    specs: dict[str, dict] = {}
    notes: list[str] = []
    if "kiss-icp" in variants:
        specs["kiss-icp"] = {**base, "worker": "kiss_icp", "kiss_config": cfg.odometry.to_kiss().model_dump(),
                             "min_scan_points": MIN_SCAN_POINTS}
    for name in DETECTOR_VARIANTS:
        if name not in variants:
            continue
        spec = {**base, "worker": "pgat_slam", "config": cfg.model_dump(mode="json"), "detector": name, "rerun": rerun}
        if name == "pgat" and pgat_random:
            spec |= {"pgat_random": True, "min_probability": PGAT_RANDOM_MIN_PROBABILITY}
        elif (why := why_unavailable(name, cfg)) is not None:
            notes.append(f"pgat-slam/{name} skipped: {why}" + (" (pass --pgat-random to time an untrained model)"
                                                              if name == "pgat" else ""))
            continue
        specs[f"pgat-slam/{name}" + (" (untrained)" if name == "pgat" and pgat_random else "")] = spec
    if "kiss-slam" in variants:
        python = kiss_slam_python or sys.executable
        if can_import(python, "kiss_slam"):
            specs["kiss-slam"] = {**base, "worker": "kiss_slam", "python": python, "kiss_slam_config": kiss_cfg}
        else:
            notes.append(f"kiss-slam skipped: {python} cannot import kiss_slam (pip install kiss-slam, best in its own "
                         "virtual environment: it pins numpy<2.3 and typer<0.26; then pass --kiss-slam-python)")
    for note in notes:
        console.print(f"[yellow]{note}[/]", highlight=False)
    if not specs:
        raise ValueError("no variant left to run")

    runs: dict[str, list[dict]] = {name: [] for name in specs}
    for r in range(repeats):
        for k, (name, spec) in enumerate(specs.items()):
            spec["poses_out"] = str(Path(tmp.name) / f"poses_{k}_{r}.npy")
            try:
                result = run_worker(spec, python=spec.get("python"))
            except WorkerError as e:
                notes.append(f"{name} failed in repeat {r + 1}: {str(e).splitlines()[-1]}")
                console.print(f"[red]{notes[-1]}[/]", highlight=False)
                continue
            result["fps"] = result["scans"] / result["wall_s"]
            result["poses"] = np.load(spec["poses_out"])
            runs[name].append(result)
            console.print(f"repeat {r + 1}/{repeats}  {name:<32} {result['fps']:7.1f} scans/s  "
                          f"peak RSS {result['peak_rss_mb']:6.0f} MB", highlight=False)

    report = _report(seq.name, path, n, rate, machine, runs, gt_poses, cfg, repeats, notes, rerun)
    if "kiss-slam" in specs:
        report["definitions"]["kiss-slam"] = (
            f"kiss-slam with the development suite's settings of the {kiss_slam_class} class"
            if kiss_slam_class else f"kiss-slam with pgat-slam's odometry settings, local maps every "
            f"{kiss_slam_splitting_m:g} m") + ": " + json.dumps(specs["kiss-slam"]["kiss_slam_config"])
    tmp.cleanup()
    out = Path(out)
    stem = out / f"bench_{seq.name}"
    write_json_atomic(stem.with_suffix(".json"), report)
    write_text_atomic(stem.with_suffix(".md"), to_markdown(report))
    if report["stages"]:
        plot_stages(report["stages"], stem.parent / f"{stem.name}_stages.png", seq.name)
    report["files"] = [str(stem.with_suffix(".json")), str(stem.with_suffix(".md"))] + (
        [str(stem.parent / f"{stem.name}_stages.png")] if report["stages"] else [])
    return report


def _report(seq_name, path, n, rate, machine, runs, gt, cfg, repeats, notes, rerun) -> dict:
    rows: dict[str, dict] = {}
    baseline = None
    for name, results in runs.items():
        if not results:
            continue
        fps = [r["fps"] for r in results]
        last = results[-1]
        row = {"fps_median": float(np.median(fps)), "fps_runs": fps, "realtime_factor": float(np.median(fps)) / rate,
               "cpu_ms_per_scan": float(np.median([r["cpu_s"] for r in results])) * 1e3 / n
               if all("cpu_s" in r for r in results) else None,
               "peak_rss_mb": max(r["peak_rss_mb"] for r in results),
               "rss_growth_mb": max(r["peak_rss_mb"] - r["rss_start_mb"] for r in results),
               "trajectory": _trajectory(gt, last["poses"])}
        if "loops" in last:
            row["loops"] = last["loops"]
            row["keynodes"] = last["keynodes"]
        elif "closures" in last:
            row["loops"] = (kiss_slam_closure_truth(last["closures"], gt)
                            if gt is not None else {"kept": len(last["closures"])})
            row["local_maps"] = last["local_maps"]
        rows[name] = row
        if name == "kiss-icp":
            baseline = row["fps_median"]
    for row in rows.values():
        row["fps_ratio_to_kiss_icp"] = row["fps_median"] / baseline if baseline else None

    stages = {}
    for name, results in runs.items():
        if results and "stages_s" in results[0]:
            keys = set().union(*(r["stages_s"] for r in results))
            per = {k: float(np.median([r["stages_s"].get(k, 0.0) for r in results])) * 1e3 / n for k in keys}
            wall = float(np.median([r["wall_s"] for r in results])) * 1e3 / n
            serial = [s for s in STAGES if not ("odometry_wait" in per and s == "odometry")] + ["odometry_wait"]
            per["other"] = max(wall - sum(per.get(s, 0.0) for s in serial), 0.0)
            per["total"] = wall
            stages[name] = per  # ms per scan
    return {"sequence": seq_name, "path": str(path), "scans": n, "sensor_rate_hz": rate, "repeats": repeats,
            "machine": machine, "variants": rows, "stages": stages, "stage_unit": "ms per scan (median over repeats)",
            "rerun_logging": rerun, "notes": notes,
            "definitions": {
                "fps": "scans / wall time of the scan loop (reading included, interpreter start and imports excluded)",
                "realtime_factor": "fps / sensor rate (>1: faster than the sensor)",
                "cpu_ms_per_scan": "CPU time (user + system, every thread, the odometry process included) of the scan "
                                   "loop / scans: what the variant costs the machine, whatever the cores",
                "peak_rss_mb": "peak resident memory of the variant's own process (imports included), plus its odometry "
                               "process's where it has one (odometry.process)",
                "rss_growth_mb": "peak RSS minus RSS just before the scan loop",
                "ate_m": "kiss-icp's absolute_trajectory_error (SE(3)-aligned RMSE) against the reference",
                "loops": ("closures kept in the graph (pgat-slam: between keynodes; kiss-slam: between local "
                          "maps); true when the measured relative pose agrees with the reference within 1 m "
                          "and 3 deg, false otherwise"),
            }}


def _f(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def summary_rows(report: dict) -> list[list[str]]:
    rows = []
    for name, r in report["variants"].items():
        t, loops = r["trajectory"], r.get("loops", {})
        rows.append([name, _f(r["fps_median"], ".1f"), _f(r["fps_ratio_to_kiss_icp"], ".2f") + "x",
                     _f(r["realtime_factor"], ".2f"), _f(r.get("cpu_ms_per_scan"), ".0f"), _f(r["peak_rss_mb"], ".0f"),
                     _f(r["rss_growth_mb"], ".0f"),
                     _f(t.get("ate_m")), _f(t.get("rpe_trans_m")), _f(t.get("rpe_trans_pct")),
                     "/".join(_f(loops.get(k), "d") for k in ("kept", "true", "false")) if loops else "-"])
    return rows


SUMMARY_COLUMNS = ("variant", "scans/s", "vs KISS-ICP", "real-time x", "CPU ms/scan", "peak RSS [MB]",
                   "RSS growth [MB]", "ATE [m]", "RPE@10m [m]", "RPE [%]", "loops kept/true/false")
STAGE_ORDER = (*STAGES, "other")
OPTIONAL_STAGES = {"odometry_wait": "  waiting for the odometry (its own process)",
                   "pgat_forward": "  of which P-GAT forward"}  # rows shown only where a variant has them


def stage_rows(report: dict) -> list[list[str]]:
    names = list(report["stages"])
    rows = []
    order = list(STAGE_ORDER)
    order.insert(order.index("odometry") + 1, "odometry_wait")
    for stage in (*order, "pgat_forward", "total"):
        vals = [report["stages"][n].get(stage) for n in names]
        if stage in OPTIONAL_STAGES and all(v is None for v in vals):
            continue
        rows.append([OPTIONAL_STAGES.get(stage, stage)] + [_f(v, ".2f") for v in vals])
    return rows


def to_markdown(report: dict) -> str:
    m = report["machine"]

    def table(header, rows):
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])

    parts = [f"# Benchmark: {report['sequence']}", "",
             f"{report['scans']} scans at {report['sensor_rate_hz']:.1f} Hz, {report['repeats']} repeat(s) per variant, "
             f"alternated. {m['date']}; {m['cpu']}, {m['logical_cores']} logical cores; load average at start "
             f"{', '.join(map(str, m['load_average_1_5_15']))} (1/5/15 min); commit {m['git_commit']}.", "",
             "Speed claims are the ratios to KISS-ICP measured in this same invocation; absolute scans/s depend on "
             "the machine and its load.", "", table(SUMMARY_COLUMNS, summary_rows(report)), ""]
    if report["stages"]:
        parts += ["## Where pgat-slam's time goes (ms per scan)", "",
                  table(["stage", *report["stages"]], stage_rows(report)), "",
                  "Rerun logging " + ("on." if report["rerun_logging"] else "off (pass --rerun to include it).")
                  + (" The odometry ran in its own process (`odometry.process`), beside everything else: its "
                     "registration time overlaps the other stages, and only the wait for it adds to the total."
                     if any("odometry_wait" in v for v in report["stages"].values()) else ""), ""]
    if report["notes"]:
        parts += ["## Notes", ""] + [f"- {n}" for n in report["notes"]] + [""]
    parts += ["## Definitions", ""] + [f"- **{k}**: {v}" for k, v in report["definitions"].items()] + [""]
    return "\n".join(parts)


def plot_stages(stages: dict[str, dict], path: Path, title: str) -> None:
    """Horizontal stacked bars: ms per scan by stage, one bar per pgat-slam variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(stages)
    parts = [s for s in STAGE_ORDER if any(stages[n].get(s, 0.0) > 0 for n in names)]
    if any("pgat_forward" in stages[n] for n in names):  # split detection into the P-GAT forward and the rest
        i = parts.index("detection") if "detection" in parts else len(parts)
        parts[i:i + 1] = ["detection: P-GAT forward", "detection: rest"]

    def value(n: str, part: str) -> float:
        s = stages[n]
        if part == "detection: P-GAT forward":
            return s.get("pgat_forward", 0.0)
        if part == "detection: rest":
            return s.get("detection", 0.0) - s.get("pgat_forward", 0.0)
        return s.get(part, 0.0)

    fig, ax = plt.subplots(figsize=(9, 1.2 + 0.8 * len(names)))
    left = np.zeros(len(names))
    colors = plt.get_cmap("tab10")
    for k, part in enumerate(parts):
        widths = np.array([value(n, part) for n in names])
        ax.barh(names, widths, left=left, color=colors(k % 10), label=part)
        left += widths
    ax.set_xlabel("ms per scan")
    ax.set_title(f"{title}: pgat-slam time by stage")
    ax.invert_yaxis()
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.25 - 0.05 * len(names)), ncol=4, fontsize=8, frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def print_report(report: dict) -> None:
    out = Console(width=180)
    m = report["machine"]
    table = Table(title=f"{report['sequence']}: {report['scans']} scans @ {report['sensor_rate_hz']:.1f} Hz, "
                  f"{report['repeats']} repeat(s); load {m['load_average_1_5_15'][0]} on {m['logical_cores']} cores")
    for col in SUMMARY_COLUMNS:
        table.add_column(col, justify="left" if col == "variant" else "right")
    for row in summary_rows(report):
        table.add_row(*row)
    out.print(table)
    if report["stages"]:
        st = Table(title="pgat-slam: ms per scan by stage")
        for col in ("stage", *report["stages"]):
            st.add_column(col, justify="left" if col == "stage" else "right")
        for row in stage_rows(report):
            st.add_row(*row)
        out.print(st)
    for note in report["notes"]:
        console.print(f"[yellow]{note}[/]", highlight=False)
    for f in report.get("files", []):
        console.print(f"wrote {f}", highlight=False)


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main(
    sequence: Optional[Path] = typer.Option(None, help="a sequence folder (default: the simulated demo world)"),
    gt: Optional[Path] = typer.Option(None, help="reference poses (KITTI 3x4 or TUM)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="pgat-slam YAML configuration"),
    repeats: int = typer.Option(3, help="runs per variant, alternated"),
    quick: bool = typer.Option(False, "--quick", help=f"one repeat of the first {QUICK_MAX_SCANS} scans (unless --max-scans); "
                               "the tiny simulated world unless --sequence"),
    out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder"),
    variants: str = typer.Option(",".join(VARIANTS), help=f"comma-separated subset of {', '.join(VARIANTS)}"),
    pgat_random: bool = typer.Option(False, "--pgat-random", help="time P-GAT with an untrained small model"),
    kiss_slam_python: Optional[str] = typer.Option(None, envvar="KISS_SLAM_PYTHON",
                                                   help="interpreter with kiss_slam installed (default: this one)"),
    kiss_slam_splitting: float = typer.Option(100.0, help="KISS-SLAM local map length, m (its default)"),
    max_scans: Optional[int] = typer.Option(None, help="use only the first N scans"),
    rerun: bool = typer.Option(False, "--rerun", help="include Rerun logging (to a temporary file) in pgat-slam's time"),
    kiss_slam_class: Optional[str] = typer.Option(None, help="run KISS-SLAM with the development suite's settings of "
                                                  "this sensor class (livox_handheld, ouster_keyframes, hdl64_car) "
                                                  "instead of our odometry settings; --kiss-slam-splitting is then unused"),
) -> None:
    """Speed, memory and drift of pgat-slam next to KISS-ICP and KISS-SLAM on one sequence."""
    try:
        report = run_benchmark(out, sequence, gt, config, repeats, quick,
                               tuple(v.strip() for v in variants.split(",") if v.strip()), pgat_random,
                               kiss_slam_python, kiss_slam_splitting, max_scans, rerun, kiss_slam_class)
    except (ValueError, FileNotFoundError) as e:
        console.print(f"[bold red]error:[/] {str(e).splitlines()[0]}", highlight=False)
        raise typer.Exit(code=2)
    print_report(report)


if __name__ == "__main__":
    app()
