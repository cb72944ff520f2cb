"""``python -m benchmarks.suite``: every real recording with a trajectory and simulator seeds of every profile,
each with the one config of its sensor class, pgat-slam (``--compare``) next to KISS-SLAM, in one table.

Rows: the real recordings in ../shared/data/real that are scan sequences (hku1_livox_loop, mulran_riverside02_ouster
with their reference poses; kitti_raw_hdl64_short without one: odometry sanity and speed only), then seeds 0, 1, 2 of
each simulator profile (pgat_slam.simulation.profiles). Per row: pgat-slam's odometry-only, descriptor-detector and
P-GAT trajectories from one ``--compare`` run (ATE, rotation error, closures kept / true / false, recall, scans/s
of that run), and KISS-SLAM on the same scans (its defaults; on hand-held walks max_range 40 m, local maps split
every 10 m, no deskew), through ``--kiss-slam-python`` as benchmarks/run.py does. Flags: odometry diverged
(rotation error over 5 deg), a kept closure that is false, loop-closed ATE above KISS-SLAM's.

Every row is run again with its scans' times removed (``<name>_notimes``: a plain folder of links to the scan
files, the reference given with --gt), since many users export scans without times; the ``times`` and
``flagged`` columns say where pgat-slam's times came from and whether it called its odometry untrusted, and the
flags name a diverged run it did not flag and a flag on a run that did not diverge (a false alarm).

Cached (under ~/.cache/pgat-slam/suite, or $PGAT_SLAM_CACHE/suite): simulated sequences, keyed by profile, seed
and the hash of their simulation config; KISS-SLAM's results, keyed by sequence, scan count and its config.
pgat-slam always runs afresh (that is what the suite measures); its output folders stay in the cache's runs/.

Writes benchmarks/results/suite.json, suite.md (the table, machine, date, load) and suite.png (ATE per sequence,
pgat-slam vs KISS-SLAM); ``--quick`` writes suite_quick.*, ``--only NAME`` suite_only_NAME.* (never the full
table's files).
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from benchmarks.common import REPO, WorkerError, can_import, machine_info, run_worker

DATA = REPO / ".." / "shared" / "data" / "real"
RESULTS = REPO / "benchmarks" / "results"

# The one pipeline config of each sensor class (None: the default config, for HDL-64-like cars).
SENSOR_CONFIGS: dict[str, Path | None] = {
    "livox_handheld": REPO / "configs" / "livox_handheld.yaml",
    "ouster_keyframes": REPO / "configs" / "ouster_keyframes.yaml",
    "hdl64_car": None,
}
# KISS-SLAM's settings per sensor class: its defaults, except on short hand-held walks (as issue 12's table).
KISS_SLAM_SETTINGS: dict[str, dict] = {
    "livox_handheld": {"odometry": {"preprocessing": {"max_range": 40.0, "deskew": False}},
                       "local_mapper": {"splitting_distance": 10.0}},
    "ouster_keyframes": {},
    "hdl64_car": {},
}


KISS_SLAM_DEFAULT_MAX_RANGE = 100.0  # KissSLAMConfig's odometry.preprocessing.max_range


def kiss_slam_config(sensor: str) -> dict:
    """KISS-SLAM's config for a sensor class, completed as its own ``load_config`` does (the worker validates the
    dict directly): voxel size max_range / 100 and the occupancy map's range = max_range."""
    cfg = json.loads(json.dumps(KISS_SLAM_SETTINGS[sensor]))
    max_range = cfg.get("odometry", {}).get("preprocessing", {}).get("max_range", KISS_SLAM_DEFAULT_MAX_RANGE)
    cfg.setdefault("odometry", {}).setdefault("mapping", {}).setdefault("voxel_size", max_range / 100.0)
    cfg.setdefault("occupancy_mapper", {}).setdefault("max_range", max_range)
    return cfg


@dataclass(frozen=True)
class RealSequence:
    name: str
    scans: str  # folder under DATA
    reference: str | None  # pose file under DATA
    sensor: str


REAL = (
    RealSequence("hku1_livox_loop", "hku1_livox_loop/Scans", "hku1_livox_loop/optimized_poses.txt", "livox_handheld"),
    RealSequence("mulran_riverside02_ouster", "mulran_riverside02_ouster/Scans",
                 "mulran_riverside02_ouster/optimized_poses.txt", "ouster_keyframes"),
    RealSequence("kitti_raw_hdl64_short", "kitti_raw_hdl64_short", None, "hdl64_car"),
)
SEEDS, QUICK_SEEDS = (0, 1, 2), (0,)
# Route lengths, m (None: the profile's default). --quick: shorter routes, and real recordings cut short.
# hdl64_car: 1 km (about 33 revisit keynodes); its default 500 m revisits only the last ~80 m (2-3 revisit
# keynodes), which leaves loop closure almost nothing to do on a route that drifts ~0.3 m.
LENGTHS: dict[str, float | None] = {"livox_handheld": 60.0, "ouster_keyframes": None, "hdl64_car": 1000.0}
QUICK_LENGTHS: dict[str, float] = {"livox_handheld": 20.0, "ouster_keyframes": 200.0, "hdl64_car": 60.0}
QUICK_REAL_MAX_SCANS = 30
DIVERGED_DEG = 5.0
DIVERGED_ATE_RATIO = 2.0  # odometry ATE over this many times KISS-SLAM's: diverged too ...
DIVERGED_ATE_FLOOR_M = 1.0  # ... and over this (KISS-SLAM closes loops: 0.3 m against its 0.15 m is no divergence)
FALSE_ALARM_RATIO = 1.5  # flagged untrusted with an odometry ATE within this many times KISS-SLAM's: a false alarm
DETECTORS = ("descriptor", "pgat")
VEHICLE_CLASSES = ("hdl64_car", "ouster_keyframes")  # references checked for side-slip (benchmarks.reference_check)

# How the suite starts pgat-slam: the CLI module, run in a fresh interpreter (retarget here if the CLI moves).
PGAT_SLAM_CLI = "pipelines.cli"  # the CLI module the suite drives (python -m PGAT_SLAM_CLI run ...)


def run_pgat_slam(sequence: Path, out_dir: Path, config: Path | None, gt: Path | None, max_scans: int | None,
                  timeout_s: float) -> dict:
    """``pgat-slam run SEQUENCE --compare`` in a subprocess; returns its metrics.json."""
    cmd = [sys.executable, "-m", PGAT_SLAM_CLI, "run", str(sequence), "--out", str(out_dir), "--compare",
           "--overwrite", "--no-progress"]
    cmd += ["--config", str(config)] if config is not None else []
    cmd += ["--gt", str(gt)] if gt is not None else []
    cmd += ["--max-scans", str(max_scans)] if max_scans is not None else []
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode not in (0, 3):  # 3: outputs written, odometry untrusted (the table flags it)
        tail = " | ".join(proc.stderr.strip().splitlines()[-3:])
        raise RuntimeError(f"pgat-slam exited with {proc.returncode}: {tail}")
    return json.loads((out_dir / "metrics.json").read_text())


# -- the rows --------------------------------------------------------------------------------------------
@dataclass
class Row:
    name: str
    sensor: str
    kind: str  # "real" or "sim"
    max_scans: int | None = None
    scans_dir: Path | None = None
    reference: Path | None = None
    profile: str | None = None
    seed: int | None = None
    length: float | None = None
    times: bool = True  # False: the same scans with their times removed (a plain folder of the scan files)
    result: dict = field(default_factory=dict)


NO_TIMES = "_notimes"  # suffix of the rows whose scans are fed without times


def suite_rows(quick: bool, times_removed: bool = True) -> list[Row]:
    """Every real recording and simulator seed; with ``times_removed`` each again without its times (the rows
    of a real recording without times of its own are not repeated)."""
    rows = _rows_with_times(quick)
    if times_removed:
        rows += [Row(**{**r.__dict__, "name": r.name + NO_TIMES, "times": False, "result": {}}) for r in rows
                 if r.kind == "sim" or (r.scans_dir is not None and _has_times(r.scans_dir))]
    return rows


def _has_times(scans: Path) -> bool:
    from pgat_slam.io.datasets import open_sequence

    return open_sequence(scans).times is not None


def _rows_with_times(quick: bool) -> list[Row]:
    from pgat_slam.simulation.profiles import PROFILES, SENSOR_CLASS

    rows = []
    for r in REAL:
        if not (DATA / r.scans).is_dir():
            continue
        cut = QUICK_REAL_MAX_SCANS if quick and r.reference is not None else None
        rows.append(Row(r.name, r.sensor, "real", cut, DATA / r.scans, DATA / r.reference if r.reference else None))
    for profile in PROFILES:
        for seed in QUICK_SEEDS if quick else SEEDS:
            length = QUICK_LENGTHS[profile] if quick else LENGTHS[profile]
            rows.append(Row(f"sim_{profile}_s{seed}", SENSOR_CLASS[profile], "sim", profile=profile, seed=seed,
                            length=length))
    return rows


def cache_root(cache: Path | None) -> Path:
    base = cache or Path(os.environ.get("PGAT_SLAM_CACHE", Path.home() / ".cache" / "pgat-slam"))
    return Path(base) / "suite"


def _hash(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def simulated_sequence(row: Row, cache: Path) -> Path:
    """The row's simulated sequence, from the cache or simulated now (keyed by profile, seed, config hash)."""
    from pgat_slam.io.datasets import SIM_MARKER
    from pgat_slam.simulation.profiles import VERSION, profile_config, simulate_profile

    cfg = profile_config(row.profile, seed=row.seed, length=row.length)
    path = cache / "sim" / f"{row.profile}-s{row.seed}-{_hash([VERSION, cfg.model_dump(mode='json')])}"
    if not (path / SIM_MARKER).is_file():
        simulate_profile(path, cfg, progress=False, overwrite=True)
    return path


def timeless_view(sequence: Path, cache: Path, name: str) -> Path:
    """The sequence's scan files as a plain folder of symbolic links with nothing else beside them: no
    times.txt, no simulator marker (its reference is then given with --gt), the way many users export scans."""
    from pgat_slam.io.datasets import open_sequence

    seq = open_sequence(sequence)
    files = [Path(f) for f in seq.dataset.scan_files]
    view = cache / "notimes" / name / "scans"
    # reused only when every link points at this sequence's own file (a re-simulated row keeps its file names)
    if view.is_dir() and sorted(p.name for p in view.iterdir()) == sorted(f.name for f in files) \
            and all((view / f.name).resolve() == f.resolve() for f in files):
        return view
    view.mkdir(parents=True, exist_ok=True)
    for old in view.iterdir():
        old.unlink()
    for f in files:
        (view / f.name).symlink_to(f.resolve())
    return view


def _sequence_identity(path: Path) -> dict:
    """What a KISS-SLAM result depends on: the scan files (names and sizes) of the sequence."""
    scan_dir = path / "velodyne" if (path / "velodyne").is_dir() else path
    files = sorted((f.name, f.stat().st_size) for f in scan_dir.iterdir() if f.is_file())
    return {"path": str(path.resolve()), "files": _hash(files)}


def run_kiss_slam(row: Row, sequence: Path, gt_poses: np.ndarray | None, python: str, cache: Path,
                  timeout_s: float) -> dict:
    """KISS-SLAM's trajectory and closures on the row's scans (cached by sequence + its config)."""
    from benchmarks.common import _trajectory, kiss_slam_closure_truth

    config = kiss_slam_config(row.sensor)
    key = _hash({"sequence": _sequence_identity(sequence), "max_scans": row.max_scans, "config": config})
    entry = cache / "kiss_slam" / f"{row.name.removesuffix(NO_TIMES)}-{key}"
    if (entry / "result.json").is_file():
        result = json.loads((entry / "result.json").read_text())
        poses = np.load(entry / "poses.npy")
        cached = True
    else:
        entry.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="pgat-suite-") as tmp:
            spec = {"worker": "kiss_slam", "sequence": str(sequence),
                    "gt": str(row.reference) if row.reference else None, "max_scans": row.max_scans,
                    "kiss_slam_config": config, "poses_out": str(Path(tmp) / "poses.npy")}
            result = run_worker(spec, python=python, timeout_s=timeout_s)
            poses = np.load(spec["poses_out"])
        np.save(entry / "poses.npy", poses)
        (entry / "result.json").write_text(json.dumps(result))
        cached = False
    n = result["scans"]
    gt = None if gt_poses is None else gt_poses[:n]
    out = {"scans": n, "fps": n / result["wall_s"], "wall_s": result["wall_s"], "cached": cached,
           "local_maps": result["local_maps"], "trajectory": _trajectory(gt, poses), "config": config}
    out["loops"] = kiss_slam_closure_truth(result["closures"], gt) if gt is not None else {"kept": len(result["closures"])}
    return out, poses


def rotation_drift_deg(gt: np.ndarray, est: np.ndarray) -> float | None:
    """Largest rotation error of ``est`` (N, 4, 4) against ``gt`` with both taken relative to their first pose, deg.

    Unlike the rotation part of the SE(3)-aligned ATE this needs no alignment, whose rotation is undetermined
    about the direction of travel on short, straight sequences (where it can report a large rotation error for
    an odometry that is right: docs/results/suite.md, "Notes carried from the code").
    """
    valid = np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)
    if valid.sum() < 2:
        return None
    gt, est = gt[valid], est[valid]
    r_gt = np.einsum("ji,njk->nik", gt[0, :3, :3], gt[:, :3, :3])  # R_gt0^T R_gt_i
    r_est = np.einsum("ji,njk->nik", est[0, :3, :3], est[:, :3, :3])
    err = np.einsum("nji,njk->nik", r_gt, r_est)
    cos = np.clip((np.trace(err, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).max())


def _odometry_poses(run_dir: Path) -> np.ndarray | None:
    from pgat_slam.io.poses import read_poses

    files = sorted(run_dir.glob("*_odometry_poses_kitti.txt"))
    return read_poses(files[0])[0] if files else None


def _odometry_vs(run_dir: Path, other: np.ndarray) -> float | None:
    """Without a reference: ATE of pgat-slam's odometry against KISS-SLAM's trajectory (a sanity check)."""
    from pgat_slam.metrics import trajectory_metrics

    odom = _odometry_poses(run_dir)
    return trajectory_metrics(other, odom)["ate_m"] if odom is not None and len(odom) == len(other) >= 3 else None


def reference_prefix(gt: np.ndarray, run_dir: Path, kiss_poses: np.ndarray | None) -> dict:
    """The reference's consistent prefix (benchmarks.reference_check: no run of steps sliding sideways to its own
    heading) and, when it is shorter than the sequence, the trajectories' ATE and the odometry's rotation error on
    it: a reference that slid is no measure of the scans after it."""
    from benchmarks.reference_check import MAX_SLIP_DEG, MIN_STEP_M, RUN, consistent_prefix, side_slip_deg
    from pgat_slam.metrics import trajectory_metrics
    from pgat_slam.io.poses import read_poses

    slip, _ = side_slip_deg(gt, min_step=MIN_STEP_M)
    prefix = consistent_prefix(np.nan_to_num(slip, nan=0.0) > MAX_SLIP_DEG, run=RUN)
    out: dict = {"poses": min(prefix, len(gt)), "of": len(gt), "max_slip_deg": float(np.nanmax(slip)) if np.isfinite(slip).any() else None}
    if prefix >= len(gt) or prefix < 3:
        return out
    trajectories = {name: sorted(run_dir.glob(f"*_{name}_poses_kitti.txt")) for name in ("odometry", *DETECTORS)}
    for name, files in trajectories.items():
        if files:
            poses = read_poses(files[0])[0]
            out[f"{name}_ate_m"] = trajectory_metrics(gt[:prefix], poses[:prefix])["ate_m"]
            if name == "odometry":
                out["odometry_rotation_drift_deg"] = rotation_drift_deg(gt[:prefix], poses[:prefix])
    if kiss_poses is not None and len(kiss_poses) >= prefix:
        out["kiss_slam_ate_m"] = trajectory_metrics(gt[:prefix], kiss_poses[:prefix])["ate_m"]
    return out


def _pgat_summary(metrics: dict) -> dict:
    """The parts of pgat-slam's metrics.json the table uses (plus events and odometry health as given)."""
    keep = ("sequence", "scans", "keynodes", "complete", "trajectories", "loops", "fps", "timing_s")
    out = {k: metrics.get(k) for k in keep}
    out["events"] = len(metrics.get("events", []))
    for k in metrics:  # whatever the pipeline reports about its own odometry's health
        if "odometry" in k and k not in out:
            out[k] = metrics[k]
    return out


def flags(result: dict) -> list[str]:
    """Odometry diverged (rotation error > 5 deg), false kept closures, loop-closed ATE above KISS-SLAM's. Where the
    reference slides sideways (``reference_prefix``), the errors are judged on the poses before that."""
    out = []
    pg = result.get("pgat_slam") or {}
    traj = pg.get("trajectories") or {}
    ate = {name: traj.get(name, {}).get("ate_m") for name in ("odometry", *DETECTORS)}
    drift = pg.get("odometry_rotation_drift_deg")
    ks = ((result.get("kiss_slam") or {}).get("trajectory") or {}).get("ate_m")
    ref, on = result.get("reference_prefix") or {}, ""
    if ref and ref.get("poses", 0) < ref.get("of", 0) and ref.get("odometry_ate_m") is not None:
        ate = {name: ref.get(f"{name}_ate_m") for name in ate}
        drift, ks = ref.get("odometry_rotation_drift_deg"), ref.get("kiss_slam_ate_m")
        on = f" on the reference's first {ref['poses']} poses"
    if drift is not None and drift > DIVERGED_DEG:
        out.append(f"odometry diverged ({drift:.1f} deg{on})")
    for det in DETECTORS:
        loops = (pg.get("loops") or {}).get(det, {})
        if loops.get("false"):
            out.append(f"{det}: {loops['false']} false closure(s)")
    if ks is not None:
        worse = [det for det in DETECTORS if ate.get(det) is not None and ate[det] > ks]
        if worse:
            out.append(f"ATE > KISS-SLAM ({', '.join(worse)}){on}")
    health = pg.get("odometry_health") or {}
    untrusted = health.get("trusted") is False
    odom_ate = ate.get("odometry")
    diverged = (drift is not None and drift > DIVERGED_DEG) or (
        ks is not None and odom_ate is not None and odom_ate > max(DIVERGED_ATE_RATIO * ks, DIVERGED_ATE_FLOOR_M))
    if diverged and not untrusted and pg:
        out.append("diverged, not flagged untrusted")
    elif untrusted and not diverged and ks is not None and odom_ate is not None and odom_ate <= FALSE_ALARM_RATIO * ks:
        out.append(f"flagged untrusted, odometry ATE within {FALSE_ALARM_RATIO:g}x KISS-SLAM's (false alarm)")
    if result.get("odometry_vs_kiss_slam_m") is not None:
        out.append(f"no reference: odometry within {result['odometry_vs_kiss_slam_m']:.2f} m of KISS-SLAM's (ATE)")
    if result.get("errors"):
        out.append("failed: " + "; ".join(result["errors"]))
    return out


def run_row(row: Row, cache: Path, kiss_python: str | None, timeout_s: float, log) -> dict:
    """Simulate (or find) the row's scans, run pgat-slam and KISS-SLAM on them; errors are kept, not raised."""
    from pgat_slam.io.datasets import open_sequence

    result: dict = {"name": row.name, "sensor": row.sensor, "kind": row.kind, "profile": row.profile,
                    "seed": row.seed, "length_m": row.length, "max_scans": row.max_scans, "errors": []}
    t0 = time.perf_counter()
    if row.kind == "sim":
        log(f"{row.name}: simulating (or cached)")
        sequence = simulated_sequence(row, cache)
    else:
        sequence = row.scans_dir
    reference = row.reference if row.kind == "real" else Path(sequence) / "poses.txt"
    kiss_sequence = sequence  # KISS-SLAM reads no scan times: the time-less rows share its result
    if not row.times:
        sequence = timeless_view(sequence, cache, row.name)
    result["sequence"] = str(sequence)
    seq = open_sequence(sequence, gt=reference if not row.times else row.reference)
    n = len(seq) if row.max_scans is None else min(row.max_scans, len(seq))
    result["scans"] = n
    gt_poses = None if seq.gt_poses is None else np.asarray(seq.gt_poses)
    result["has_reference"] = gt_poses is not None
    result["reference"] = "simulator ground truth" if row.kind == "sim" else (str(row.reference) if row.reference else None)
    config = SENSOR_CONFIGS[row.sensor]
    result["config"] = str(config.relative_to(REPO)) if config is not None else "default"

    log(f"{row.name}: pgat-slam --compare on {n} scans ({result['config']})")
    try:
        gt = row.reference if row.times else reference
        metrics = run_pgat_slam(sequence, cache / "runs" / row.name, config, gt, row.max_scans, timeout_s)
        result["pgat_slam"] = _pgat_summary(metrics)
        result["times"] = (metrics.get("times") or {}).get("source")
        odom = _odometry_poses(cache / "runs" / row.name)
        if gt_poses is not None and odom is not None:
            result["pgat_slam"]["odometry_rotation_drift_deg"] = rotation_drift_deg(gt_poses[: len(odom)], odom)
    except (RuntimeError, subprocess.TimeoutExpired, OSError, ValueError) as e:
        result["errors"].append(f"pgat-slam: {str(e).splitlines()[0]}")
        log(f"{row.name}: {result['errors'][-1]}")
    kiss_poses = None
    if kiss_python is not None:
        log(f"{row.name}: KISS-SLAM (or cached)")
        try:
            result["kiss_slam"], kiss_poses = run_kiss_slam(row, kiss_sequence, gt_poses, kiss_python, cache, timeout_s)
            if gt_poses is None and "pgat_slam" in result:
                result["odometry_vs_kiss_slam_m"] = _odometry_vs(cache / "runs" / row.name, kiss_poses)
        except (WorkerError, subprocess.TimeoutExpired, OSError, ValueError, KeyError) as e:
            result["errors"].append(f"kiss-slam: {str(e).splitlines()[-1]}")
            log(f"{row.name}: {result['errors'][-1]}")
    if row.sensor in VEHICLE_CLASSES and gt_poses is not None and "pgat_slam" in result:
        result["reference_prefix"] = reference_prefix(gt_poses[:n], cache / "runs" / row.name, kiss_poses)
    result["wall_s"] = time.perf_counter() - t0
    result["flags"] = flags(result)
    log(f"{row.name}: done in {result['wall_s']:.0f} s" + (f"; flags: {'; '.join(result['flags'])}" if result["flags"] else ""))
    return result


# -- the table -------------------------------------------------------------------------------------------
COLUMNS = ("sequence", "class", "scans", "times", "flagged", "odom ATE [m]", "odom rot [deg]", "desc ATE [m]", "desc k/t/f",
           "desc recall", "P-GAT ATE [m]", "P-GAT k/t/f", "P-GAT recall", "scans/s", "KISS-SLAM ATE [m]",
           "KISS-SLAM k/t/f", "KISS-SLAM scans/s", "ref ok", "odom / KISS-SLAM ATE on it [m]", "flags")


def _f(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def _ktf(loops: dict | None) -> str:
    if not loops:
        return "-"
    return "/".join(_f(loops.get(k), "d") for k in ("kept", "true", "false"))


def table_rows(results: list[dict]) -> list[list[str]]:
    rows = []
    for r in results:
        pg = r.get("pgat_slam") or {}
        traj, loops = pg.get("trajectories") or {}, pg.get("loops") or {}
        ks = r.get("kiss_slam") or {}
        trusted = (pg.get("odometry_health") or {}).get("trusted")
        cells = [r["name"], r["sensor"], _f(r.get("scans"), "d"), r.get("times") or "-",
                 "-" if trusted is None else ("untrusted" if trusted is False else "no"),
                 _f(traj.get("odometry", {}).get("ate_m")),
                 _f(pg.get("odometry_rotation_drift_deg"), ".1f")]
        for det in DETECTORS:
            recall = loops.get(det, {}).get("recall")
            cells += [_f(traj.get(det, {}).get("ate_m")), _ktf(loops.get(det)), _f(recall, ".0%")]
        ref = r.get("reference_prefix")
        ok = "-" if not ref else ("all" if ref["poses"] >= ref["of"] else f"{ref['poses']}/{ref['of']}")
        on_it = "-" if not ref or ref["poses"] >= ref["of"] else \
            f"{_f(ref.get('odometry_ate_m'))} / {_f(ref.get('kiss_slam_ate_m'))}"
        cells += [_f(pg.get("fps"), ".2f"), _f((ks.get("trajectory") or {}).get("ate_m")), _ktf(ks.get("loops")),
                  _f(ks.get("fps"), ".1f"), ok, on_it, "; ".join(r.get("flags", [])) or "-"]
        rows.append(cells)
    return rows


def to_markdown(report: dict) -> str:
    m = report["machine"]
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "|".join("---" for _ in COLUMNS) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in table_rows(report["rows"])]
    parts = [f"# Development suite{' (--quick)' if report['quick'] else ''}", "",
             f"`{report['command']}`: {m['date']}, {report['wall_s'] / 60:.1f} min; {m['cpu']}, {m['logical_cores']} "
             f"logical cores; load average {', '.join(map(str, m['load_average_1_5_15']))} at the start and "
             f"{', '.join(map(str, report['load_average_end']))} at the end (1/5/15 min; other jobs share the "
             f"machine); commit {m['git_commit']}{' (with uncommitted changes)' if report.get('dirty') else ''}.", "",
             *lines, ""]
    parts += ["## Definitions", ""] + [f"- **{k}**: {v}" for k, v in report["definitions"].items()] + [""]
    if report["notes"]:
        parts += ["## Notes", ""] + [f"- {n}" for n in report["notes"]] + [""]
    return "\n".join(parts)


DEFINITIONS = {
    "config": "one per sensor class: " + ", ".join(f"{k} -> {v.relative_to(REPO) if v else 'the default config'}"
                                                  for k, v in SENSOR_CONFIGS.items()),
    "odom / desc / P-GAT": "pgat-slam's odometry-only, descriptor-detector and P-GAT trajectories from one "
                           "`run --compare` pass",
    "ATE": "SE(3)-aligned RMSE of positions against the reference (real recordings: another SLAM system's "
           "poses; simulated: ground truth)",
    "rot": "largest rotation error of the odometry against the reference, both relative to their first pose "
           "(deg; no alignment, see rotation_drift_deg); over 5 deg is flagged as diverged",
    "k/t/f": "closures kept in the graph / true / false; false = the measured relative pose is off the "
             "reference by more than 1 m or 3 deg (KISS-SLAM: between its local maps)",
    "recall": "share of reference revisit keynodes with a kept closure (pgat-slam's own definition)",
    "scans/s": "pgat-slam: scans / wall time of the --compare pass (three back ends share one odometry); "
               "KISS-SLAM: its scan loop",
    "times": "where pgat-slam's scan times came from (file: times.txt; none: the row's scans fed as a plain folder "
             "of the scan files, `_notimes` rows); KISS-SLAM reads no scan times, so both variants share its run",
    "ref ok": "vehicle rows: the poses before the reference first slides sideways to its own heading (over 20 deg "
              "for 3 steps running; benchmarks.reference_check): all, or N/total",
    "odom / KISS-SLAM ATE on it": "where the reference slid: the odometry's and KISS-SLAM's ATE on the poses before "
                                  "it (the whole-sequence ATE columns stay as measured; the flags judge that row on "
                                  "those poses)",
    "flagged": "pgat-slam's own verdict on its odometry (metrics.json odometry_health.trusted; untrusted = exit 3)",
    "flags": f"diverged (rotation error over {DIVERGED_DEG:g} deg, or odometry ATE over {DIVERGED_ATE_RATIO:g}x "
             f"KISS-SLAM's and over {DIVERGED_ATE_FLOOR_M:g} m) but not flagged untrusted; flagged untrusted although not diverged and the odometry ATE "
             f"is within {FALSE_ALARM_RATIO:g}x KISS-SLAM's (a false alarm); false kept closures; loop-closed ATE "
             "above KISS-SLAM's",
    "KISS-SLAM": "kiss-slam 0.0.2 with its defaults; hand-held walks: max_range 40 m, splitting_distance 10 m, "
                 "no deskew",
}


def plot_ate(results: list[dict], path: Path, title: str) -> None:
    """Grouped bars (log scale): ATE per sequence of odometry, both detectors and KISS-SLAM."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in results if (r.get("pgat_slam") or {}).get("trajectories")]
    series = {"odometry": [], "descriptor": [], "pgat": [], "KISS-SLAM": []}
    for r in rows:
        traj = r["pgat_slam"]["trajectories"]
        for name in ("odometry", "descriptor", "pgat"):
            series[name].append(traj.get(name, {}).get("ate_m", np.nan))
        series["KISS-SLAM"].append(((r.get("kiss_slam") or {}).get("trajectory") or {}).get("ate_m", np.nan))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(rows) + 2), 4.5))
    x = np.arange(len(rows))
    for k, (name, values) in enumerate(series.items()):
        ax.bar(x + (k - 1.5) * 0.2, np.asarray(values, float), 0.2, label=name)
    ax.set_xticks(x, [r["name"] for r in rows], rotation=35, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("ATE [m] (log)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def print_table(report: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"development suite{' (--quick)' if report['quick'] else ''}: {len(report['rows'])} rows, "
                  f"{report['wall_s'] / 60:.1f} min")
    for col in COLUMNS:
        table.add_column(col, justify="left" if col in ("sequence", "class", "flags") else "right")
    for row in table_rows(report["rows"]):
        table.add_row(*row)
    Console(width=250).print(table)


def run_suite(quick: bool = False, only: list[str] | None = None, kiss_slam_python: str | None = None,
              out: Path = RESULTS, cache: Path | None = None, jobs: int = 1, timeout_s: float = 3600.0,
              command: str = "python -m benchmarks.suite", times_removed: bool = True) -> dict:
    from pgat_slam.io.poses import write_json_atomic, write_text_atomic

    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    rows = suite_rows(quick, times_removed)
    if only:
        names = {r.name for r in rows}
        unknown = [n for n in only if n not in names]
        if unknown:
            raise ValueError(f"unknown row(s) {', '.join(unknown)}; rows: {', '.join(r.name for r in rows)}")
        rows = [r for r in rows if r.name in only]
    notes = []
    if not (DATA / REAL[0].scans).is_dir():
        notes.append(f"real recordings skipped: {DATA.resolve()} not found")
    python = kiss_slam_python or sys.executable
    if not can_import(python, "kiss_slam"):
        notes.append(f"KISS-SLAM skipped: {python} cannot import kiss_slam (python -m venv --system-site-packages "
                     "/tmp/kiss-slam-venv && /tmp/kiss-slam-venv/bin/pip install kiss-slam; then --kiss-slam-python "
                     "/tmp/kiss-slam-venv/bin/python)")
        python = None
    cache_dir = cache_root(cache)
    machine = machine_info()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                                capture_output=True, text=True).stdout.strip())
    t0 = time.perf_counter()

    def log(message: str) -> None:
        print(f"[suite {time.perf_counter() - t0:6.0f} s] {message}", file=sys.stderr, flush=True)

    for note in notes:
        log(note)
    log(f"{len(rows)} rows: {', '.join(r.name for r in rows)}; cache {cache_dir}")
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(lambda r: run_row(r, cache_dir, python, timeout_s, log), rows))
    report = {"quick": quick, "only": only, "command": command, "machine": machine, "dirty": dirty,
              "wall_s": time.perf_counter() - t0, "load_average_end": [round(x, 2) for x in os.getloadavg()],
              "pgat_slam_cli": PGAT_SLAM_CLI, "rows": results, "notes": notes, "definitions": DEFINITIONS,
              "summary": {"rows_flagged": sum(bool(r["flags"]) for r in results),
                          "false_closures": sum(((r.get("pgat_slam") or {}).get("loops") or {}).get(d, {}).get("false") or 0
                                                for r in results for d in DETECTORS),
                          "diverged": [r["name"] for r in results if any("diverged" in f for f in r["flags"])],
                          "flagged_untrusted": [r["name"] for r in results if ((r.get("pgat_slam") or {}).get(
                              "odometry_health") or {}).get("trusted") is False],
                          "false_alarms": [r["name"] for r in results if any("false alarm" in f for f in r["flags"])],
                          "missed": [r["name"] for r in results if any("not flagged" in f for f in r["flags"])]}}
    stem = "suite" + ("_quick" if quick else "") + (f"_only_{_only_name(only)}" if only else "")
    out = Path(out)
    write_json_atomic(out / f"{stem}.json", report)
    write_text_atomic(out / f"{stem}.md", to_markdown(report))
    plot_ate(results, out / f"{stem}.png", f"ATE per sequence{' (--quick)' if quick else ''}: pgat-slam vs KISS-SLAM")
    report["files"] = [str(out / f"{stem}.{ext}") for ext in ("json", "md", "png")]
    return report


def _only_name(only: list[str]) -> str:
    """The file-name part of ``--only``: the names joined, or for a long list the first, the count and a hash."""
    joined = "+".join(only)
    if len(joined) <= 80:
        return joined
    return f"{only[0]}+{len(only) - 1}more-{_hash(sorted(only))}"


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main(
    quick: bool = typer.Option(False, "--quick", help=f"seed {QUICK_SEEDS[0]} only, short routes, real recordings cut "
                               f"to {QUICK_REAL_MAX_SCANS} scans (a smoke test, under 10 minutes)"),
    only: Optional[str] = typer.Option(None, help="run only these rows (comma-separated names, e.g. hku1_livox_loop)"),
    kiss_slam_python: Optional[str] = typer.Option(None, envvar="KISS_SLAM_PYTHON",
                                                   help="interpreter with kiss_slam installed (default: this one)"),
    out: Path = typer.Option(RESULTS, "--out", "-o", help="folder for suite.json / .md / .png"),
    cache: Optional[Path] = typer.Option(None, help="cache folder (default ~/.cache/pgat-slam; suite/ inside)"),
    jobs: int = typer.Option(1, help="rows run at once (each pgat-slam run is single-threaded odometry)"),
    timeout: float = typer.Option(3600.0, help="seconds allowed per pgat-slam or KISS-SLAM run"),
    times_removed: bool = typer.Option(True, "--times-removed/--with-times-only", help="also every row again with "
                                       "its scans' times removed (rows named *_notimes)"),
) -> None:
    """pgat-slam (--compare) and KISS-SLAM on every real recording and simulator seed, one table."""
    names = [n.strip() for n in only.split(",") if n.strip()] if only else None
    command = "python -m benchmarks.suite" + (" --quick" if quick else "") + (f" --only {only}" if only else "")
    try:
        report = run_suite(quick, names, kiss_slam_python, out, cache, jobs, timeout, command, times_removed)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {str(e).splitlines()[0]}", file=sys.stderr)
        raise typer.Exit(code=2)
    print_table(report)
    for note in report["notes"]:
        print(note, file=sys.stderr)
    for f in report["files"]:
        print(f"wrote {f}", file=sys.stderr)


if __name__ == "__main__":
    app()
