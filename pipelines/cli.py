"""``pgat-slam``: a thin typer CLI; every command parses its options and calls one library function."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from pgat_slam.learning.settings import KITTI_ENCODER, LearningConfig

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="P-GAT loop closure for LiDAR SLAM: KISS-ICP odometry, GTSAM pose graph, Rerun views.")
console = Console(stderr=True)

ODOMETRY_UNTRUSTED_EXIT = 3  # outputs written, but the odometry failed where it could not be recovered
EXIT_CODES = {  # documented in the README ("Exit codes")
    0: "success",
    1: "unexpected internal error (a bug: please report it with the command line)",
    2: "bad input or an unusable output folder: one line on stderr names the file or option",
    3: "run finished and wrote its outputs, but the odometry cannot be trusted (summary and metrics.json odometry_health)",
    130: "stopped by Ctrl-C (SIGINT); a run publishes what it has as OUT.partial",
    143: "stopped by SIGTERM; as Ctrl-C",
}


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would raise KeyboardInterrupt, so both stop the same way."""


@app.callback()
def _main() -> None:
    """Make SIGTERM behave like Ctrl-C in every command (the scan loop defers both to the end of a scan)."""
    import signal
    import threading

    def terminate(signum, frame):
        raise Terminated

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, terminate)


def _one_line(text: str) -> str:
    return " ".join(text.split())


def fail(message: str, code: int = 2) -> None:
    """One clear line on stderr (never wrapped) and a non-zero exit."""
    console.print(f"[bold red]error:[/] {escape(_one_line(message))}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=code)


def _os_error(e: OSError) -> str:
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f)
    return f"{e.strerror or type(e).__name__}: {where}" if where else (e.strerror or str(e) or type(e).__name__)


def _guard(fn, *args, **kwargs):
    """Run a library call; every failure becomes one line and a documented exit code (see EXIT_CODES)."""
    try:
        return fn(*args, **kwargs)
    except KeyboardInterrupt as e:
        sigterm = isinstance(e, Terminated) or getattr(e, "signal_name", None) == "SIGTERM"
        signal_name = "SIGTERM" if sigterm else "SIGINT (Ctrl-C)"
        fail(f"interrupted by {signal_name}; {getattr(e, 'note', None) or 'nothing was published'}",
             code=143 if sigterm else 130)
    except OSError as e:  # before ValueError's relatives: FileNotFoundError & co. name their file here
        fail(_os_error(e))
    except ValueError as e:
        fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
    except typer.Exit:
        raise
    except Exception as e:  # noqa: BLE001  (a bug: one line and exit 1; PGAT_SLAM_DEBUG=1 shows the traceback)
        import os

        if os.environ.get("PGAT_SLAM_DEBUG"):
            raise
        fail(f"unexpected {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} (a bug: please report it; "
             f"PGAT_SLAM_DEBUG=1 shows the traceback)", code=1)


def _fmt(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def _table_console() -> Console:
    """Tables go to stdout; off a terminal (a log file, a pipe) they keep their full width."""
    return Console() if sys.stdout.isatty() else Console(width=1000)


def _event_lines(events) -> list[str]:
    """The events (ScanEvent) for the console: time gaps summarised in one line, the others one line each."""
    gaps = [e for e in events if e.kind == "time_gap"]
    lines = [f"scan {e.scan}: {e.event}" for e in events if e.kind != "time_gap"]
    if gaps:
        worst = max(gaps, key=lambda e: e.gap_s or 0.0)
        gap = float("nan") if worst.gap_s is None else worst.gap_s
        lines.insert(0, f"{len(gaps)} time gap{'s' if len(gaps) > 1 else ''} in the scan times (worst "
                        f"{gap:.3f} s at scan {worst.scan}): scans missing? (each listed in metrics.json)")
    return lines


CHANGED_NOTHING_M = 0.01  # kept closures that moved no scan by this much changed nothing


def print_summary(summary) -> None:
    """The drift table: every trajectory side by side, with its loop statistics. ``summary``: a
    ``pipelines.run.RunSummary`` (or the metrics dict it is read from)."""
    from pipelines.run import RunSummary, TrajectoryErrors

    s = summary if isinstance(summary, RunSummary) else RunSummary.from_metrics(summary)
    table = Table(title=f"{s.sequence}: {s.scans} scans, {s.keynodes} keynodes"
                  + ("" if s.complete else " (INTERRUPTED: partial results)"))
    for col in ("trajectory", "ATE [m]", "RPE [%]", "RPE@10m [m]", "loops kept", "false (pose off)", "near (<5 m)",
                "far (>5 m)", "recall"):
        table.add_column(escape(col), justify="right" if col != "trajectory" else "left", no_wrap=True)
    names = list(s.trajectories) or ["odometry", *s.loops]
    for name in names:
        t, loops = s.trajectories.get(name, TrajectoryErrors()), s.loops.get(name)
        table.add_row(name, _fmt(t.ate_m), _fmt(t.rpe_trans_pct), _fmt(t.rpe_trans_m),
                      _fmt(loops.kept if loops else None, "d"), _fmt(loops.false if loops else None, "d"),
                      _fmt(loops.near if loops else None, "d"), _fmt(loops.far if loops else None, "d"),
                      _fmt(loops.recall if loops else None, ".0%"))
    _table_console().print(table)

    def say(text: str, style: str = "yellow") -> None:
        console.print(text, style=style, highlight=False, soft_wrap=True, markup=False)

    if s.odometry_warning:
        say(s.odometry_warning, "bold red")
    source = s.times.get("source")
    if source not in (None, "file", "given"):
        say("scan times: " + {"file names": f"from the file names ({s.times.get('unit', 's')})",
                              "point field": f"from the scans' per-point field '{s.times.get('field')}'",
                              "none": "none found (no times.txt, no stamps in the file names or points): the "
                                      "odometry works per frame"}.get(source, source), "none")
    for note in s.notes:
        say(note)
    for name, loops in s.loops.items():
        kept = loops.kept or 0
        if loops.unjudged:
            say(f"{name}: {loops.unjudged} of {kept} kept closures not judged (no reference pose at a keynode); "
                f"true/false count the other {kept - loops.unjudged}")
        if kept and loops.max_correction_m is not None and loops.max_correction_m < CHANGED_NOTHING_M:
            say(f"{name}: {kept} loops kept, but no pose moved by more than 1 cm "
                f"({loops.max_correction_m * 100:.2f} cm): the closures confirm the odometry, they changed nothing")
    lines = _event_lines(s.events)
    for line in lines[:10]:
        say(line)
    if len(lines) > 10:
        say(f"... {len(lines) - 10} more events in metrics.json")
    if not s.complete:
        say(f"INTERRUPTED by {s.interrupted_by or 'SIGINT'}: partial results in {s.out_dir} "
            f"(not a complete run; see its INCOMPLETE file)", style="bold yellow")
    else:
        say(f"outputs: {s.out_dir}", style="none")


def print_multisession(ms: dict) -> None:
    """One line per back end: localised or not, when, inter-session closures, ATE in the map frame."""
    for name, r in ms["backends"].items():
        when = (f" after {r['relocalised_after_keynodes']} keynodes / {r['relocalised_after_m']:.0f} m"
                if r["localised"] else "")
        truth = f" ({r['inter_true']} true, {r['inter_false']} false)" if "inter_true" in r else ""
        ate = f", ATE in the map frame {r['ate_map_frame_m']:.2f} m" if r.get("ate_map_frame_m") is not None else ""
        console.print(f"{name}: {r['status']}{when}; inter-session closures kept {r['inter_kept']}{truth}{ate}",
                      highlight=False)


@app.command()
def run(
    sequence: Path = typer.Argument(..., help="a sequence folder or file (any kiss-icp format, or `pgat-slam simulate` output)"),
    out: Path = typer.Option(Path("results/run"), "--out", "-o", help="output folder"),
    gt: Optional[Path] = typer.Option(None, help="reference poses (KITTI 3x4 or TUM)"),
    gt_align: str = typer.Option("auto", help="align the reference: 'index' (pose k = scan k, counts equal), 'prefix' "
                                 "(pose k = scan k, the scans past the last pose have none), 'timestamp', 'auto'"),
    dataloader: str = typer.Option("auto", help="kiss-icp dataloader (generic, kitti, mulran, rosbag, mcap, ouster, ...)"),
    seq: Optional[str] = typer.Option(None, "--sequence", help="sequence id for multi-sequence datasets (kitti, ...)"),
    topic: Optional[str] = typer.Option(None, help="point-cloud topic for rosbag/mcap"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML configuration (see dump-config)"),
    detector: Optional[str] = typer.Option(None, help="loop detector: a registered name, e.g. pgat, descriptor or none "
                                           "(default: the config's)"),
    compare: bool = typer.Option(False, "--compare", help="odometry only and every registered detector that can run, "
                                 "side by side in one run"),
    keynode_spacing: Optional[float] = typer.Option(None, help="metres between keynodes (overrides the config)"),
    rrd: Optional[Path] = typer.Option(None, help="write a Rerun recording to this file"),
    viewer: bool = typer.Option(False, "--viewer", help="stream to a spawned Rerun viewer"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing output folder"),
    max_scans: Optional[int] = typer.Option(None, min=1, help="stop after this many scans"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
    deterministic: bool = typer.Option(False, "--deterministic", help="bit-identical reruns: one thread for KISS-ICP, "
                                       "Open3D, FAISS and torch (odometry.deterministic; slower on multi-core machines)"),
    prior_map: Optional[Path] = typer.Option(None, "--map", help="a map saved by --save-map: run this session "
                                             "against it (relocalise, then one graph holding both sessions)"),
    save_map: Optional[Path] = typer.Option(None, "--save-map", help="write the session's map (with --map: the merged "
                                            "map) to this .npz"),
) -> None:
    """Run a sequence: odometry, keynodes, loop closure, pose graph; write poses, metrics, plots.

    Exit codes: 0 done; 2 bad input or options; 3 done, but the odometry cannot be trusted (see the summary
    and metrics.json odometry_health); 130 / 143 interrupted (partial results in OUT.partial).
    """
    from pgat_slam.config import load_config
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.place.detectors import available_detectors
    from pgat_slam.io.output_files import Input
    from pipelines.run import RunSummary, compared_detectors, run_sequence

    cfg = _guard(load_config, config)
    if detector is not None:
        if detector not in available_detectors():
            fail(f"unknown detector '{detector}'; choose one of {', '.join(available_detectors())}")
        cfg.detector.name = detector
    if keynode_spacing is not None:
        if keynode_spacing <= 0:
            fail("--keynode-spacing must be positive")
        cfg.keynodes.spacing_m = keynode_spacing
    if deterministic:
        cfg.odometry.deterministic = True
    if compare:
        detectors, skipped = compared_detectors(cfg)
        for name, why in skipped.items():
            console.print(f"[yellow]--compare: {name} skipped: {why}[/]", highlight=False)
    else:
        detectors = ["none", cfg.detector.name] if cfg.detector.name != "none" else ["none"]
    prior = None
    if (prior_map is not None or save_map is not None) and cfg.detector.name == "none":
        fail("--map and --save-map need a loop detector (--detector descriptor or pgat), not 'none'")
    if prior_map is not None:
        from pgat_slam.multisession.map_file import load_map

        prior = _guard(load_map, prior_map, cfg, detectors)
    data = _guard(open_sequence, sequence, dataloader=dataloader, sequence=seq, topic=topic, gt=gt, gt_align=gt_align)
    metrics = _guard(run_sequence, data, out, cfg, detectors, overwrite=overwrite, rrd=rrd, spawn_viewer=viewer,
                     progress=progress, max_scans=max_scans, prior_map=prior, map_path=prior_map, save_map=save_map,
                     inputs=[Input(config, "--config"), Input(gt, "--gt")])
    summary = RunSummary.from_metrics(metrics)
    print_summary(summary)
    if summary.multisession is not None:
        print_multisession(summary.multisession)
    if summary.saved_map is not None:
        m = summary.saved_map
        console.print(f"map: {m['path']} ({m['keynodes']} keynodes{', merged' if m['merged'] else ''})"
                      + (f"; {m['note']}" if m.get("note") else ""), highlight=False)
    if not summary.complete:
        raise typer.Exit(code=143 if summary.interrupted_by == "SIGTERM" else 130)
    if not summary.trusted:
        raise typer.Exit(code=ODOMETRY_UNTRUSTED_EXIT)


@app.command()
def simulate(
    out_dir: Path = typer.Argument(..., help="folder to write the synthetic sequence into"),
    seed: int = typer.Option(0, help="world seed"),
    session: int = typer.Option(0, help="session over the same world (moves parked cars)"),
    variant: Optional[int] = typer.Option(None, help="route variant (default: the config's)"),
    length: Optional[float] = typer.Option(None, help="route length in metres (default: the config's)"),
    traffic: Optional[int] = typer.Option(None, help="draw of the slow-downs along the route (another day's traffic; "
                                          "0 = the route's own; default: the config's)"),
    detour: Optional[int] = typer.Option(None, help="another route through the variant's part of town, sharing "
                                         "part of its streets (0 = the variant's own route; default: the config's)"),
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

        if config is not None or variant is not None or session != 0 or traffic is not None or detour is not None:
            fail("--profile takes only --seed, --length, --tiny and --overwrite (not --config, --variant, --session, "
                 "--traffic, --detour)")
        cfg = _guard(profile_config, profile, seed=seed, length=length, tiny=tiny)
        path = _guard(simulate_profile, out_dir, cfg, overwrite=overwrite)
        console.print(f"wrote {path}", highlight=False)
        return

    cfg = _guard(load_simulation_config, config, tiny=tiny, seed=seed, session=session, variant=variant, length=length,
                 traffic=traffic, detour=detour)
    path = _guard(run_simulation, out_dir, cfg, overwrite=overwrite)
    console.print(f"wrote {path}", highlight=False, soft_wrap=True)


@app.command()
def demo(
    out: Path = typer.Option(Path("results/demo"), "--out", "-o", help="output folder (replaced if pgat-slam wrote it)"),
    cache: Optional[Path] = typer.Option(None, help="where the simulated demo sequence is cached"),
    tiny: bool = typer.Option(False, "--tiny", help="the tiny world (seconds instead of minutes)"),
    viewer: bool = typer.Option(False, "--viewer", help="also stream to a spawned Rerun viewer"),
    deterministic: bool = typer.Option(False, "--deterministic", help="bit-identical reruns (odometry.deterministic: "
                                       "one thread for KISS-ICP, Open3D, FAISS and torch)"),
) -> None:
    """Simulate the demo's town (cached), run it with and without loop closure, print the comparison."""
    from pipelines.demo import run_demo

    from pipelines.run import RunSummary

    summary = RunSummary.from_metrics(_guard(run_demo, out, cache=cache, tiny=tiny, viewer=viewer,
                                             deterministic=deterministic))
    print_summary(summary)
    rrd = Path(summary.out_dir) / "recording.rrd"
    console.print(f"recording: {rrd}  (open it with: rerun {rrd})", highlight=False, soft_wrap=True)
    if not summary.complete:
        raise typer.Exit(code=143 if summary.interrupted_by == "SIGTERM" else 130)


def _ints(text: str, what: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        fail(f"{what} must be comma-separated integers, got '{text}'")


LEARNING = LearningConfig()  # the defaults every train / eval option shows (pgat_slam.learning.settings)


@app.command()
def train(
    out: Path = typer.Option(Path("runs/pgat/pgat.pt"), "--out", "-o", help="checkpoint to write (.pt)"),
    data: Optional[List[Path]] = typer.Option(None, help="keynode files (npz or the reference pickle); default: simulated"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML with data / model / train / eval sections"),
    encoder: Optional[str] = typer.Option(None, help=f"descriptor encoder of the simulated keynodes (default {LEARNING.data.encoder})"),
    worlds: Optional[str] = typer.Option(None, help="simulated world seeds to train on (comma-separated) "
                                         f"(default {','.join(map(str, LEARNING.data.train_worlds))})"),
    sessions: Optional[int] = typer.Option(None, help=f"simulated sessions per world (default {LEARNING.data.sessions})"),
    variants: Optional[int] = typer.Option(None, help=f"route variants per world (default {LEARNING.data.variants})"),
    epochs: Optional[int] = typer.Option(None, help=f"epochs (default {LEARNING.train.epochs})"),
    preset: Optional[str] = typer.Option(None, help=f"model size: small (CPU) or paper (~12 M parameters) (default {LEARNING.model.preset})"),
    max_travel: Optional[float] = typer.Option(None, help=f"metres of travel per subgraph (default {LEARNING.train.max_travel:g})"),
    device: Optional[str] = typer.Option(None, help=f"auto, cpu, cuda, cuda:1, ... (default {LEARNING.train.device})"),
    resume: Optional[Path] = typer.Option(None, help="continue from this checkpoint"),
    seed: Optional[int] = typer.Option(None, help=f"(default {LEARNING.train.seed})"),
    threads: Optional[int] = typer.Option(None, help=f"torch CPU threads (default {LEARNING.train.threads})"),
    lr: Optional[float] = typer.Option(None, help=f"Adam learning rate (default {LEARNING.train.lr:g})"),
    balanced_loss: Optional[bool] = typer.Option(None, "--balanced-loss/--no-balanced-loss",
                                                 help="weigh positive and negative pairs equally (paper: off) "
                                                 f"(default {'on' if LEARNING.train.balanced_loss else 'off'})"),
    hard_negative_rate: Optional[float] = typer.Option(None, help="share of look-alike negative pairs (paper: 0) "
                                                       f"(default {LEARNING.train.hard_negative_rate:g})"),
    identity_init: Optional[bool] = typer.Option(None, "--identity-init/--no-identity-init",
                                                 help="start the model at the base descriptor's scores (default off)"),
    selection: Optional[str] = typer.Option(None, help="ar1: keep the model (untrained included) with the best validation "
                                            f"AR@1; last: the last epoch (default {LEARNING.train.selection})"),
    select_every: Optional[int] = typer.Option(None, help=f"epochs between validation AR@1 measurements (default {LEARNING.train.select_every})"),
    val_split: Optional[str] = typer.Option(None, help=f"validation: each run's tail (time), whole runs (run), or auto: whole runs from 5 runs on (default {LEARNING.train.val_split})"),
    score_head: Optional[str] = typer.Option(None, help=f"residual (base cosine + learned correction) or cosine (paper) (default {LEARNING.model.score_head})"),
    frame: Optional[str] = typer.Option(None, help=f"position features: relative or principal_axis (older checkpoints) (default {LEARNING.model.frame})"),
    correction_init: Optional[float] = typer.Option(None, help=f"residual head: initial correction weight (default {LEARNING.model.correction_init:g}, the base)"),
    context: Optional[int] = typer.Option(None, help="residual head: aligned neighbours +-1..L compared along the subgraphs "
                                          f"(learned weights, start at the base) (default {LEARNING.model.context})"),
    init_from: Optional[Path] = typer.Option(None, help="start the attention layers from this checkpoint (same preset and frame)"),
    kitti_bev: Optional[List[Path]] = typer.Option(None, help="KITTI BEV folders (imgs/, pose.txt) to train on, each drawn "
                                                   "into augmented runs (see --kitti-copies); --encoder default " + KITTI_ENCODER),
    kitti_copies: int = typer.Option(8, min=1, help="augmented runs per KITTI BEV folder (own spacing, offset, drops, drift); without --kitti-sim two more, drawn like the evaluation's keynodes, are held out for validation"),
    kitti_sim: bool = typer.Option(False, "--kitti-sim/--no-kitti-sim", help="with --kitti-bev: also train on the simulated "
                                   "worlds (--worlds, --sessions, --variants), same encoder; validation holds out the last "
                                   "simulated runs"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing checkpoint (and its .png / .json) "
                                   "that pgat-slam wrote"),
) -> None:
    """Train P-GAT (progress bar, validation split, checkpoint every epoch, loss curve PNG).

    While training runs, the files are OUT with .partial before the suffix (model.partial.pt); they take
    their names when training completes. Interrupted, model.partial.pt holds the last complete epoch."""
    from pgat_slam.place.descriptors import available_encoders
    from pgat_slam.io.output_files import Input
    from pgat_slam.learning.settings import load_learning_config, set_options
    from pipelines.train import train_command

    settings = _guard(load_learning_config, config)
    if encoder is not None and encoder not in available_encoders() and not encoder.startswith("bev"):
        fail(f"unknown encoder '{encoder}'; choose one of {', '.join(available_encoders())}")
    _guard(set_options, settings.data, "data", encoder=None if kitti_bev else encoder, sessions=sessions, variants=variants,
           train_worlds=None if worlds is None else _ints(worlds, "--worlds"))
    _guard(set_options, settings.model, "model", preset=preset, identity_init=identity_init, score_head=score_head,
           frame=frame, correction_init=correction_init, context=context)
    _guard(set_options, settings.train, "train", epochs=epochs, max_travel=max_travel, device=device, resume=resume,
           seed=seed, threads=threads, lr=lr, balanced_loss=balanced_loss, hard_negative_rate=hard_negative_rate,
           selection=selection, select_every=select_every, val_split=val_split, init_from=init_from)
    if kitti_bev:
        from pipelines.train import kitti_train_command

        if data:
            fail("give either --data or --kitti-bev, not both")
        history = _guard(kitti_train_command, out, settings, kitti_bev, encoder or KITTI_ENCODER, kitti_copies,
                         simulation=kitti_sim, overwrite=overwrite, inputs=[Input(config, "--config")])
    else:
        if kitti_sim:
            fail("--kitti-sim needs --kitti-bev")
        history = _guard(train_command, out, settings, data=data or None, overwrite=overwrite,
                         inputs=[Input(config, "--config")])
    console.print(f"wrote {out} (loss curve {out.with_suffix('.png')}); final train loss "
                  f"{history.train_loss[-1]:.4f}", highlight=False, soft_wrap=True)


@app.command("eval")
def evaluate(
    checkpoint: Optional[Path] = typer.Argument(None, help="P-GAT checkpoint (default: the shipped one)"),
    out: Path = typer.Option(Path("results/eval"), "--out", "-o", help="folder for the report and recall plot"),
    data: Optional[List[Path]] = typer.Option(None, help="keynode files (npz / reference pickle); default: held-out simulated worlds"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML with data / eval sections"),
    worlds: Optional[str] = typer.Option(None, help="simulated world seeds to evaluate on "
                                         f"(default {','.join(map(str, LEARNING.data.eval_worlds))})"),
    protocol: str = typer.Option("multi-session", help="multi-session or single-session"),
    calibrate: bool = typer.Option(False, help="also replay the live detector and suggest its min_probability"),
    kitti_bev: Optional[List[Path]] = typer.Option(None, help="KITTI BEV folders to evaluate on (keynodes every --spacing m, "
                                                   "descriptors of the checkpoint's encoder)"),
    spacing: float = typer.Option(5.0, min=0.01, help="KITTI BEV keynode spacing, metres"),
    encoder: Optional[str] = typer.Option(None, help="encoder of the KITTI BEV descriptors (must be the checkpoint's; default: it)"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="also write the report (base and P-GAT AR@1, AR@1%, "
                                            "queries, protocol settings) to this JSON file"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace this protocol's report and plot in --out (and "
                                   "--json) when pgat-slam wrote them"),
) -> None:
    """Place recognition: base descriptor vs P-GAT, AR@1, AR@1%, recall@N curve."""
    from pgat_slam.io.output_files import Input
    from pgat_slam.learning.settings import load_learning_config, set_options
    from pgat_slam.place.pgat_detector import default_checkpoint
    from pipelines.evaluate import eval_command

    if protocol not in ("multi-session", "single-session"):
        fail(f"unknown protocol '{protocol}'; choose multi-session or single-session")
    checkpoint = checkpoint or default_checkpoint()
    if checkpoint is None:
        fail("no checkpoint given and none ships with this install (train one with `pgat-slam train`)")
    settings = _guard(load_learning_config, config)
    _guard(set_options, settings.data, "data", eval_worlds=None if worlds is None else _ints(worlds, "--worlds"))
    sequences = None
    if kitti_bev:
        from pipelines.evaluate import kitti_eval_sequences

        if data:
            fail("give either --data or --kitti-bev, not both")
        sequences = _guard(kitti_eval_sequences, checkpoint, kitti_bev, encoder, spacing)
    report = _guard(eval_command, checkpoint, out, settings, data=data or None, protocol=protocol, calibrate=calibrate,
                    sequences=sequences, overwrite=overwrite, json_out=json_out,
                    inputs=[Input(config, "--config"), *(Input(d, "--kitti-bev") for d in kitti_bev or ())])
    table = Table(title=f"place recognition ({protocol})")
    for col in ("method", "AR@1 [%]", "AR@1% [%]"):
        table.add_column(escape(col))
    for name in ("base", "pgat"):
        r = report.get(name, {})
        table.add_row(name, _fmt(r.get("ar1"), ".1f"), _fmt(r.get("ar1_percent"), ".1f"))
    _table_console().print(table)
    if calibrate:
        cal = report["detector_calibration"]
        console.print(f"live detector: {cal['candidates']} candidates, suggested detector.pgat.min_probability "
                      f"{cal['suggested_min_probability']} (at most {cal['max_false_rate']:.0%} beyond the radius)",
                      highlight=False, soft_wrap=True)
    console.print(f"report: {out}", highlight=False, soft_wrap=True)


@app.command("dump-config")
def dump_config_cmd(
    out: Optional[Path] = typer.Argument(None, help="file to write (default: stdout)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="start from this YAML instead of the defaults"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace OUT when pgat-slam wrote it"),
) -> None:
    """Print (or write) the full configuration with every default."""
    from pgat_slam.config import dump_config, load_config
    from pgat_slam.io.output_files import YAML_HEADER, Input, Output, claim_outputs
    from pgat_slam.io.poses import write_text_atomic

    text = dump_config(_guard(load_config, config))
    if out is None:
        sys.stdout.write(text)
        return
    if out.is_dir():
        fail(f"{out} is a folder; give a file name such as {out / 'config.yaml'}")
    with _guard(claim_outputs, [Output(out, "OUT", kind="config")], [Input(config, "--config")], overwrite):
        _guard(write_text_atomic, out, f"{YAML_HEADER} (pgat-slam dump-config)\n{text}")


if __name__ == "__main__":
    app()
