"""Is the ground a tilt reference? The ground plane under each scan, rotated into the world by the reference pose.

LiDAR-only odometry drifts in roll and pitch (the Livox simulator walks, the Ouster drive), and an IMU-free
fix would be to level every pose against the ground: if the ground under the sensor is close to level, its
plane's normal, rotated into the world by the true pose, points the same way in every scan. This benchmark
measures whether that holds, with the *reference* poses so that no odometry error enters: for every n-th scan
of each development-suite sequence it fits the ground plane (a trimmed least-squares fit of the lowest points
near the sensor) and reports how far its world-frame normal is from the first scan's (median, 90th
percentile, max, and the share above 2 and 4 deg). A spread of a few degrees on real recordings means a
levelling pose correction would have to allow that much, i.e. it cannot remove drift smaller than that.

    python -m benchmarks.ground_reference [--only ROW,ROW] [--every 3] [--out benchmarks/results]
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import typer

from benchmarks import suite
from pgat_slam.io.poses import write_json_atomic, write_text_atomic

app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])

RADIUS_M = 25.0  # horizontal reach of the points the plane is fitted to
BAND_M = 1.0  # above the 15th percentile of height: candidate ground points before the fit
INLIER_M = 0.2  # distance from the plane of the points that keep it
MIN_POINTS = 100
MIN_EXTENT_M = 2.0  # the inliers' 1-sigma spread along the plane's narrower axis: a strip defines no tilt across it
MAX_TILT_DEG = 15.0  # from the expected up (45 for the first plane, against the sensor's z axis)


def ground_normal(points: np.ndarray, up: np.ndarray, max_tilt_deg: float) -> np.ndarray | None:
    """Unit normal (3,) of the ground plane in ``points`` (N, 3, sensor frame), oriented along ``up`` (3,, unit,
    the expected up in the sensor frame); None when no plane passes (too few points, a strip, too steep).

    The lowest points near the sensor are fitted by least squares, then refitted twice to the points within
    INLIER_M of the plane (deterministic, unlike RANSAC)."""
    h = points @ up
    lateral = points - h[:, None] * up[None, :]
    near = np.einsum("ij,ij->i", lateral, lateral) <= RADIUS_M ** 2
    if near.sum() < MIN_POINTS:
        return None
    p, hn = points[near], h[near]
    cand = p[hn <= np.percentile(hn, 15.0) + BAND_M]
    normal = None
    for _ in range(3):
        if len(cand) < MIN_POINTS:
            return None
        centre = cand.mean(axis=0)
        _, s, vt = np.linalg.svd(cand - centre, full_matrices=False)
        normal = vt[2] if vt[2] @ up >= 0 else -vt[2]
        if s[1] / np.sqrt(len(cand)) < MIN_EXTENT_M:
            return None
        cand = p[np.abs((p - centre) @ normal) <= INLIER_M]
    if len(cand) < MIN_POINTS or np.degrees(np.arccos(np.clip(normal @ up, -1.0, 1.0))) > max_tilt_deg:
        return None
    return normal


def ground_deviations(scans, poses: np.ndarray, every: int) -> list[tuple[int, float]]:
    """(scan index, deg) of the ground normal under ``poses`` (N, 4, 4, world frame) against the first plane's,
    for every ``every``-th of ``scans`` ((M, 3) sensor-frame arrays, by index); scans without a plane skipped."""
    ref, out = None, []
    R0 = poses[0][:3, :3]
    for i in range(0, len(poses), every):
        if not np.isfinite(poses[i]).all():
            continue
        R = R0.T @ poses[i][:3, :3]
        up = R.T @ (ref if ref is not None else np.array([0.0, 0.0, 1.0]))
        n = ground_normal(scans[i], up, 45.0 if ref is None else MAX_TILT_DEG)
        if n is None:
            continue
        if ref is None:
            ref = R @ n
            continue
        out.append((i, float(np.degrees(np.arccos(np.clip((R @ n) @ ref, -1.0, 1.0))))))
    return out


def summarise(devs: list[tuple[int, float]]) -> dict:
    d = np.array([x for _, x in devs])
    if not len(d):
        return {"planes": 0}
    return {"planes": int(len(d) + 1), "median_deg": float(np.median(d)), "p90_deg": float(np.percentile(d, 90)),
            "max_deg": float(d.max()), "max_at_scan": int(max(devs, key=lambda x: x[1])[0]),
            "share_over_2deg": float(np.mean(d > 2.0)), "share_over_4deg": float(np.mean(d > 4.0))}


class _Scans:
    """Scans of a sequence, range-cropped and voxelised as the row's odometry config would (by index)."""

    def __init__(self, seq, config):
        from pgat_slam.odometry.odometry import Odometry

        self.seq, self.kiss = seq, Odometry(config.odometry)._kiss

    def __getitem__(self, i: int) -> np.ndarray:
        points, _ = self.seq[i]
        frame = self.kiss.preprocessor.preprocess(np.ascontiguousarray(points), np.array([]), np.eye(4))
        return self.kiss.voxelize(frame)[0]


@app.command()
def main(
    only: str = typer.Option(None, help="comma-separated suite rows (default: every row with reference poses)"),
    every: int = typer.Option(3, min=1, help="every n-th scan"),
    out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder"),
    cache: Path = typer.Option(None, help="suite cache (default ~/.cache/pgat-slam)"),
) -> None:
    from pgat_slam.config import load_config
    from pgat_slam.io.datasets import open_sequence

    start = time.time()
    rows = suite.suite_rows(quick=False)
    if only:
        names = set(only.split(","))
        unknown = names - {r.name for r in rows}
        if unknown:
            raise typer.BadParameter(f"unknown rows: {', '.join(sorted(unknown))}", param_hint="--only")
        rows = [r for r in rows if r.name in names]
    root = suite.cache_root(cache)
    results = []
    for row in rows:
        if row.kind == "real" and row.reference is None:
            continue
        path = row.scans_dir if row.kind == "real" else suite.simulated_sequence(row, root)
        seq = open_sequence(path, gt=row.reference)
        config = load_config(suite.SENSOR_CONFIGS[row.sensor])
        t0 = time.time()
        stats = summarise(ground_deviations(_Scans(seq, config), seq.gt_poses, every))
        results.append({"sequence": row.name, "class": row.sensor, **stats})
        typer.echo(f"{row.name}: {json.dumps(stats)} ({time.time() - t0:.0f} s)")
    report = {"command": "python -m benchmarks.ground_reference" + (f" --only {only}" if only else ""),
              "every": every, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "seconds": time.time() - start,
              "results": results}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "ground_reference.json", report)
    lines = ["# Ground plane under the reference poses", "", f"`{report['command']}`, one scan in {every}, "
             f"{report['date']}", "", "| sequence | class | planes | median [deg] | p90 | max | > 2 deg | > 4 deg |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        if r.get("planes", 0) < 2:
            lines.append(f"| {r['sequence']} | {r['class']} | {r.get('planes', 0)} | - | - | - | - | - |")
            continue
        lines.append(f"| {r['sequence']} | {r['class']} | {r['planes']} | {r['median_deg']:.2f} | {r['p90_deg']:.2f} | "
                     f"{r['max_deg']:.2f} | {100 * r['share_over_2deg']:.0f}% | {100 * r['share_over_4deg']:.0f}% |")
    write_text_atomic(out / "ground_reference.md", "\n".join(lines) + "\n")
    typer.echo(f"wrote {out / 'ground_reference.md'}")


if __name__ == "__main__":
    app()
