"""``python -m benchmarks.rerun_size``: bytes of the Rerun recording per scan, extrapolated to the demo.

Simulating the demo's whole 2 km (1916 scans) is slow and memory-hungry (docs/results/rerun_size.md), so
this simulates the first ``--length`` metres of the same world with the same lidar (cached like the demo's
sequence), and replays them through the pipeline's own logger (``PipelineRerunLogger.log_scan_step``: scans,
sensor pose, keynodes, the odometry line every 5 keynodes) on the reference poses, keynodes every
``keynodes.spacing_m`` of travel as in a run. Loop edges and P-GAT decisions are not replayed (small next
to the scans). Three output settings in the same run, on the same scans:
- ``before``: the output defaults before decimation (every 5th scan and every keynode, 20000 points each);
- ``default``: today's ``OutputConfig`` (keynode scans and every n-th other scan, each subsampled);
- ``everything``: ``output.rerun_everything`` (every scan, every point).
The demo's size is extrapolated as (bytes per replayed scan) x 1916 scans: the same scan density, speed
and keynode spacing, so the same share of keynode scans. Target: the default under 40 MB.
Outputs in OUT: rerun_size.json and rerun_size.md.
"""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import numpy as np
import typer
from rich.console import Console

from benchmarks.common import machine_info

console = Console(stderr=True)
DEMO_SCANS = 1916  # scans of the demo's 2 km route (SimulationConfig defaults)
TARGET_MB = 40.0
BEFORE = {"rerun_scan_every": 5, "rerun_scan_points": 20000, "rerun_keynode_points": 20000}


def settings() -> dict[str, dict]:
    return {"before": BEFORE, "default": {}, "everything": {"rerun_everything": True}}


def replay(seq, n: int, config, rrd: Path) -> dict:
    """Log the first n scans of ``seq`` as the pipeline does; returns scans, keynodes, bytes, seconds."""
    from pgat_slam.keynodes import KeynodeSelector
    from pipelines.rerun_log import COLORS, PipelineRerunLogger

    front = SimpleNamespace(odom_poses=[], keynode_scans=[])
    pipeline = SimpleNamespace(front=front, backends=[])
    selector = KeynodeSelector(config.keynodes)
    logger = PipelineRerunLogger(rrd, spawn=False, config=config)
    t0 = time.perf_counter()
    for i in range(n):
        pose = np.asarray(seq.gt_poses[i])
        points = seq[i][0]
        front.odom_poses.append(pose)
        is_keynode = selector.update(pose)
        if is_keynode:
            front.keynode_scans.append(i)
        logger.log_scan_step(pipeline, i, pose, points, is_keynode)
    logger.rr.log_trajectory("odometry", np.asarray(front.odom_poses), COLORS["odometry"])
    logger.close()
    return {"scans": n, "keynodes": len(front.keynode_scans), "bytes": rrd.stat().st_size,
            "seconds": time.perf_counter() - t0}


def run_size(out: Path, length: float, cache: Path | None) -> dict:
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.io.poses import write_json_atomic, write_text_atomic
    from pgat_slam.config import SimulationConfig
    from pipelines.demo import demo_config, simulated_sequence

    sim = SimulationConfig()  # the default world, where the study was made
    sim.route.length = length
    t0 = time.perf_counter()
    seq = open_sequence(simulated_sequence(sim, cache, progress=False))
    sim_s = time.perf_counter() - t0
    n = len(seq)
    points = float(np.mean([len(seq[i][0]) for i in range(0, n, max(1, n // 20))]))
    rows = []
    for name, fields in settings().items():
        cfg = demo_config(sim)
        cfg.output = cfg.output.model_copy(update=fields)
        r = replay(seq, n, cfg, Path(out) / f"{name}.rrd")
        r |= {"setting": name, "output": {k: getattr(cfg.output, k) for k in
                                         ("rerun_scan_every", "rerun_scan_points", "rerun_keynode_points",
                                          "rerun_everything")},
              "bytes_per_scan": r["bytes"] / r["scans"], "demo_mb": r["bytes"] / r["scans"] * DEMO_SCANS / 1e6}
        (Path(out) / f"{name}.rrd").unlink()  # the sizes are the result; the recordings are not kept
        rows.append(r)
        console.print(f"{name:<10} {r['scans']} scans ({r['keynodes']} keynodes): {r['bytes'] / 1e6:.1f} MB, "
                      f"{r['bytes_per_scan'] / 1e3:.1f} kB/scan -> demo ({DEMO_SCANS} scans) ~{r['demo_mb']:.0f} MB",
                      highlight=False)
    default = next(r for r in rows if r["setting"] == "default")
    report = {"machine": machine_info(), "route_m": length, "scans": n, "mean_points_per_scan": points,
              "simulate_s": sim_s, "demo_scans": DEMO_SCANS, "rows": rows, "target_mb": TARGET_MB,
              "default_demo_mb": default["demo_mb"], "target_met": default["demo_mb"] <= TARGET_MB}
    write_json_atomic(Path(out) / "rerun_size.json", report)
    write_text_atomic(Path(out) / "rerun_size.md", to_markdown(report))
    return report


def to_markdown(report: dict) -> str:
    m = report["machine"]
    lines = ["# Rerun recording size", "",
             f"{m['date']}; commit {m['git_commit']}. The demo world's first {report['route_m']:.0f} m "
             f"({report['scans']} scans, {report['mean_points_per_scan']:.0f} points per scan on average) replayed "
             f"through the pipeline's logger; the demo ({report['demo_scans']} scans) extrapolated per scan.", "",
             "| setting | every n-th scan | points / scan | points / keynode scan | keynodes | MB | kB / scan | "
             "demo, extrapolated [MB] |", "|---|---|---|---|---|---|---|---|"]
    for r in report["rows"]:
        o = r["output"]
        every, pts, kpts = (1, "all", "all") if o["rerun_everything"] else (
            o["rerun_scan_every"], o["rerun_scan_points"] or "all", o["rerun_keynode_points"] or "all")
        lines.append(f"| {r['setting']} | {every} | {pts} | {kpts} | {r['keynodes']} | {r['bytes'] / 1e6:.1f} | "
                     f"{r['bytes_per_scan'] / 1e3:.1f} | {r['demo_mb']:.0f} |")
    lines += ["", f"Target: the default under {report['target_mb']:.0f} MB for the demo: "
              f"{'met' if report['target_met'] else 'NOT met'} ({report['default_demo_mb']:.0f} MB).", ""]
    return "\n".join(lines)


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main(
    out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder"),
    length: float = typer.Option(150.0, min=20.0, help="metres of the demo route to simulate and replay"),
    cache: Optional[Path] = typer.Option(None, help="simulation cache folder (default: the demo's)"),
) -> None:
    """Size of the Rerun recording per scan under the output settings, extrapolated to the demo."""
    out.mkdir(parents=True, exist_ok=True)
    report = run_size(out, length, cache)
    console.print(f"default recording for the demo: ~{report['default_demo_mb']:.0f} MB (target <= {TARGET_MB:.0f} MB): "
                  f"{'met' if report['target_met'] else 'NOT met'}; wrote {out / 'rerun_size.md'}", highlight=False)


if __name__ == "__main__":
    app()
