"""``pgat-slam``: a thin typer CLI; every command parses its options and calls one library function."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="P-GAT loop closure for LiDAR SLAM: KISS-ICP odometry, GTSAM pose graph, Rerun views.")
console = Console(stderr=True)

DETECTORS = ("none", "descriptor", "pgat")


def fail(message: str) -> None:
    """One clear line on stderr and a non-zero exit."""
    console.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code=2)


def _guard(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except (ValueError, FileNotFoundError, NotADirectoryError, FileExistsError) as e:
        fail(str(e).splitlines()[0] if str(e) else type(e).__name__)


def _fmt(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def print_summary(metrics: dict) -> None:
    """The drift table: every trajectory side by side, with its loop statistics."""
    table = Table(title=f"{metrics['sequence']}: {metrics['scans']} scans, {metrics['keynodes']} keynodes"
                  + ("" if metrics.get("complete", True) else " (INTERRUPTED: partial results)"))
    for col in ("trajectory", "ATE [m]", "RPE [%]", "RPE@10m [m]", "loops kept", "false (pose off)", "near (<5 m)",
                "far (>5 m)", "recall"):
        table.add_column(col, justify="right" if col != "trajectory" else "left")
    names = list(metrics["trajectories"]) or ["odometry", *metrics["loops"]]
    for name in names:
        t = metrics["trajectories"].get(name, {})
        loops = metrics["loops"].get(name, {})
        table.add_row(name, _fmt(t.get("ate_m")), _fmt(t.get("rpe_trans_pct")), _fmt(t.get("rpe_trans_m")),
                      _fmt(loops.get("kept"), "d"), _fmt(loops.get("false"), "d"), _fmt(loops.get("near"), "d"),
                      _fmt(loops.get("far"), "d"), _fmt(loops.get("recall"), ".0%"))
    Console().print(table)
    for ev in metrics.get("events", [])[:10]:
        console.print(f"[yellow]scan {ev['scan']}:[/] {ev['event']}", highlight=False, soft_wrap=True)
    if len(metrics.get("events", [])) > 10:
        console.print(f"[yellow]... {len(metrics['events']) - 10} more events in metrics.json[/]")
    console.print(f"outputs: {metrics['out_dir']}", highlight=False)


@app.command()
def run(
    sequence: Path = typer.Argument(..., help="a sequence folder or file (any kiss-icp format, or `pgat-slam simulate` output)"),
    out: Path = typer.Option(Path("results/run"), "--out", "-o", help="output folder"),
    gt: Optional[Path] = typer.Option(None, help="reference poses (KITTI 3x4 or TUM)"),
    gt_align: str = typer.Option("auto", help="align the reference by 'index', 'timestamp' or 'auto'"),
    dataloader: str = typer.Option("auto", help="kiss-icp dataloader (generic, kitti, mulran, rosbag, mcap, ouster, ...)"),
    seq: Optional[str] = typer.Option(None, "--sequence", help="sequence id for multi-sequence datasets (kitti, ...)"),
    topic: Optional[str] = typer.Option(None, help="point-cloud topic for rosbag/mcap"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML configuration (see dump-config)"),
    detector: Optional[str] = typer.Option(None, help="loop detector: pgat, descriptor or none (default: the config's)"),
    compare: bool = typer.Option(False, "--compare", help="odometry only, descriptor and P-GAT side by side in one run"),
    keynode_spacing: Optional[float] = typer.Option(None, help="metres between keynodes (overrides the config)"),
    rrd: Optional[Path] = typer.Option(None, help="write a Rerun recording to this file"),
    viewer: bool = typer.Option(False, "--viewer", help="stream to a spawned Rerun viewer"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing output folder"),
    max_scans: Optional[int] = typer.Option(None, help="stop after this many scans"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Run a sequence: odometry, keynodes, loop closure, pose graph; write poses, metrics, plots."""
    from pgat_slam.config import load_config
    from pgat_slam.datasets import open_sequence
    from pipelines.run import run_sequence

    cfg = _guard(load_config, config)
    if detector is not None:
        if detector not in DETECTORS:
            fail(f"unknown detector '{detector}'; choose one of {', '.join(DETECTORS)}")
        cfg.detector.name = detector
    if keynode_spacing is not None:
        if keynode_spacing <= 0:
            fail("--keynode-spacing must be positive")
        cfg.keynodes.spacing_m = keynode_spacing
    detectors = ["none", "descriptor", "pgat"] if compare else ["none", cfg.detector.name] if cfg.detector.name != "none" else ["none"]
    data = _guard(open_sequence, sequence, dataloader=dataloader, sequence=seq, topic=topic, gt=gt, gt_align=gt_align)
    metrics = _guard(run_sequence, data, out, cfg, detectors, overwrite=overwrite, rrd=rrd, spawn_viewer=viewer,
                     progress=progress, max_scans=max_scans)
    print_summary(metrics)
    if not metrics.get("complete", True):
        raise typer.Exit(code=130)


@app.command()
def simulate(
    out_dir: Path = typer.Argument(..., help="folder to write the synthetic sequence into"),
    seed: int = typer.Option(0, help="world seed"),
    session: int = typer.Option(0, help="session over the same world (moves parked cars)"),
    variant: Optional[int] = typer.Option(None, help="route variant (default: the config's)"),
    length: Optional[float] = typer.Option(None, help="route length in metres (default: the config's)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML simulation configuration"),
    tiny: bool = typer.Option(False, "--tiny", help="a small, fast world and route (for tests)"),
    overwrite: bool = typer.Option(False, "--overwrite"),
    profile: Optional[str] = typer.Option(None, help="sensor and motion profile: livox_handheld, ouster_keyframes or "
                                          "hdl64_car (takes --seed, --length, --tiny)"),
) -> None:
    """Build a procedural world and raycast a spinning LiDAR along a route that revisits places."""
    from pgat_slam.config import load_simulation_config
    from pgat_slam.simulation import simulate as run_simulation

    if profile is not None:
        from pgat_slam.simulation.profiles import profile_config, simulate_profile

        if config is not None or variant is not None or session != 0:
            fail("--profile takes only --seed, --length, --tiny and --overwrite (not --config, --variant, --session)")
        cfg = _guard(profile_config, profile, seed=seed, length=length, tiny=tiny)
        path = _guard(simulate_profile, out_dir, cfg, overwrite=overwrite)
        console.print(f"wrote {path}", highlight=False)
        return
    cfg = _guard(load_simulation_config, config, tiny=tiny, seed=seed, session=session, variant=variant, length=length)
    path = _guard(run_simulation, out_dir, cfg, overwrite=overwrite)
    console.print(f"wrote {path}", highlight=False)


@app.command()
def demo(
    out: Path = typer.Option(Path("results/demo"), "--out", "-o", help="output folder (replaced)"),
    cache: Optional[Path] = typer.Option(None, help="where the simulated demo sequence is cached"),
    tiny: bool = typer.Option(False, "--tiny", help="the tiny world (seconds instead of minutes)"),
    viewer: bool = typer.Option(False, "--viewer", help="also stream to a spawned Rerun viewer"),
) -> None:
    """Simulate the default world (cached), run it with and without loop closure, print the comparison."""
    from pipelines.demo import run_demo

    metrics = _guard(run_demo, out, cache=cache, tiny=tiny, viewer=viewer)
    print_summary(metrics)
    console.print(f"recording: {out / 'recording.rrd'}  (open it with: rerun {out / 'recording.rrd'})", highlight=False)


def _ints(text: str, what: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        fail(f"{what} must be comma-separated integers, got '{text}'")


@app.command()
def train(
    out: Path = typer.Option(Path("runs/pgat/pgat.pt"), "--out", "-o", help="checkpoint to write (.pt)"),
    data: Optional[List[Path]] = typer.Option(None, help="keynode files (npz or the reference pickle); default: simulated"),
    worlds: str = typer.Option("1,2,3,4,5,6", help="simulated world seeds to train on (comma-separated)"),
    sessions: int = typer.Option(3, help="simulated sessions per world"),
    variants: int = typer.Option(2, help="route variants per world"),
    epochs: int = typer.Option(30, help="epochs"),
    preset: str = typer.Option("small", help="model size: small (CPU) or paper (~12 M parameters)"),
    max_travel: float = typer.Option(100.0, help="metres of travel per subgraph"),
    device: str = typer.Option("auto", help="auto, cpu, cuda, cuda:1, ..."),
    resume: Optional[Path] = typer.Option(None, help="continue from this checkpoint"),
    seed: int = typer.Option(0),
    threads: Optional[int] = typer.Option(1, help="torch CPU threads"),
    lr: float = typer.Option(5e-4, help="Adam learning rate"),
    balanced_loss: bool = typer.Option(True, help="weigh positive and negative pairs equally (paper: off)"),
    hard_negative_rate: float = typer.Option(0.0, help="share of look-alike negative pairs (paper: 0)"),
    identity_init: bool = typer.Option(False, help="start the model at the base descriptor's scores"),
) -> None:
    """Train P-GAT (progress bar, validation split, checkpoint every epoch, loss curve PNG)."""
    from pipelines.train import train_command

    if preset not in ("small", "paper"):
        fail(f"unknown preset '{preset}'; choose small or paper")
    history = _guard(train_command, out, data=data or None, sim_worlds=_ints(worlds, "--worlds"), sim_sessions=sessions,
                     sim_variants=variants, epochs=epochs, preset=preset, device=device, resume=resume, seed=seed,
                     max_travel=max_travel, threads=threads, lr=lr,
                     train_overrides={"balanced_loss": balanced_loss, "hard_negative_rate": hard_negative_rate},
                     model_overrides={"identity_init": identity_init})
    console.print(f"wrote {out} (loss curve {out.with_suffix('.png')}); final train loss "
                  f"{history['train_loss'][-1]:.4f}", highlight=False)


@app.command("eval")
def evaluate(
    checkpoint: Optional[Path] = typer.Argument(None, help="P-GAT checkpoint (default: the shipped one)"),
    out: Path = typer.Option(Path("results/eval"), "--out", "-o", help="folder for the report and recall plot"),
    data: Optional[List[Path]] = typer.Option(None, help="keynode files (npz / reference pickle); default: held-out simulated worlds"),
    worlds: str = typer.Option("7,8", help="simulated world seeds to evaluate on"),
    protocol: str = typer.Option("multi-session", help="multi-session or single-session"),
    calibrate: bool = typer.Option(False, help="also replay the live detector and suggest its min_probability"),
) -> None:
    """Place recognition: base descriptor vs P-GAT, AR@1, AR@1%, recall@N curve."""
    from pgat_slam.pgat_detector import default_checkpoint
    from pipelines.evaluate import eval_command

    if protocol not in ("multi-session", "single-session"):
        fail(f"unknown protocol '{protocol}'; choose multi-session or single-session")
    checkpoint = checkpoint or default_checkpoint()
    if checkpoint is None:
        fail("no checkpoint given and none ships with this install (train one with `pgat-slam train`)")
    report = _guard(eval_command, checkpoint, out, data=data or None, sim_worlds=_ints(worlds, "--worlds"),
                    protocol=protocol, calibrate=calibrate)
    table = Table(title=f"place recognition ({protocol})")
    for col in ("method", "AR@1 [%]", "AR@1% [%]"):
        table.add_column(col)
    for name in ("base", "pgat"):
        r = report.get(name, {})
        table.add_row(name, _fmt(r.get("ar1"), ".1f"), _fmt(r.get("ar1_percent"), ".1f"))
    Console().print(table)
    if calibrate:
        cal = report["detector_calibration"]
        console.print(f"live detector: {cal['candidates']} candidates, suggested detector.pgat.min_probability "
                      f"{cal['suggested_min_probability']} (at most {cal['max_false_rate']:.0%} beyond the radius)",
                      highlight=False)
    console.print(f"report: {out}", highlight=False)


@app.command("dump-config")
def dump_config_cmd(
    out: Optional[Path] = typer.Argument(None, help="file to write (default: stdout)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="start from this YAML instead of the defaults"),
) -> None:
    """Print (or write) the full configuration with every default."""
    from pgat_slam.config import dump_config, load_config
    from pgat_slam.poses_io import write_text_atomic

    text = dump_config(_guard(load_config, config))
    if out is None:
        sys.stdout.write(text)
    else:
        write_text_atomic(out, text)


if __name__ == "__main__":
    app()
