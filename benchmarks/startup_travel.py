"""``python -m benchmarks.startup_travel``: how much of a simulated car's first metres KISS-ICP measures, with the
lidar's columns at fixed azimuths in every scan and with a random azimuth phase per scan (``lidar.azimuth_phase``).

A car profile's drive (default ``hdl64_car``, world seed 0) is simulated for its first ``--length`` metres both
ways (the same world, route and noise streams; only the phase differs) and registered by plain KISS-ICP (its
defaults, ``data.max_range`` the lidar's, no deskewing: the scans are taken at one pose), with and without the
ground (points below ``--ground-z`` in the sensor frame). Reported per variant: the true and the measured travel
over the first ``--scans`` scans, and the first steps. Writes ``benchmarks/results/NAME.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def registered_travel(sequence: Path, scans: int, max_range: float, ground_z: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(true step lengths, measured step lengths), m, of the first ``scans`` scans, by plain KISS-ICP."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    from pgat_slam.io.datasets import open_sequence

    seq = open_sequence(sequence)
    cfg = load_config(None)
    cfg.data.max_range, cfg.data.deskew = max_range, False
    cfg.mapping.voxel_size = max_range / 100.0
    kiss = KissICP(cfg)
    poses = []
    for i in range(min(scans, len(seq))):
        points = seq[i][0]
        if ground_z is not None:
            points = points[points[:, 2] > ground_z]
        kiss.register_frame(points, np.array([]))
        poses.append(kiss.last_pose.copy())
    gt = np.asarray(seq.gt_poses)[: len(poses), :3, 3]
    est = np.asarray(poses)[:, :3, 3]
    return np.linalg.norm(np.diff(gt, axis=0), axis=1), np.linalg.norm(np.diff(est, axis=0), axis=1)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="hdl64_car", help="a car profile (hdl64_car or ouster_keyframes)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--length", type=float, default=80.0, help="m of route simulated")
    ap.add_argument("--scans", type=int, default=40, help="scans registered")
    ap.add_argument("--ground-z", type=float, default=-1.4, help="m; the no-ground rows drop points below this")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--name", default="startup_travel")
    args = ap.parse_args(argv)
    from pgat_slam.simulation.profiles import profile_config, simulate_profile

    rows = []
    with tempfile.TemporaryDirectory(prefix="pgat-startup-travel-") as tmp:
        for phase in (False, True):
            cfg = profile_config(args.profile, seed=args.seed, length=args.length)
            cfg.sim.lidar = cfg.sim.lidar.model_copy(update={"azimuth_phase": phase})
            seq = simulate_profile(Path(tmp) / f"phase{int(phase)}", cfg, progress=False)
            for ground_z in (None, args.ground_z):
                true, measured = registered_travel(seq, args.scans, cfg.sim.lidar.max_range, ground_z)
                rows.append({"azimuth_phase": phase, "ground": ground_z is None, "true_m": float(true.sum()),
                             "measured_m": float(measured.sum()), "missed_m": float(true.sum() - measured.sum()),
                             "first_steps": [[round(float(a), 3), round(float(b), 3)] for a, b in zip(true[:5], measured[:5])]})
                print(f"azimuth_phase {phase}, ground {'kept' if ground_z is None else 'removed'}: "
                      f"{rows[-1]['measured_m']:.2f} of {rows[-1]['true_m']:.2f} m measured", flush=True)
    result = {"command": "python -m benchmarks.startup_travel " + " ".join(argv if argv is not None else sys.argv[1:]),
              "date": time.strftime("%Y-%m-%dT%H:%M:%S+00:00", time.gmtime()), "machine": platform.processor() or platform.machine(),
              "profile": args.profile, "seed": args.seed, "scans": args.scans, "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(result, indent=1) + "\n")
    lines = [f"# {args.profile} seed {args.seed}: the first {args.scans} scans by plain KISS-ICP", "",
             f"`{result['command']}`, {result['date']}", "",
             "| azimuth phase | ground | true travel [m] | measured [m] | missed [m] | first steps (true, measured) [m] |",
             "| --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {'random' if r['azimuth_phase'] else 'fixed'} | {'kept' if r['ground'] else 'removed'} | {r['true_m']:.2f} | "
              f"{r['measured_m']:.2f} | {r['missed_m']:.2f} | {r['first_steps'][:3]} |" for r in rows]
    (args.out / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    return result


if __name__ == "__main__":
    main()
