"""``python -m benchmarks.session_drift [--worlds 0,9] [--length 500]``: how alike are the odometry drifts of the
sessions of one simulated world?

Issue 16 asks that a new session, localised in a saved map, ends with an ATE in the map frame no larger than its
own single-session ATE. In the map frame the session inherits the map's error where the two overlap; joint
optimisation of both can at best average the two drifts. That only helps if the drifts differ. The simulated
sessions of a world drive the same route (they differ by moved parked cars and sensor noise), so this measures,
for sessions 0, 1 and 2 of each world (simulated as ``benchmarks.multisession`` does, cached under ``--work``):
each session's odometry ATE (pgat-slam's odometry, the default config without deskewing, as the simulated runs
use), the correlation of two sessions' per-scan position errors (each SE(3)-aligned to the reference on its
own, scans paired by where they are on the route: the reference's travel), and the RMS of their average. With
``--traffic`` sessions 1 and 2 drive the same streets at other speeds (``route.traffic``: another day's
slow-downs), as ``benchmarks.multisession --traffic`` runs them. Writes ``OUT/session_drift.json`` and ``.md``.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import typer

from benchmarks.common import machine_info, one_line_errors

app = typer.Typer(add_completion=False)


def odometry_errors(sequence: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) position errors of the odometry on ``sequence`` after the rigid fit to its reference, m, and (N,) the
    reference's travel at each scan, m."""
    from benchmarks.odometry_trace import registrations
    from pgat_slam.config import Config
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.metrics import path_distances
    from pipelines.multisession import rigid_fit

    seq = open_sequence(sequence)
    cfg = Config()
    cfg.odometry.data.deskew = False  # simulated scans are taken at one pose
    est = np.asarray([pose[:3, 3] for _, _, pose, _, _ in registrations(seq, cfg)])
    ref = np.asarray(seq.gt_poses)[:, :3, 3]
    R, t = rigid_fit(est, ref)
    return est @ R.T + t - ref, path_distances(ref)


def compare(errors: dict[int, tuple[np.ndarray, np.ndarray]]) -> list[dict]:
    """Per pair of sessions: the correlation of their error vectors and the RMS of their average, at the first
    session's scans up to where both have driven (the second's errors interpolated at the same travel)."""
    out = []
    for a, b in itertools.combinations(sorted(errors), 2):
        (ea, sa), (eb, sb) = errors[a], errors[b]
        n = int(np.searchsorted(sa, min(sa[-1], sb[-1]), side="right"))
        x = ea[:n]
        y = np.stack([np.interp(sa[:n], sb, eb[:, k]) for k in range(3)], axis=1)
        rho = float(np.sum(x * y) / np.sqrt(np.sum(x * x) * np.sum(y * y)))
        out.append({"sessions": [a, b], "scans": n, "correlation": rho,
                    "average_rms_m": float(np.sqrt(np.mean(np.sum(((x + y) / 2) ** 2, axis=1))))})
    return out


@app.command()
@one_line_errors
def main(worlds: str = typer.Option("0,9", help="comma-separated simulated worlds"),
         length: float = typer.Option(500.0, help="metres of each session's route (as benchmarks.multisession)"),
         traffic: bool = typer.Option(False, "--traffic", help="sessions 1 and 2 drive at other speeds (route.traffic)"),
         work: Path = typer.Option(Path("/tmp/pgat-multisession"), help="simulation cache (shared with benchmarks.multisession)"),
         out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder")) -> None:
    """Odometry drift of sessions 0-2 of each world, and how alike the sessions' drifts are."""
    from benchmarks.multisession import simulated
    from pgat_slam.io.poses import write_json_atomic, write_text_atomic

    machine, t0 = machine_info(), time.perf_counter()
    rows = []
    for world in [int(w) for w in worlds.split(",") if w.strip()]:
        errors = {}
        for session in (0, 1, 2):
            errors[session] = odometry_errors(simulated(work, world, session, length, session if traffic else 0))
            e = errors[session][0]
            ate = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
            print(f"world {world} session {session}: {len(e)} scans, odometry ATE {ate:.3f} m", flush=True)
            rows.append({"world": world, "session": session, "scans": len(e), "ate_m": ate})
        for pair in compare(errors):
            print(f"  world {world} sessions {pair['sessions']}: error correlation {pair['correlation']:.2f}, "
                  f"RMS of their average {pair['average_rms_m']:.3f} m", flush=True)
            rows.append({"world": world, **pair})
    report = {"machine": machine, "length_m": length, "traffic": traffic, "minutes": (time.perf_counter() - t0) / 60, "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "session_drift.json", report)
    lines = ["# Odometry drift of the sessions of one world (issue 16)", "",
             f"`python -m benchmarks.session_drift --worlds {worlds} --length {length:g}{' --traffic' if traffic else ''}`: {machine['date']}, "
             f"{report['minutes']:.1f} min; {machine['cpu']}, {machine['logical_cores']} logical cores; commit "
             f"{machine['git_commit']}.", "",
             "| world | sessions | scans | odometry ATE [m] / error correlation | RMS of the average [m] |",
             "| --- | --- | --- | --- | --- |"]
    for r in rows:
        if "session" in r:
            lines.append(f"| {r['world']} | {r['session']} | {r['scans']} | {r['ate_m']:.3f} | - |")
        else:
            lines.append(f"| {r['world']} | {r['sessions'][0]}, {r['sessions'][1]} | {r['scans']} | "
                         f"{r['correlation']:.2f} | {r['average_rms_m']:.3f} |")
    write_text_atomic(out / "session_drift.md", "\n".join(lines + [""]))
    print(f"wrote {out / 'session_drift.md'}")


if __name__ == "__main__":
    app()
