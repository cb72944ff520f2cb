"""``python -m benchmarks.odometry_trace SEQUENCE [--config C] [--gt G]``: where and why the odometry breaks.

Runs only the odometry (pgat_slam.odometry.odometry.Odometry, the pipeline's front end, with the config's
``odometry`` section) on a sequence and prints, per scan: the time step, the reference's step (m, deg),
the odometry's step error against it (m, deg: the relative pose of consecutive scans, so an error shows at
the scan where it happens, not carried on), the accumulated rotation error (both trajectories relative to
their first pose, as the suite's ``rot`` column, and its tilt part: roll and pitch), the prior the health check
kept and the inlier shares (all points / the structure above the ground).
``--worst K`` lists only the K scans with the largest step rotation error (and the first scan past 5 deg
of accumulated error); ``--scans A:B`` only scans A to B; ``--guesses`` adds, under each scan, every first guess
the odometry registered from (keyframe data): its step, its error against the reference's step, its fit to the
local map (the share the guesses are ranked by), its free-space conflict with the previous scan and whether the
free-space check kept it; ``--csv`` writes every row.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from benchmarks.common import one_line_errors

from pgat_slam.metrics import pose_difference

app = typer.Typer(add_completion=False)


def rotation_errors(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """Per pose (N,), deg: the rotation of ``est`` (N, 4, 4) relative to its first pose against ``gt``'s."""
    r_gt = np.einsum("ji,njk->nik", gt[0, :3, :3], gt[:, :3, :3])
    r_est = np.einsum("ji,njk->nik", est[0, :3, :3], est[:, :3, :3])
    err = np.einsum("nji,njk->nik", r_gt, r_est)
    cos = np.clip((np.trace(err, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def tilt_errors(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """Per pose (N,), deg: the part of :func:`rotation_errors` that is tilt (roll and pitch): the angle between
    the sensor's up axis under ``est`` and under ``gt``, both relative to their first pose."""
    r_gt = np.einsum("ji,njk->nik", gt[0, :3, :3], gt[:, :3, :3])
    r_est = np.einsum("ji,njk->nik", est[0, :3, :3], est[:, :3, :3])
    cos = np.clip(np.einsum("ni,ni->n", r_gt[:, :, 2], r_est[:, :, 2]), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def step_errors(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """(N, 4): per scan i >= 1 the reference step (m, deg) and the odometry step's error against it (m, deg)."""
    out = np.zeros((len(gt), 4))
    for i in range(1, len(gt)):
        g = np.linalg.inv(gt[i - 1]) @ gt[i]
        e = np.linalg.inv(est[i - 1]) @ est[i]
        out[i, :2] = pose_difference(np.eye(4), g)
        out[i, 2:] = pose_difference(g, e)
    return out


def registrations(sequence, config, max_scans: int | None = None):
    """Register the sequence's scans with the odometry alone (pgat_slam.odometry.odometry.Odometry, the config's
    ``odometry`` section, the scan period taken from the timestamps as the pipeline does); yields, per scan,
    (index, points (N, 3), pose (4, 4), the Odometry, its failure count before the scan)."""
    from pgat_slam.odometry.odometry import Odometry, scan_period

    odo = Odometry(config.odometry)
    times = sequence.times
    n = len(sequence) if max_scans is None else min(max_scans, len(sequence))
    odo.set_scan_period(scan_period(times))
    for i in range(n):
        points, stamps = sequence[i]
        failures = odo.health.failures
        pose = odo.register(np.asarray(points, dtype=np.float64), stamps, time=None if times is None else float(times[i]))
        yield i, points, pose, odo, failures


def trace(sequence, config, max_scans: int | None = None) -> list[dict]:
    """Run the odometry over ``sequence`` (a ScanSequence) and return one row per scan."""
    times = sequence.times
    rows, poses = [], []
    for i, points, pose, odo, failures in registrations(sequence, config, max_scans):
        poses.append(pose)
        rec = odo.health.records[-1] if odo.health.failures > failures and odo.health.records else None
        rows.append({"scan": i, "points": len(points), "dt": float(times[i] - times[i - 1]) if times is not None and i else 0.0,
                     "failed": odo.health.failures > failures, "first_guess": odo.last_prior,
                     "prior": rec.prior if rec else "",
                     "why": rec.why if rec else "", "inliers": odo._inliers[-1] if odo._inliers else float("nan"),
                     "structure_inliers": odo._structure_inliers[-1] if odo._structure_inliers else float("nan"),
                     "guesses": [dict(g) for g in odo.last_guesses]})
    est = np.asarray(poses)
    gt = None if sequence.gt_poses is None else np.asarray(sequence.gt_poses)[: len(est)]
    if gt is not None and np.all(np.isfinite(gt)):
        from pgat_slam.metrics import trajectory_metrics

        rows[-1]["ate_m"] = float(trajectory_metrics(gt, est)["ate_m"])
        rot, tilt = rotation_errors(gt, est), tilt_errors(gt, est)
        steps = step_errors(gt, est)
        for k, (r, a, t, s) in enumerate(zip(rows, rot, tilt, steps)):
            r.update(rot_err=float(a), tilt_err=float(t), gt_step_m=float(s[0]), gt_step_deg=float(s[1]),
                     step_err_m=float(s[2]), step_err_deg=float(s[3]))
            truth = np.linalg.inv(gt[k - 1]) @ gt[k] if k else None
            for g in r["guesses"]:
                g["err_m"] = pose_difference(truth, g["step"])[0] if truth is not None else float("nan")
    return rows


@app.command()
@one_line_errors
def main(sequence: Path, config: Optional[Path] = typer.Option(None, "--config"),
         gt: Optional[Path] = typer.Option(None, "--gt"), max_scans: Optional[int] = typer.Option(None, "--max-scans"),
         worst: int = typer.Option(0, "--worst", help="print only the K worst steps (0: every scan)"),
         scans: Optional[str] = typer.Option(None, "--scans", help="print only scans A:B (inclusive)"),
         guesses: bool = typer.Option(False, "--guesses", help="print every first guess under its scan"),
         csv_out: Optional[Path] = typer.Option(None, "--csv")):
    from pgat_slam.config import load_config
    from pgat_slam.io.datasets import open_sequence

    seq = open_sequence(sequence, gt=gt)
    span = None
    if scans is not None:
        a, sep, b = scans.partition(":")
        if not sep or not a.isdigit() or not b.isdigit():
            raise typer.BadParameter(f"--scans needs A:B, got {scans!r}")
        span = (int(a), int(b))
        max_scans = min(max_scans or span[1] + 1, span[1] + 1)
    rows = trace(seq, load_config(config), max_scans)
    if csv_out is not None:
        with open(csv_out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=[k for k in rows[-1] if k != "guesses"], restval="", extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
    has_gt = "rot_err" in rows[-1]
    show = rows
    if worst and has_gt:
        show = sorted(rows, key=lambda r: -r["step_err_deg"])[:worst]
        first = next((r for r in rows if r["rot_err"] > 5.0), None)
        if first is not None and first not in show:
            show.append(first)
        show = sorted(show, key=lambda r: r["scan"])
    if span is not None:
        show = [r for r in show if span[0] <= r["scan"] <= span[1]]
    for r in show:
        line = f"{r['scan']:5d} pts {r['points']:6d} dt {r['dt']:6.2f}"
        if has_gt:
            line += (f" gt {r['gt_step_m']:6.2f} m {r['gt_step_deg']:5.1f} deg | err {r['step_err_m']:6.2f} m "
                     f"{r['step_err_deg']:6.2f} deg | rot {r['rot_err']:6.1f} (tilt {r['tilt_err']:5.1f})")
        line += f" | inl {r['inliers']:.2f} / {r['structure_inliers']:.2f} {r['first_guess']} {r['prior']} {r['why']}"
        print(line)
        for g in r["guesses"] if guesses else []:
            from pgat_slam.odometry.odometry import step_size

            print(f"        {g['name']:14s} step {step_size(g['step'])[0]:6.2f} m {step_size(g['step'])[1]:5.1f} deg"
                  f" | err {g.get('err_m', float('nan')):6.2f} m | map fit {g['map_fit']:.3f} | free-space conflict "
                  f"{g['conflict']:.3f} {'kept' if g['kept'] else 'dropped'}")
    if has_gt:
        rot = np.array([r["rot_err"] for r in rows])
        first = next((r["scan"] for r in rows if r["rot_err"] > 5.0), None)
        worst = int(np.argmax(rot))
        print(f"ATE {rows[-1]['ate_m']:.2f} m; max rot err {rot.max():.1f} deg at scan {worst} (tilt "
              f"{rows[worst]['tilt_err']:.1f}); last scan {rot[-1]:.1f} (tilt {rows[-1]['tilt_err']:.1f}); first scan past 5 deg: {first}; "
              f"failures {sum(r['failed'] for r in rows)}")


if __name__ == "__main__":
    app()
