"""``python -m benchmarks.odometry_sensitivity SEQUENCE [--config C] [--gt G]``: does the odometry's result
survive a change of the input that no sensor could tell apart?

Runs the odometry alone (``benchmarks.odometry_trace.trace``: the pipeline's front end with the config's
``odometry`` section) on the sequence as it is and on ``--replicas`` copies whose points are each moved by
Gaussian noise of ``--noise-mm`` (0.1 mm by default, far below any LiDAR's range noise; each replica its own
seed), and reports ATE and the largest rotation error of every run (``--kiss-slam-python``: KISS-SLAM's ATE on
every copy too, with the development suite's config for ``--sensor``; ``--bare-kiss-icp``: KISS-ICP alone with
the same settings). A sequence whose numbers change by metres
under it sits on a knife edge (a bifurcation of the registration, e.g. a street whose walls leave the forward
motion barely constrained): one run of it, or one machine's floating-point rounding, is no measurement,
and a development-suite row on it should be read with the replicas' spread. The copies are made in memory;
nothing is written next to the sequence. Outputs in OUT: odometry_sensitivity.json and .md.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console

from benchmarks.common import Perturbed, machine_info, one_line_errors, run_worker

console = Console(stderr=True)
app = typer.Typer(add_completion=False)


def summarise(rows: list[dict]) -> dict:
    """One trace (benchmarks.odometry_trace) -> ATE, largest rotation error and failures."""
    rot = [r["rot_err"] for r in rows if "rot_err" in r]
    return {"ate_m": rows[-1].get("ate_m"), "max_rot_deg": max(rot) if rot else None,
            "failures": int(sum(r["failed"] for r in rows)), "scans": len(rows)}


def worker_ate(spec: dict, gt: np.ndarray, python: str | None = None) -> float:
    """ATE against ``gt`` of a benchmark worker (benchmarks.common: "kiss_slam", "kiss_icp") run on ``spec``."""
    import tempfile

    from benchmarks.run import _trajectory

    with tempfile.TemporaryDirectory(prefix="pgat-sensitivity-") as tmp:
        spec = {**spec, "poses_out": str(Path(tmp) / "poses.npy")}
        run_worker(spec, python=python)
        poses = np.load(spec["poses_out"])
    return float(_trajectory(np.asarray(gt)[: len(poses)], poses)["ate_m"])


def baseline_specs(config, kiss_slam_python: str | None, sensor: str, bare_kiss_icp: bool) -> dict[str, tuple[dict, str | None]]:
    """Column -> (worker spec without its sequence, interpreter) of the baselines run on every copy."""
    from pipelines.slam import MIN_SCAN_POINTS

    specs = {}
    if kiss_slam_python is not None:
        from benchmarks.suite import kiss_slam_config

        specs["kiss_slam_ate_m"] = ({"worker": "kiss_slam", "kiss_slam_config": kiss_slam_config(sensor)}, kiss_slam_python)
    if bare_kiss_icp:  # KISS-ICP alone with the same settings: is a difference the wrapper's or KISS-ICP's own?
        specs["bare_kiss_icp_ate_m"] = ({"worker": "kiss_icp", "kiss_config": config.odometry.to_kiss().model_dump(),
                                         "min_scan_points": MIN_SCAN_POINTS}, None)
    return specs


def sensitivity(sequence, config, replicas: int, noise_m: float, max_scans: int | None = None,
                source: dict | None = None, baselines: dict[str, tuple[dict, str | None]] | None = None) -> dict:
    """Every copy through the odometry and, with ``source`` ({"sequence", "gt"}: the paths the workers open), through
    each of ``baselines`` (``baseline_specs``)."""
    from benchmarks.odometry_trace import trace

    baselines = baselines or {}
    runs = []
    for k in range(replicas + 1):
        noise = 0.0 if k == 0 else noise_m
        seq = sequence if k == 0 else Perturbed(sequence, noise_m, seed=k)
        console.log(f"run {k + 1}/{replicas + 1}: " + ("the sequence as it is" if k == 0 else f"noise seed {k}"))
        cpu0 = time.process_time()  # this process's CPU, every thread: the registrations (and reading the scans)
        run = {"replica": k, "noise_mm": noise * 1e3, **summarise(trace(seq, config, max_scans))}
        run["cpu_ms_per_scan"] = 1e3 * (time.process_time() - cpu0) / max(run["scans"], 1)
        for column, (spec, python) in baselines.items():
            run[column] = worker_ate({**spec, **source, "max_scans": max_scans, "noise_m": noise, "noise_seed": k},
                                     sequence.gt_poses, python)
        runs.append(run)
    ate = [r["ate_m"] for r in runs if r["ate_m"] is not None]
    rot = [r["max_rot_deg"] for r in runs if r["max_rot_deg"] is not None]
    spread = {"ate_m_min": min(ate), "ate_m_max": max(ate), "max_rot_deg_min": min(rot), "max_rot_deg_max": max(rot)} if ate else {}
    for column in baselines:
        spread |= {f"{column}_min": min(r[column] for r in runs), f"{column}_max": max(r[column] for r in runs)}
    return {"runs": runs, "spread": spread}


def to_markdown(report: dict) -> str:
    m = report["machine"]
    lines = [f"# Odometry sensitivity: {report['sequence']}", "",
             f"`{report['command']}`: {m['date']}; {m['cpu']}, {m['logical_cores']} logical cores; load average "
             f"{m['load_average_1_5_15']} at the start; commit {m['git_commit']}. Config: {report['config'] or 'default'}. Each replica moves every point by "
             f"N(0, {report['noise_mm']:g} mm) per coordinate (its own seed).", "",
             "| run | noise [mm] | ATE [m] | largest rotation error [deg] | failed registrations | CPU ms / scan | "
             "KISS-SLAM ATE [m] | KISS-ICP alone ATE [m] |", "|---|---|---|---|---|---|---|---|"]
    for r in report["runs"]:
        ate = "-" if r["ate_m"] is None else f"{r['ate_m']:.2f}"
        rot = "-" if r["max_rot_deg"] is None else f"{r['max_rot_deg']:.1f}"
        ks = f"{r['kiss_slam_ate_m']:.2f}" if "kiss_slam_ate_m" in r else "-"
        bk = f"{r['bare_kiss_icp_ate_m']:.2f}" if "bare_kiss_icp_ate_m" in r else "-"
        cpu = f"{r['cpu_ms_per_scan']:.0f}" if "cpu_ms_per_scan" in r else "-"
        lines.append(f"| {'as recorded' if r['replica'] == 0 else 'replica ' + str(r['replica'])} | {r['noise_mm']:g} | "
                     f"{ate} | {rot} | {r['failures']} | {cpu} | {ks} | {bk} |")
    s = report["spread"]
    if s:
        lines += ["", f"ATE {s['ate_m_min']:.2f}-{s['ate_m_max']:.2f} m, largest rotation error "
                      f"{s['max_rot_deg_min']:.1f}-{s['max_rot_deg_max']:.1f} deg over the runs"
                  + (f"; KISS-SLAM {s['kiss_slam_ate_m_min']:.2f}-{s['kiss_slam_ate_m_max']:.2f} m" if "kiss_slam_ate_m_min" in s else "")
                  + (f"; KISS-ICP alone {s['bare_kiss_icp_ate_m_min']:.2f}-{s['bare_kiss_icp_ate_m_max']:.2f} m"
                     if "bare_kiss_icp_ate_m_min" in s else "") + "."]
    return "\n".join(lines) + "\n"


@app.command()
@one_line_errors
def main(sequence: Path = typer.Argument(..., help="a sequence folder pgat-slam run reads"),
         config: Optional[Path] = typer.Option(None, "--config", help="pgat-slam config (its odometry section)"),
         gt: Optional[Path] = typer.Option(None, "--gt", help="reference poses (default: those beside the scans)"),
         replicas: int = typer.Option(3, min=1, help="perturbed copies"),
         noise_mm: float = typer.Option(0.1, min=0.0, help="standard deviation of the noise per coordinate, mm"),
         max_scans: Optional[int] = typer.Option(None, "--max-scans", min=1),
         kiss_slam_python: Optional[str] = typer.Option(None, help="also run KISS-SLAM on every copy with this "
                                                        "interpreter (kiss_slam installed)", envvar="KISS_SLAM_PYTHON"),
         sensor: str = typer.Option("hdl64_car", help="sensor class of KISS-SLAM's config (benchmarks.suite)"),
         bare_kiss_icp: bool = typer.Option(False, "--bare-kiss-icp", help="also run KISS-ICP alone on every copy"),
         out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o")):
    """The odometry on a sequence and on copies moved by sub-millimetre noise: ATE and rotation error of each."""
    import json
    import sys

    from pgat_slam.config import load_config
    from pgat_slam.io.datasets import open_sequence

    seq, cfg = open_sequence(sequence, gt=gt), load_config(config)
    if seq.gt_poses is None:
        raise typer.BadParameter(f"{sequence}: no reference poses (pass --gt)")
    report = {"sequence": sequence.name, "config": None if config is None else str(config), "noise_mm": noise_mm,
              "command": "python -m benchmarks.odometry_sensitivity " + " ".join(sys.argv[1:]), "machine": machine_info(),
              **sensitivity(seq, cfg, replicas, noise_mm * 1e-3, max_scans,
                            {"sequence": str(sequence), "gt": None if gt is None else str(gt)},
                            baseline_specs(cfg, kiss_slam_python, sensor, bare_kiss_icp))}
    out.mkdir(parents=True, exist_ok=True)
    stem = f"odometry_sensitivity_{sequence.name}"
    (out / f"{stem}.json").write_text(json.dumps(report, indent=2))
    (out / f"{stem}.md").write_text(to_markdown(report))
    console.print(to_markdown(report))


if __name__ == "__main__":
    app()
