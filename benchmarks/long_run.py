"""``python -m benchmarks.long_run``: a long simulated drive, memory and time per scan over the whole run.

The default world and lidar with a longer route (``--km``, default 5; the route keeps circling the town, so
places are revisited again and again), simulated once and cached like the demo's sequence. The pipeline
(``SlamPipeline`` with the demo's configuration and one back end, ``--detector``, default the descriptor
detector) runs in a fresh interpreter, so its peak RSS is its own; each scan's wall time and the RSS after it
are recorded, and at the end what the back end keeps per keynode (clouds, descriptors, FAISS, graph).
Targets (issue 15): peak RSS under 2 GB; time per scan flat, the median of the last tenth of the scans
within 1.2x of the first tenth's (the route circles the town, so on the full 5 km the last tenth drives the
streets of the first again); since a scan's cost depends on the place, the last tenth is also compared with
the same places on an earlier pass (``same_place_ratio``), which a shorter run (``--max-scans``) shows too.
Judged on the wall time from one scan's completion to the next (what a user waits per scan): with the
odometry in a child process (``odometry.process``, the default on more than one core) the work of a scan
runs in two processes at once, so no one process's CPU time is the scan's cost. Wall time also counts
waiting for a core, so run it on a quiet machine (the load average at the start is recorded). Peak memory:
this process's peak plus the odometry process's (an upper bound of the two together). Outputs in OUT:
long_run.json, long_run.md and long_run.png (time per scan and RSS over the run).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console

from benchmarks.common import children_peak_rss_mb, machine_info, peak_rss_mb, rss_mb, run_worker

console = Console(stderr=True)
TARGET_PEAK_MB, TARGET_FLAT = 2048.0, 1.2


def long_simulation(km: float, rate_hz: float | None = None):
    """The default world and lidar on a ``km`` route; ``rate_hz`` (default: the demo's 10 Hz) sets how often it scans.

    The route's corners are driven as the car profiles drive them (clothoids, yaw acceleration under
    CAR_MAX_YAW_ACCEL_DPS2, KITTI's): the demo's circular corners start turning at full rate from one scan to
    the next, 7.8 deg per scan at 4 Hz, which no car does and which constant-velocity odometry misses whole
    (docs/results/long_run.md), and timings of a diverged run describe nothing a user would run."""
    from pgat_slam.config import SimulationConfig
    from pgat_slam.simulation.profiles import CAR_MAX_YAW_ACCEL_DPS2

    sim = SimulationConfig()  # the default world
    sim.route.length = km * 1000.0
    sim.route.max_yaw_accel_dps2 = CAR_MAX_YAW_ACCEL_DPS2
    if rate_hz is not None:
        sim.route.rate_hz = rate_hz
    return sim


def pipeline_worker(spec: dict) -> dict:
    """In a fresh interpreter: run the cached sequence at spec['path']; per-scan seconds and RSS."""
    from pgat_slam.config import SimulationConfig
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.io.progress import PlainProgress
    from pipelines.demo import demo_config
    from pipelines.slam import SlamPipeline

    seq = open_sequence(Path(spec["path"]))
    cfg = demo_config(SimulationConfig.model_validate(spec["simulation"]))
    cfg.odometry.deterministic = bool(spec.get("deterministic", False))
    pipeline = SlamPipeline(seq, cfg, [spec["detector"]], progress=False)
    # seconds: wall time from the previous scan's completion to this one's; cpu: this process's CPU time for the
    # scan (keynodes, loop closing, graph; and the odometry where it runs here); odometry: the registration's time
    seconds, cpu, rss, odometry = [], [], [], []
    scan, previous = pipeline._scan, [0.0]
    n = len(seq) if spec.get("max_scans") is None else min(len(seq), int(spec["max_scans"]))
    progress = PlainProgress("long run", n, every_s=60.0, every_frac=0.05)  # the parent passes stderr through

    def timed_scan(*args, **kwargs):
        c0, o0 = time.process_time(), pipeline.front.timings["odometry"]
        scan(*args, **kwargs)
        now = time.perf_counter()
        seconds.append(now - previous[0])
        previous[0] = now
        odometry.append(pipeline.front.timings["odometry"] - o0)
        cpu.append(time.process_time() - c0)
        rss.append(rss_mb())
        progress.update(len(seconds), f"median {np.median(seconds[-50:]):.3f} s a scan (last 50), RSS {rss[-1]:.0f} MB")

    pipeline._scan = timed_scan
    t0 = previous[0] = time.perf_counter()
    front = pipeline.run(spec.get("max_scans"))
    total = time.perf_counter() - t0
    own_peak, child_peak = peak_rss_mb(), children_peak_rss_mb()  # the odometry process has ended: it is counted
    backend = pipeline.backends[0]
    db = backend.closer.db
    kept = {"keynodes": len(db), "cloud_points": int(sum(len(c) for c in db.clouds)),
            "cloud_mb": sum(c.nbytes for c in db.clouds) / 2**20,
            "descriptor_mb": sum(d.nbytes for d in db.descriptors) / 2**20,
            "context_mb": sum(c.nbytes for c in db.contexts) / 2**20,
            "graph_factors": int(backend.graph._isam.getFactorsUnsafe().size())}
    return {"scans": len(seconds), "seconds": seconds, "cpu_seconds": cpu, "odometry_seconds": odometry, "rss_mb": rss, "peak_rss_mb": own_peak + child_peak,
            "peak_rss_parts_mb": {"pipeline": own_peak, "odometry process": child_peak},
            "total_s": total, "closures": len(backend.closures), "timings": dict(front.timings), "kept": kept,
            "interrupted": bool(front.interrupted), "sequence_scans": len(seq), "odometry_process": front.odometry_process,
            "odometry_poses": np.asarray(front.odom_poses).tolist(),
            "odometry_health": {k: front.odometry_health.get(k) for k in ("failures", "recovered", "unrecovered")}}


def tenth_medians(seconds) -> list[float]:
    """Median of each whole tenth of the run (a remainder of fewer than a tenth's scans is left out)."""
    n = max(1, len(seconds) // 10)
    return [float(np.median(seconds[i * n : (i + 1) * n])) for i in range(len(seconds) // n)]


def tenth_ratio(seconds: list[float]) -> tuple[float, float, float]:
    """Median seconds per scan of the first and last tenth of the run, and last / first."""
    n = max(1, len(seconds) // 10)
    first, last = float(np.median(seconds[:n])), float(np.median(seconds[-n:]))
    return first, last, last / first


def same_place_ratio(cpu: list[float], positions: np.ndarray, radius_m: float = 5.0,
                     min_gap: int = 100) -> dict | None:
    """The last tenth's CPU time per scan against the same places' on an earlier pass.

    A scan's cost depends on the place (how much structure lies within range), so a tenth of the run can cost
    more than another without anything growing. For each scan of the last tenth: the first earlier scan (at
    least ``min_gap`` scans before it) whose reference position lies within ``radius_m`` of it, if any.
    Returns the pairs' count and the median CPU seconds of the last-tenth scans and of their earlier
    counterparts, and the ratio; None when no scan of the last tenth revisits an earlier place.
    positions (N, 3) reference positions of the scans, N >= len(cpu).
    """
    n = len(cpu)
    tenth = max(1, n // 10)
    pairs = []
    for i in range(n - tenth, n):
        if i - min_gap <= 0:
            continue
        near = np.flatnonzero(np.linalg.norm(positions[: i - min_gap] - positions[i], axis=1) <= radius_m)
        if len(near):
            pairs.append((i, int(near[0])))
    if not pairs:
        return None
    late = float(np.median([cpu[i] for i, _ in pairs]))
    early = float(np.median([cpu[j] for _, j in pairs]))
    return {"pairs": len(pairs), "late_s": late, "early_s": early, "ratio": late / early,
            "earliest_counterpart": min(j for _, j in pairs), "latest_counterpart": max(j for _, j in pairs)}


def run_long(out: Path, km: float, detector: str, cache: Path | None, max_scans: int | None,
             rate_hz: float | None = None, deterministic: bool = False) -> dict:
    from pgat_slam.io.poses import write_json_atomic, write_text_atomic
    from pipelines.demo import simulated_sequence

    sim = long_simulation(km, rate_hz)
    machine = machine_info()  # the load average before the run
    t0 = time.perf_counter()
    path = simulated_sequence(sim, cache, progress=True)
    simulate_s = time.perf_counter() - t0
    console.print(f"sequence {path} ({simulate_s:.0f} s); running the pipeline ...", highlight=False)
    r = run_worker({"worker": "long_run", "path": str(path), "simulation": sim.model_dump(mode="json"),
                    "detector": detector, "max_scans": max_scans,
                    "deterministic": deterministic}, progress=True)
    first, last, ratio = tenth_ratio(r["seconds"])
    from pgat_slam.io.datasets import open_sequence

    from benchmarks.suite import DIVERGED_DEG, rotation_drift_deg
    from pgat_slam.metrics import trajectory_metrics

    gt = open_sequence(path).gt_poses  # (N, 4, 4) the simulator's reference poses
    same_place = None if gt is None else same_place_ratio(r["seconds"], gt[:, :3, 3])
    odom = np.asarray(r.pop("odometry_poses"))  # (scans, 4, 4)
    accuracy = None
    if gt is not None and len(odom) > 1:  # a timing of a diverged run would describe nothing a user runs
        ref = gt[: len(odom)]
        accuracy = {"ate_m": float(trajectory_metrics(ref, odom)["ate_m"]), "rot_deg": rotation_drift_deg(ref, odom)}
        accuracy["diverged"] = bool(accuracy["rot_deg"] is not None and accuracy["rot_deg"] > DIVERGED_DEG)
    report = {"machine": machine, "km": km, "rate_hz": sim.route.rate_hz, "deterministic": deterministic,
              "same_place": same_place, "odometry_accuracy": accuracy,
              "detector": detector, "simulate_s": simulate_s, **r,
              "first_tenth_s": first, "last_tenth_s": last, "last_over_first": ratio,
              "wall_tenths_s": tenth_medians(r["seconds"]), "cpu_tenths_s": tenth_medians(r["cpu_seconds"]),
              "odometry_tenths_s": tenth_medians(r["odometry_seconds"]),
              "targets": {"peak_rss_mb": TARGET_PEAK_MB, "last_over_first": TARGET_FLAT},
              "peak_met": r["peak_rss_mb"] < TARGET_PEAK_MB, "flat_met": ratio <= TARGET_FLAT}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "long_run.json", report)
    write_text_atomic(out / "long_run.md", to_markdown(report))
    plot(report, out / "long_run.png")
    return report


def to_markdown(r: dict) -> str:
    m, k = r["machine"], r["kept"]
    return "\n".join([
        "# Long run: memory and time per scan", "",
        f"{m['date']}; {m['cpu']}, {m['logical_cores']} logical cores, load average at start "
        f"{', '.join(map(str, m['load_average_1_5_15']))}; commit {m['git_commit']}. The demo world, a "
        f"{r['km']:g} km route at {r.get('rate_hz', 10.0):g} Hz ({r['scans']} scans), detector `{r['detector']}`, the demo's "
        f"configuration" + (" with KISS-ICP on one thread (`odometry.deterministic`)" if r.get("deterministic") else "")
        + "." + (f" **Stopped (SIGTERM) after {r['scans']} of the sequence's {r['sequence_scans']} scans, about "
                 f"{r['km'] * r['scans'] / r['sequence_scans']:.1f} km**: what is below covers that part only."
                 if r.get("interrupted") else ""), "",
        "| scans | keynodes | closures | total wall [s] | median s/scan (wall, scan to scan), first tenth | last tenth "
        "| last / first | peak RSS [MB] | keynode clouds kept [MB] |", "|---|---|---|---|---|---|---|---|---|",
        f"| {r['scans']} | {k['keynodes']} | {r['closures']} | {r['total_s']:.0f} | {r['first_tenth_s']:.3f} | "
        f"{r['last_tenth_s']:.3f} | {r['last_over_first']:.2f} | {r['peak_rss_mb']:.0f} | {k['cloud_mb']:.0f} |", "",
        f"- odometry: `odometry.process` {r.get('odometry_process', 'same')}; peak RSS "
        + ", ".join(f"{name} {mb:.0f} MB" for name, mb in r.get("peak_rss_parts_mb", {}).items()),
        (f"- odometry against the simulator's poses: ATE {r['odometry_accuracy']['ate_m']:.2f} m, largest rotation "
         f"error {r['odometry_accuracy']['rot_deg']:.1f} deg" + (" (**diverged**: the timings below are of a broken run)"
                                                                 if r['odometry_accuracy']['diverged'] else "")
         if r.get("odometry_accuracy") else "- odometry accuracy: no reference"),
        f"- peak RSS under {TARGET_PEAK_MB:.0f} MB: {'met' if r['peak_met'] else 'NOT met'}",
        f"- time per scan flat (last tenth within {TARGET_FLAT}x of the first): "
        f"{'met' if r['flat_met'] else 'NOT met'}",
        "- median wall s/scan per tenth of the run: " + ", ".join(f"{t:.3f}" for t in r["wall_tenths_s"]),
        "- median s/scan per tenth in the odometry's registration: " + ", ".join(f"{t:.3f}" for t in r["odometry_tenths_s"]),
        "- median CPU s/scan per tenth of the pipeline's own process (keynodes, loop closing, graph; the odometry too "
        "where it runs there): " + ", ".join(f"{t:.3f}" for t in r["cpu_tenths_s"]),
        ("- the same places on an earlier pass (each last-tenth scan against the first earlier scan within 5 m of "
         f"it, {r['same_place']['pairs']} pairs, earlier scans {r['same_place']['earliest_counterpart']}-"
         f"{r['same_place']['latest_counterpart']}): median wall s/scan {r['same_place']['late_s']:.3f} against "
         f"{r['same_place']['early_s']:.3f}, **{r['same_place']['ratio']:.2f}x**" if r.get("same_place") else
         "- no scan of the last tenth revisits an earlier place (no same-place comparison)"),
        f"- RSS after the first scan {r['rss_mb'][0]:.0f} MB, after the last {r['rss_mb'][-1]:.0f} MB; kept per "
        f"keynode: cloud {k['cloud_mb'] * 1024 / max(k['keynodes'], 1):.0f} kB, descriptor and Scan Context "
        f"{(k['descriptor_mb'] + k['context_mb']) * 1024 / max(k['keynodes'], 1):.1f} kB; graph factors {k['graph_factors']}",
        f"- front-end stage totals [s]: " + ", ".join(f"{s} {v:.1f}" for s, v in r["timings"].items()), ""])


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = np.asarray(r["seconds"])
    w = max(1, len(s) // 50)
    rolling = np.convolve(s, np.ones(w) / w, mode="valid")
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    a.plot(s, ".", ms=1.5, alpha=0.4, label="per scan")
    a.plot(np.arange(len(rolling)) + w // 2, rolling, label=f"mean of {w}")
    a.set_ylabel("s per scan (wall)")
    a.legend(fontsize=7)
    a.set_title(f"{r['km']:g} km simulated run ({r['detector']})")
    b.plot(r["rss_mb"])
    b.axhline(TARGET_PEAK_MB, color="red", lw=0.8, ls=":", label="2 GB target")
    b.set_ylabel("RSS [MB]")
    b.set_xlabel("scan")
    b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main(
    out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder"),
    km: float = typer.Option(5.0, min=0.1, help="route length in km"),
    detector: str = typer.Option("descriptor", help="back end: descriptor, pgat or none"),
    cache: Optional[Path] = typer.Option(None, help="simulation cache folder (default: the demo's)"),
    max_scans: Optional[int] = typer.Option(None, min=10, help="stop after this many scans"),
    rate_hz: Optional[float] = typer.Option(None, min=0.5, max=100.0,
                                            help="scan rate of the simulated lidar, Hz (default: the demo's 10)"),
    deterministic: bool = typer.Option(False, "--deterministic", help="KISS-ICP on one thread (odometry.deterministic): "
                                       "bit-identical reruns"),
) -> None:
    """Peak memory and time per scan over a long simulated run."""
    if detector not in ("descriptor", "pgat", "none"):
        console.print(f"[bold red]error:[/] --detector must be descriptor, pgat or none, got '{detector}'")
        raise typer.Exit(code=2)
    r = run_long(out, km, detector, cache, max_scans, rate_hz, deterministic)
    console.print(f"{r['scans']} scans: peak RSS {r['peak_rss_mb']:.0f} MB ({'met' if r['peak_met'] else 'NOT met'}); "
                  f"median wall s/scan first tenth {r['first_tenth_s']:.3f}, last {r['last_tenth_s']:.3f} "
                  f"({r['last_over_first']:.2f}x, {'met' if r['flat_met'] else 'NOT met'})"
                  + (f"; same places on an earlier pass {r['same_place']['ratio']:.2f}x" if r.get("same_place") else "")
                  + f"; wrote {out / 'long_run.md'}",
                  highlight=False)


if __name__ == "__main__":
    app()
