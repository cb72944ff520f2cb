"""``python -m benchmarks.multisession``: issue 16's multi-session check in one command.

For each simulated world (default: 0, the demo world, and 9 and 10, which no training (worlds 1-6),
model choice (held-out worlds 7, 8) or development suite (seeds 0-2 of the sensor profiles) has used):
1. simulate sessions 0, 1, 2 of its route (``--length`` m; sessions differ by moved parked cars and
   sensor noise, and with ``--traffic`` sessions 1 and 2 drive the same streets at other speeds, another
   day's slow-downs; cached under ``--work``);
2. run session 0 and save its map (the descriptor back end's; ``run --save-map``);
3. run sessions 1 and 2 against that map with both back ends (``run --map --compare``) and, on the same
   odometry in the same pass, each back end without the map (``<name>_alone``): the single-session
   loop-closed ATE the map-frame ATE is compared with.
Then the real check: hku1_livox_loop split into its first and second half (scans 0-156, 157-313) as two
sessions (each run starts from the identity; the reference is used for assessment only) with
``configs/livox_handheld.yaml``.

Besides the runs' own outputs (under ``--work``) it writes ``OUT/multisession.json`` and ``.md`` (the
table, with date, machine and commit), ``OUT/multisession_w0s1.png`` (the world 0 session 1 run: prior
map, new session, inter-session edges, drawn with matplotlib from the run's outputs) and, per case, how
the consistency check's support (``consistency.min_support``) would have decided the first localisation on the
same verified closures (``replay_localisation``).
"""

from __future__ import annotations

import json
import os
import sys
import typing
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from benchmarks.common import REPO, machine_info

WORLDS = "0,9,10"
HKU1 = REPO.parent / "shared" / "data" / "real" / "hku1_livox_loop"
LIVOX_CONFIG = REPO / "configs" / "livox_handheld.yaml"
SWEEP_SUPPORT = (2, 3, 4)
REUSE = False  # --reuse: complete runs already in --work are read back (set in each worker process)

app = typer.Typer(add_completion=False)


def simulated(work: Path, world: int, session: int, length: float, traffic: int = 0) -> Path:
    """The simulated session (cached: a finished one is kept by its marker); ``traffic`` > 0 draws the route's
    slow-downs anew (``route.traffic``)."""
    from pgat_slam.config import load_simulation_config
    from pgat_slam.simulation import simulate

    path = work / "sim" / (f"w{world}s{session}_{length:g}m" + (f"_t{traffic}" if traffic else ""))
    if not (path / ".benchmark-done").is_file():
        cfg = load_simulation_config(None, tiny=False, seed=world, session=session, variant=None, length=length,
                                     traffic=traffic)
        simulate(path, cfg, overwrite=True, progress=False)
        (path / ".benchmark-done").write_text("")
    return path


def hku1_halves(work: Path) -> tuple[Path, Path] | None:
    """Two folders of symlinks to the halves of hku1's scans, each with its halves of times.txt and the
    reference (gt.txt); None without the data."""
    scans = sorted((HKU1 / "Scans").glob("*.pcd")) if HKU1.is_dir() else []
    if not scans:
        return None
    times = (HKU1 / "times.txt").read_text().splitlines()
    gt = (HKU1 / "optimized_poses.txt").read_text().splitlines()
    half = len(scans) // 2
    out = []
    for name, part in (("first", slice(0, half)), ("second", slice(half, len(scans)))):
        folder = work / "hku1" / name
        (folder / "Scans").mkdir(parents=True, exist_ok=True)
        for k, src in enumerate(scans[part]):
            link = folder / "Scans" / f"{k:06d}.pcd"
            if not link.is_symlink():
                link.symlink_to(src)
        (folder / "Scans" / "times.txt").write_text("\n".join(times[part]) + "\n")
        (folder / "gt.txt").write_text("\n".join(gt[part]) + "\n")
        out.append(folder)
    return out[0], out[1]


def run(seq_path: Path, out: Path, config, detectors: list[str], *, gt: Path | None = None, prior=None,
        map_path: Path | None = None, save_map: Path | None = None, rrd: Path | None = None,
        single_session_too: bool = False) -> dict:
    """One ``pgat-slam run`` in this process; returns its metrics. With ``REUSE`` set (``--reuse``), a complete
    earlier run in ``out`` (and its saved map) is read back instead (marked ``reused`` with its date)."""
    from pgat_slam.io.datasets import open_sequence
    from pipelines.run import run_sequence

    done = out / "metrics.json"
    if REUSE and done.is_file() and (save_map is None or save_map.is_file()):
        m = json.loads(done.read_text())
        if m.get("complete", True):
            m["reused"] = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(done.stat().st_mtime))
            return m
    seq = open_sequence(seq_path, gt=gt)
    return run_sequence(seq, out, config, detectors, overwrite=True, rrd=rrd, progress=False, prior_map=prior,
                        map_path=map_path, save_map=save_map, single_session_too=single_session_too)


def ate(metrics: dict, name: str) -> float | None:
    row = metrics.get("trajectories", {}).get(name) or {}
    return row.get("ate_m")


def session_rows(case: str, metrics: dict, map_metrics: dict | None) -> list[dict]:
    """Table rows of one run against a map: one per multi-session back end."""
    ms = metrics["multisession"]
    rows = []
    for name, r in ms["backends"].items():
        rows.append({
            "case": case, "backend": name, "status": r["status"],
            "relocalised_after_keynodes": r["relocalised_after_keynodes"], "relocalised_after_m": r["relocalised_after_m"],
            "inter_verified": r["inter_candidates_verified"], "inter_kept": r["inter_kept"],
            "inter_true": r.get("inter_true"), "inter_false": r.get("inter_false"),
            "inter_false_before_gnc": r.get("inter_false_before_gnc"),
            "ate_map_frame_m": r["ate_map_frame_m"], "map_ate_m": r["map_ate_m"],
            "single_session_ate_m": ate(metrics, name + "_alone"), "odometry_ate_m": ate(metrics, "odometry"),
            "map_keynodes": ms["map_keynodes"], "keynodes": metrics.get("keynodes"),
            "wall_s": round(metrics["timing_s"]["wall"], 1), "reused": metrics.get("reused"),
        })
    return rows


def replay_rows(case: str, run_dir: Path, seq_name: str, map_path: Path, config) -> list[dict]:
    """How every ``consistency.min_support`` of the sweep decides the first localisation on this run's verified
    inter-session closures."""
    from pgat_slam.multisession.localiser import replay_localisation
    from pgat_slam.multisession.map_file import load_map
    from pgat_slam.io.poses import read_poses

    prior = load_map(map_path, config)
    records = json.loads((run_dir / "inter_session_candidates.json").read_text())
    odom, _ = read_poses(run_dir / f"{seq_name}_odometry_poses_kitti.txt")
    session_gt = None
    sim_poses = Path(json.loads((run_dir / "metrics.json").read_text()).get("reference", {}).get("file") or "")
    if sim_poses.is_file() and prior.reference is not None and prior.T_world_map is not None:
        session_gt, _ = read_poses(sim_poses)
    rows = []
    for name, recs in records.items():
        for support in SWEEP_SUPPORT:
            cfg = config.model_copy(deep=True)
            cfg.consistency.min_support = support
            got = replay_localisation(recs, odom, prior, cfg)
            row = {"case": case, "backend": name, "min_support": support,
                   "relocalised_after_m": got["travel_m"], "localising_closures": len(got["closures"])}
            if session_gt is not None:
                row["localising_false"] = sum(not _true(r, prior, session_gt) for r in got["closures"])
            rows.append(row)
    return rows


def _true(record: dict, prior, session_gt: np.ndarray) -> bool:
    """A verified inter-session closure against both references (1 m / 3 deg)."""
    from pgat_slam.assessment import POSE_CONSISTENT_DEG, POSE_CONSISTENT_M
    from pgat_slam.metrics import pose_difference

    T_gt = np.linalg.inv(prior.reference[prior.db.index_of(record["match_id"])]) @ session_gt[record["query_scan"]]
    err_m, err_deg = pose_difference(T_gt, np.asarray(record["T_match_query"]))
    return err_m <= POSE_CONSISTENT_M and err_deg <= POSE_CONSISTENT_DEG


def _fmt(x, digits: int = 2) -> str:
    if x is None:
        return "-"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = ["# Multi-session (issue 16)", "",
             f"`{result['command']}`: {m['date']}, {result['wall_s'] / 60:.1f} min; {m['cpu']}, {m['logical_cores']} "
             f"logical cores; load average {m['load_average_1_5_15']} at the start; commit {m['git_commit']}.", "",
             *([f"Runs read back from earlier invocations of the same code (`--reuse`): "
                + ", ".join(sorted({f"{r['case']} ({r['reused']} UTC)" for r in result["rows"] if r.get("reused")})), ""]
               if any(r.get("reused") for r in result["rows"]) else []),
             "| case | back end | status | relocalised after | inter-session kept / true / false (false before GNC) "
             "| ATE in the map frame [m] (map's own) | single-session loop-closed ATE [m] | odometry ATE [m] |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["rows"]:
        reloc = ("-" if r["relocalised_after_m"] is None
                 else f"{r['relocalised_after_keynodes']} keynodes / {r['relocalised_after_m']:.0f} m")
        closures = (f"{r['inter_kept']} / {_fmt(r['inter_true'])} / {_fmt(r['inter_false'])} "
                    f"({_fmt(r['inter_false_before_gnc'])})")
        ate_map = "-" if r["ate_map_frame_m"] is None else f"{r['ate_map_frame_m']:.3f} ({_fmt(r['map_ate_m'], 3)})"
        lines.append(f"| {r['case']} | {r['backend']} | {r['status']} | {reloc} | {closures} | {ate_map} "
                     f"| {_fmt(r['single_session_ate_m'], 3)} | {_fmt(r['odometry_ate_m'], 3)} |")
    lines += ["", "## Done-when checks", ""]
    for c in result["checks"]:
        lines.append(f"- {c}")
    if result.get("replay"):
        lines += ["", "## The consistency check's support on the same verified closures",
                  "(`replay_localisation`: metres of travel before localisation, and false closures among those that "
                  "localised it, for each `consistency.min_support`; '-' = never localised)", ""]
        lines += ["| case | back end | " + " | ".join(f"min_support {s}" for s in SWEEP_SUPPORT) + " |",
                  "| --- | --- | " + " | ".join("---" for _ in SWEEP_SUPPORT) + " |"]
        groups: dict[tuple, dict] = {}
        for r in result["replay"]:
            groups.setdefault((r["case"], r["backend"]), {})[r["min_support"]] = r
        for (case, backend), by_support in groups.items():
            cells = []
            for s in SWEEP_SUPPORT:
                r = by_support[s]
                cells.append("-" if r["relocalised_after_m"] is None else
                             f"{r['relocalised_after_m']:.0f} m" + (f", {r['localising_false']} false"
                                                                    if r.get("localising_false") else ""))
            lines.append(f"| {case} | {backend} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def checks(rows: list[dict]) -> list[str]:
    """The issue's Done-when lines, judged on the rows."""
    out = []
    sim = [r for r in rows if r["case"].startswith("world")]
    if sim:
        reloc = [r for r in sim if r["relocalised_after_m"] is not None and r["relocalised_after_m"] <= 100.0]
        false = [r for r in sim if r["inter_false"]]
        worse = [r for r in sim if r["ate_map_frame_m"] is None or r["single_session_ate_m"] is None
                 or r["ate_map_frame_m"] > r["single_session_ate_m"]]
        out.append(f"simulated: relocalised within 100 m in {len(reloc)} of {len(sim)} (case, back end) runs")
        out.append(f"simulated: false inter-session closures kept in {len(false)} of {len(sim)} runs"
                   + ("" if not false else f" ({', '.join(r['case'] + ' ' + r['backend'] for r in false)})"))
        out.append(f"simulated: map-frame ATE at most the single-session loop-closed ATE in {len(sim) - len(worse)} of "
                   f"{len(sim)} runs" + ("" if not worse else " (not: " + ", ".join(
                       f"{r['case']} {r['backend']} {_fmt(r['ate_map_frame_m'], 3)} > {_fmt(r['single_session_ate_m'], 3)}"
                       for r in worse) + ")"))
    for r in rows:
        if r["case"].startswith("hku1"):
            out.append(f"hku1 halves, {r['backend']}: {r['status']}"
                       + (f" after {r['relocalised_after_m']:.0f} m" if r["relocalised_after_m"] is not None else "")
                       + f", {r['inter_kept']} kept, {_fmt(r['inter_false'])} false")
    return out


def plot_case(png: Path, run_dir: Path, seq_name: str, map_path: Path, backend: str, config, label: str) -> None:
    """Top-down plot of a run against a map, from its outputs: the prior map's keynode path greyed, the new
    session's trajectory in the map frame, the kept inter-session edges in their own colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pgat_slam.multisession.map_file import load_map
    from pgat_slam.io.poses import read_poses
    from pipelines.multisession import INTER_COLOR, PRIOR_COLOR

    prior = load_map(map_path, config)
    poses, _ = read_poses(run_dir / f"{seq_name}_{backend}_poses_kitti.txt")
    records = json.loads((run_dir / "inter_session_candidates.json").read_text())[backend]
    map_xy = prior.poses[:, :2, 3]
    span = np.ptp(np.concatenate([map_xy, poses[:, :2, 3]]), axis=0) + 1.0
    fig, ax = plt.subplots(figsize=(8, float(np.clip(8 * span[1] / span[0], 3, 9)) + 1))
    ax.plot(map_xy[:, 0], map_xy[:, 1], "-o", color=np.array(PRIOR_COLOR) / 255, ms=3, lw=3, alpha=0.6,
            label=f"prior map (session 0, {len(prior.db)} keynodes)")
    ax.plot(poses[:, 0, 3], poses[:, 1, 3], color="tab:blue", lw=1.2, label="new session (map frame)")
    kept = [r for r in records if r["accepted"]]
    for n, r in enumerate(kept):
        a = prior.poses[prior.db.index_of(r["match_id"])][:2, 3]
        b = poses[r["query_scan"]][:2, 3]
        ax.plot([a[0], b[0]], [a[1], b[1]], color=np.array(INTER_COLOR) / 255, lw=1.5,
                label=f"inter-session closures ({len(kept)})" if n == 0 else None)
    if kept:
        first = poses[kept[0]["query_scan"]][:2, 3]
        ax.plot(*first, "*", color="black", ms=12, label="first inter-session closure kept")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{label} against its prior map ({backend} back end): a plot of the run's outputs", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def world_case(work: Path, world: int, sessions: list[int], length: float, threads: int,
               reuse: bool = False, prior_mode: str = "fixed", traffic: bool = False,
               map_length: float | None = None) -> tuple[list[dict], list]:
    """Session 0 of one world mapped (``map_length`` m of the route, default ``length``), each of ``sessions``
    (``length`` m) run against the map: (rows, cases). With ``traffic`` session s drives the route at other speeds
    (``route.traffic`` s: another day's slow-downs)."""
    from pgat_slam.config import load_config
    from pgat_slam.multisession.map_file import load_map

    _setup(threads, reuse)
    cfg, both = with_prior(load_config(None), prior_mode), ["none", "descriptor", "pgat"]
    map_length = length if map_length is None else map_length
    d0 = work / "runs" / f"w{world}" / ("s0" if map_length == length else f"s0_{map_length:g}m")
    map_path = d0.parent / f"{d0.name}_map.npz"
    run(simulated(work, world, 0, map_length), d0, cfg, ["none", "descriptor"], save_map=map_path)
    prior = load_map(map_path, cfg, both)
    rows, cases = [], []
    for s in sessions:
        seq = simulated(work, world, s, length, s if traffic else 0)
        d = work / "runs" / f"w{world}" / (f"s{s}" + ("" if prior_mode == "fixed" else f"-{prior_mode}")
                                           + ("-traffic" if traffic else "")
                                           + ("" if map_length == length else f"-map{map_length:g}m"))
        m = run(seq, d, cfg, both, prior=prior, map_path=map_path, single_session_too=True,
                rrd=d / "recording.rrd" if (world, s) == (0, 1) else None)
        rows += session_rows(f"world {world} session {s}", m, None)
        cases.append((f"world {world} session {s}", d, m["sequence"], map_path, None))
        print(json.dumps(rows[-2:], default=str), flush=True)
    return rows, cases


def hku1_case(work: Path, threads: int, reuse: bool = False, prior_mode: str = "fixed") -> tuple[list[dict], list]:
    """hku1's first half mapped, its second half run against the map: (rows, cases); empty without the data."""
    from pgat_slam.config import load_config
    from pgat_slam.multisession.map_file import load_map

    _setup(threads, reuse)
    halves = hku1_halves(work)
    if halves is None:
        print(f"skipping hku1: no scans under {HKU1}", flush=True)
        return [], []
    cfg, both = with_prior(load_config(LIVOX_CONFIG), prior_mode), ["none", "descriptor", "pgat"]
    first, second = halves
    map_path = work / "runs" / "hku1" / "first_map.npz"
    run(first / "Scans", work / "runs" / "hku1" / "first", cfg, ["none", "descriptor"], gt=first / "gt.txt",
        save_map=map_path)
    prior = load_map(map_path, cfg, both)
    d = work / "runs" / "hku1" / ("second" if prior_mode == "fixed" else f"second-{prior_mode}")
    m = run(second / "Scans", d, cfg, both, gt=second / "gt.txt", prior=prior, map_path=map_path,
            single_session_too=True)
    return session_rows("hku1 second half", m, None), [("hku1 second half", d, m["sequence"], map_path, LIVOX_CONFIG)]


def with_prior(cfg, mode: str):
    """``cfg`` with ``multisession.prior`` set to ``mode`` (how the map's poses enter the joint graph)."""
    return cfg.model_copy(update={"multisession": cfg.multisession.model_copy(update={"prior": mode})})


def _setup(n: int, reuse: bool) -> None:
    """In a worker process: ``n`` OMP / torch threads, and whether complete runs are reused."""
    global REUSE
    REUSE = reuse
    os.environ["OMP_NUM_THREADS"] = str(n)
    import torch

    torch.set_num_threads(n)


@app.command()
def main(
    worlds: str = typer.Option(WORLDS, help="simulated world seeds (comma-separated)"),
    sessions: str = typer.Option("1,2", help="sessions run against session 0's map"),
    length: float = typer.Option(500.0, help="metres of each simulated route"),
    hku1: bool = typer.Option(True, help="also the real check on hku1's halves (skipped without the data)"),
    work: Path = typer.Option(Path("/tmp/pgat-multisession"), help="simulated sessions and run outputs (cached sims)"),
    out: Path = typer.Option(REPO / "benchmarks" / "results", help="where multisession.json / .md / .png go"),
    threads: int = typer.Option(1, help="OMP / torch threads per process (the machine is shared)"),
    jobs: int = typer.Option(1, help="worlds (and hku1) run in this many processes at once"),
    prior: str = typer.Option("fixed", help="multisession.prior: fixed, loose or graph (the map's own pose graph "
                              "joins the session's)"),
    reuse: bool = typer.Option(False, help="read back complete runs already in --work instead of running them again "
                               "(the table marks them; only for runs of the same code)"),
    traffic: bool = typer.Option(False, "--traffic", help="the simulated sessions after 0 drive the same streets at "
                                 "other speeds (route.traffic: another day's slow-downs), not session 0's"),
    map_length: Optional[float] = typer.Option(None, help="metres of the route session 0 maps (default: --length); "
                                               "longer than the first revisit (about 1.0-1.1 km on worlds 0, 9, 10), "
                                               "the map holds loop closures over the streets the sessions drive"),
) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from pgat_slam.config import MultisessionConfig, load_config

    t0 = time.perf_counter()
    machine = machine_info()
    out.mkdir(parents=True, exist_ok=True)
    modes = typing.get_args(MultisessionConfig.model_fields["prior"].annotation)
    if prior not in modes:  # checked here: the worlds run in other processes
        raise typer.BadParameter(f"--prior must be one of {', '.join(modes)}, not '{prior}'")
    session_list = [int(x) for x in sessions.split(",") if x]
    tasks = [(world_case, (work, int(w), session_list, length, threads, reuse, prior, traffic, map_length))
             for w in worlds.split(",") if w]
    if hku1:
        tasks.append((hku1_case, (work, threads, reuse, prior)))
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        results = [f.result() for f in [pool.submit(fn, *args) for fn, args in tasks]]
    rows = [r for rs, _ in results for r in rs]
    cases = [c for _, cs in results for c in cs]
    replay = []
    for case, d, name, map_path, config_file in cases:
        cfg = load_config(config_file)
        replay += replay_rows(case, d, name, map_path, cfg)
        png = {"world 0 session 1": "multisession_w0s1.png", "hku1 second half": "multisession_hku1.png"}.get(case)
        if png:
            plot_case(out / png, d, name, map_path, "descriptor", cfg, case)
    command = "python -m benchmarks.multisession " + " ".join(sys.argv[1:])
    result = {"command": command, "machine": machine, "worlds": worlds, "sessions": sessions,
              "length_m": length, "map_length_m": map_length or length, "traffic": traffic, "rows": rows, "checks": checks(rows), "replay": replay,
              "wall_s": time.perf_counter() - t0}
    (out / "multisession.json").write_text(json.dumps(result, indent=1, default=str))
    (out / "multisession.md").write_text(markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    app()
