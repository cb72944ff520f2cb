"""``python -m benchmarks.multisession_suite``: the multi-session development suite, one command, one table.

Rows (each: a map session run with ``--save-map``, then a second session run against it with both detectors and,
on the same odometry in the same pass, each detector without the map):
- every real recording of ../shared/data/real that is a scan sequence with a reference, split into sessions
  several ways, with the one config of its sensor class (``benchmarks.suite.SENSOR_CONFIGS``):
  ``halves`` (the first half mapped, the second half the new session), ``mid`` (the first 60 % mapped, the
  session starting mid-route at 30 % and running to the end), ``reversed`` (the first half mapped, the second
  half played backwards: a handheld recording's keyframes are dense enough to be walked back), ``halves-no-times``
  (the halves without their times.txt); split folders of symlinks with the reference (and times) of their scans;
- simulated sessions that take other routes through one world (``--sim``): world seed s, session 0 on route
  variant 0 mapped, session 1 (parked cars moved, other sensor noise, another day's speeds) on a detour of it
  (``RouteConfig.detour``: part of the map's streets, some of them driven the other way, the rest new), or on
  another route variant, for seeds 0-2.

Columns: relocalised after (m of the session's odometry travel), the overlapping travel (m of the session's
reference path within ``OVERLAP_M`` of the map's) and how much of it came before the relocalisation,
inter-session closures kept / true / false (1 m / 3 deg against both references), the map-frame ATE, the session's
single-session loop-closed ATE and the map's own ATE. Writes ``OUT/multisession_suite.{json,md}``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import typer

from benchmarks.common import REPO, machine_info
from benchmarks.suite import SENSOR_CONFIGS

DATA = REPO.parent / "shared" / "data" / "real"
REAL = {"hku1": ("hku1_livox_loop", "livox_handheld", ("halves", "mid", "reversed", "halves-no-times")),
        "riverside": ("mulran_riverside02_ouster", "ouster_keyframes", ("halves", "mid"))}
OVERLAP_M = 5.0  # a session scan within this distance of a map scan (reference positions) is overlapping travel
DETECTORS = ("descriptor", "pgat")
# Simulated routes as long as the single-session suite's car rows: the map's laps close its own loops, and a
# detour shares part of its streets, some of them driven the same way and some the other way.
SIM_LENGTH_M = 1000.0

app = typer.Typer(add_completion=False)


def split(recording: str, how: str, n: int) -> tuple[list[int], list[int]]:
    """Scan indices of the map session and the new session of one split of an n-scan recording."""
    half = n // 2
    if how in ("halves", "halves-no-times"):
        return list(range(half)), list(range(half, n))
    if how == "mid":
        return list(range(int(0.6 * n))), list(range(int(0.3 * n), n))
    if how == "reversed":
        return list(range(half)), list(range(n - 1, half - 1, -1))
    raise ValueError(how)


def session_folder(work: Path, recording: str, name: str, scans: list[int], times: bool) -> Path:
    """A folder of symlinks to the given scans (in that order) with their reference (gt.txt) and times.txt one
    folder above the scans; returns the folder."""
    src = DATA / recording
    files = sorted((src / "Scans").glob("*"))
    files = [f for f in files if f.suffix in (".pcd", ".bin", ".ply")]
    folder = work / recording / name
    (folder / "Scans").mkdir(parents=True, exist_ok=True)
    for k, i in enumerate(scans):
        link = folder / "Scans" / f"{k:06d}{files[i].suffix}"
        if link.is_symlink():
            link.unlink()
        link.symlink_to(files[i].resolve())
    gt = (src / "optimized_poses.txt").read_text().splitlines()
    (folder / "gt.txt").write_text("\n".join(gt[i] for i in scans) + "\n")
    stamps = folder / "times.txt"
    if times:
        t = [float(x) for x in (src / "times.txt").read_text().split()]
        # played backwards, a session's clock still runs forwards: the same gaps in the new order
        out = np.cumsum([0.0] + [abs(t[b] - t[a]) for a, b in zip(scans[:-1], scans[1:])]) + t[scans[0]]
        stamps.write_text("\n".join(f"{x:.6f}" for x in out) + "\n")
    elif stamps.exists():
        stamps.unlink()
    return folder


def overlap(map_ref: np.ndarray, session_ref: np.ndarray, at_scan: int | None) -> tuple[float, float | None]:
    """Metres of the session's reference path within OVERLAP_M of the map's, in all and before scan ``at_scan``."""
    from scipy.spatial import cKDTree

    near = cKDTree(map_ref[:, :3, 3]).query(session_ref[:, :3, 3])[0] <= OVERLAP_M
    steps = np.r_[0.0, np.linalg.norm(np.diff(session_ref[:, :3, 3], axis=0), axis=1)]
    inside = steps * near
    before = None if at_scan is None else float(inside[: at_scan + 1].sum())
    return float(inside.sum()), before


def read_ref(path: Path) -> np.ndarray:
    from pgat_slam.io.poses import read_poses

    return read_poses(path)[0]


def rows_of(case: str, metrics: dict, map_metrics: dict, map_ref: np.ndarray, session_ref: np.ndarray) -> list[dict]:
    ms = metrics["multisession"]
    out = []
    for name, r in ms["backends"].items():
        total, before = overlap(map_ref, session_ref, r.get("relocalised_at_scan"))
        single = (metrics["trajectories"].get(name + "_alone") or {}).get("ate_m")
        out.append({"case": case, "detector": name, "status": r["status"],
                    "relocalised_after_m": r["relocalised_after_m"], "overlap_m": total, "overlap_before_m": before,
                    "inter_kept": r["inter_kept"], "inter_true": r.get("inter_true"), "inter_false": r.get("inter_false"),
                    "inter_false_before_gnc": r.get("inter_false_before_gnc"), "frame_redecided": r.get("frame_redecided"),
                    "ate_map_frame_m": r["ate_map_frame_m"], "single_session_ate_m": single, "map_ate_m": r["map_ate_m"],
                    "odometry_ate_m": (metrics["trajectories"].get("odometry") or {}).get("ate_m"),
                    "map_intra_false": _intra_false(map_metrics), "session_intra_false": _intra_false(metrics, name),
                    "wall_s": round(metrics["timing_s"]["wall"], 1)})
    return out


def _intra_false(metrics: dict, name: str | None = None) -> int | None:
    """False intra-session closures kept by the run's loop-closing back end ``name`` (the first one when None)."""
    loops = metrics.get("loops") or {}
    for k, v in loops.items():
        if (name is None or k == name) and isinstance(v, dict) and "false" in v:
            return v["false"]
    return None


def real_case(work: Path, key: str, how: str, threads: int) -> list[dict]:
    from benchmarks.multisession import _setup, run
    from pgat_slam.config import load_config
    from pgat_slam.multisession.map_file import load_map

    _setup(threads, False)
    recording, sensor, _ = REAL[key]
    if not (DATA / recording / "Scans").is_dir():
        print(f"skipping {recording}: not under {DATA}", flush=True)
        return []
    n = len([f for f in (DATA / recording / "Scans").iterdir() if f.suffix in (".pcd", ".bin", ".ply")])
    map_scans, session_scans = split(recording, how, n)
    times = how != "halves-no-times"
    tag = "-no-times" if not times else ""
    map_dir = session_folder(work, recording, f"map-{how.replace('-no-times', '')}{tag}", map_scans, times)
    ses_dir = session_folder(work, recording, f"session-{how}", session_scans, times)
    cfg = load_config(SENSOR_CONFIGS[sensor])
    runs = work / "runs" / recording / how
    map_path = runs / "map.npz"
    map_metrics = run(map_dir / "Scans", runs / "map", cfg, ["none", "descriptor"], gt=map_dir / "gt.txt",
                      save_map=map_path)
    prior = load_map(map_path, cfg, list(DETECTORS))
    m = run(ses_dir / "Scans", runs / "session", cfg, ["none", *DETECTORS], gt=ses_dir / "gt.txt", prior=prior,
            map_path=map_path, single_session_too=True)
    rows = rows_of(f"{key} {how}", m, map_metrics, read_ref(map_dir / "gt.txt"), read_ref(ses_dir / "gt.txt"))
    print(json.dumps(rows, default=str), flush=True)
    return rows


def sim_case(work: Path, seed: int, variant: int, detour: int, profile: str, length: float | None,
             threads: int) -> list[dict]:
    """Session 0 of world ``seed`` on route variant 0 mapped; session 1 (parked cars moved, other noise) on route
    variant ``variant``, detour ``detour``, against it. ``profile``: a car profile of the simulator
    (``hdl64_car``: the single-session suite's furnished town and car, the default config)."""
    from benchmarks.multisession import _setup, run
    from pgat_slam.config import load_config
    from pgat_slam.multisession.map_file import load_map
    from pgat_slam.simulation.profiles import SENSOR_CLASS, CarProfileConfig, profile_config, simulate_profile

    base = profile_config(profile, seed=seed, length=length)
    if not isinstance(base, CarProfileConfig) or base.keyframes is not None:
        raise typer.BadParameter(f"simulated rows: a car profile that scans every frame (hdl64_car), not {profile}")
    _setup(threads, False)
    cfg = load_config(SENSOR_CONFIGS[SENSOR_CLASS[profile]])
    seqs = []
    for session, v, d in ((0, 0, 0), (1, variant, detour)):
        path = work / "sim" / f"{profile}_w{seed}s{session}v{v}{f'd{d}' if d else ''}_{length or 0:g}"
        if not (path / ".done").is_file():
            sim = base.sim.model_dump()
            sim["session"], sim["route"] = session, {**sim["route"], "variant": v, "detour": d}
            simulate_profile(path, base.model_copy(update={"sim": type(base.sim).model_validate(sim)}),
                             overwrite=True, progress=False)
            (path / ".done").write_text("")
        seqs.append(path)
    route = f"detour {detour}" if detour else f"route {variant}"
    runs = work / "runs" / "sim" / f"{profile}_w{seed}v{variant}{f'd{detour}' if detour else ''}_{length or 0:g}"
    map_path = runs / "map.npz"
    map_metrics = run(seqs[0], runs / "map", cfg, ["none", "descriptor"], save_map=map_path)
    prior = load_map(map_path, cfg, list(DETECTORS))
    m = run(seqs[1], runs / "session", cfg, ["none", *DETECTORS], prior=prior, map_path=map_path,
            single_session_too=True)
    from pgat_slam.io.datasets import open_sequence

    map_ref, ses_ref = (np.asarray(open_sequence(s).gt_poses) for s in seqs)
    rows = rows_of(f"sim {profile} world {seed} {route}", m, map_metrics, map_ref, ses_ref)
    print(json.dumps(rows, default=str), flush=True)
    return rows


def _f(x, d=2) -> str:
    if x is None:
        return "-"
    return f"{x:.{d}f}" if isinstance(x, float) else str(x)


def checks(rows: list[dict]) -> list[str]:
    false = [r for r in rows if r["inter_false"]]
    out = [f"false inter-session closures kept: {sum(r['inter_false'] or 0 for r in rows)} in {len(false)} of "
           f"{len(rows)} rows" + ("" if not false else " (" + ", ".join(f"{r['case']} {r['detector']}" for r in false) + ")")]
    big = [r for r in rows if r["overlap_m"] >= 30.0]
    ok = [r for r in big if r["overlap_before_m"] is not None and r["overlap_before_m"] <= 30.0]
    out.append(f"rows overlapping by >= 30 m: {len(big)}; relocalised within 30 m of overlapping travel: {len(ok)}"
               + ("" if len(ok) == len(big) else " (not: " + ", ".join(f"{r['case']} {r['detector']}" for r in big
                                                                      if r not in ok) + ")"))
    sim = [r for r in rows if r["case"].startswith("sim")]
    if sim:
        good = [r for r in sim if r["ate_map_frame_m"] is not None and r["single_session_ate_m"] is not None
                and r["ate_map_frame_m"] <= r["single_session_ate_m"]]
        out.append(f"simulated other-route rows with map-frame ATE <= single-session ATE: {len(good)} of {len(sim)}")
    return out


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = ["# Multi-session development suite", "",
             f"`{result['command']}`: {m['date']}, {result['wall_s'] / 60:.1f} min; {m['cpu']}, {m['logical_cores']} "
             f"logical cores; load average {m['load_average_1_5_15']} at the start; commit {m['git_commit']}.", "",
             "| case | detector | status | relocalised after [m] | overlap [m] (before relocalising) "
             "| inter kept / true / false (before GNC) | frame re-decided | map-frame ATE [m] | single-session ATE [m] "
             "| map's ATE [m] |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["rows"]:
        lines.append(f"| {r['case']} | {r['detector']} | {r['status']} | {_f(r['relocalised_after_m'], 1)} "
                     f"| {r['overlap_m']:.0f} ({_f(r['overlap_before_m'], 1)}) "
                     f"| {r['inter_kept']} / {_f(r['inter_true'])} / {_f(r['inter_false'])} "
                     f"({_f(r['inter_false_before_gnc'])}) | {_f(r['frame_redecided'])} | {_f(r['ate_map_frame_m'], 3)} "
                     f"| {_f(r['single_session_ate_m'], 3)} | {_f(r['map_ate_m'], 3)} |")
    lines += ["", "## Done-when checks", ""] + [f"- {c}" for c in result["checks"]]
    return "\n".join(lines) + "\n"


@app.command()
def main(
    real: str = typer.Option("hku1:halves,hku1:mid,hku1:reversed,hku1:halves-no-times,riverside:halves,riverside:mid",
                             help="recording:split rows (recordings: " + ", ".join(REAL) + ")"),
    sim: str = typer.Option(",".join(f"hdl64_car:{s}:0:1" for s in range(3)),
                            help="simulated rows profile:seed:variant[:detour], comma-separated (session 1 on route "
                            "variant v, detour d, against session 0 on variant 0); empty: none"),
    sim_length: float = typer.Option(SIM_LENGTH_M, help="m of each simulated route (0: the profile's default)"),
    work: Path = typer.Option(Path("/tmp/pgat-multisession-suite"), help="split folders, simulations, run outputs"),
    out: Path = typer.Option(REPO / "benchmarks" / "results", help="where multisession_suite.json / .md go"),
    threads: int = typer.Option(1, help="OMP / torch threads per process"),
    jobs: int = typer.Option(2, help="rows run in this many processes at once"),
) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    t0 = time.perf_counter()
    machine = machine_info()
    # the simulated rows first: they are the longest, and the pool takes the tasks in order
    tasks = [(sim_case, (work, int(s), int(v), int(d[0]) if d else 0, p, sim_length or None, threads))
             for p, s, v, *d in (x.split(":") for x in sim.split(",") if x)]
    tasks += [(real_case, (work, k, h, threads)) for k, h in (x.split(":") for x in real.split(",") if x)]
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        rows = [r for f in [pool.submit(fn, *a) for fn, a in tasks] for r in f.result()]
    result = {"command": "python -m benchmarks.multisession_suite " + " ".join(sys.argv[1:]), "machine": machine,
              "rows": rows, "checks": checks(rows), "wall_s": time.perf_counter() - t0}
    out.mkdir(parents=True, exist_ok=True)
    (out / "multisession_suite.json").write_text(json.dumps(result, indent=1, default=str))
    (out / "multisession_suite.md").write_text(markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    app()
