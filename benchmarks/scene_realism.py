"""``python -m benchmarks.scene_realism``: does the simulator's scene hold as much structure as real recordings?

LiDAR odometry is held by what stands around the sensor: a scan that sees mostly ground (whose rings move
with the sensor) pulls point-to-point ICP towards no motion and no turn. This benchmark counts, per scan, the
structure a KITTI-style bird's-eye view shows: 0.4 m columns with at least 5 occupied 0.4 m voxels (about 2 m
of something upright: facades, trees, poles, tall vehicles) within 20 m of the sensor, and columns with at
least 3 voxels within 10 m; and, where there are points, how evenly the scan's surfaces pin down its rotation
(the weakest / strongest eigenvalue of its point-to-plane rotation information, and the share of its normals
that are oblique). It reports the 5th, 25th and 50th percentile over the scans of:

- real recordings: KITTI odometry 05 and 06 (every 3rd BEV image of ../shared/data/real/kitti_bev, whose
  pixels are these very counts scaled so that the image maximum is 255, read with the maximum as the cap of
  10), the KITTI raw scans and the KITTI loop-pair scans, the MulRan riverside Ouster keyframes and the hku1
  Livox keyframes (each counted from its points and, like-for-like with 05 / 06, read from its BEV image);
- simulated: seeds 0-2 of every sensor profile (every 12th pose of a route, every 3rd keyframe of a walk,
  scanned afresh), the hdl64_car town before it was furnished, the ouster_keyframes route in the furnished town
  (for comparison), and the default world (demo, P-GAT training data).

    python -m benchmarks.scene_realism [--out benchmarks/results]
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import typer

from pgat_slam.place.bev_encoders import BEVConfig, column_counts, counts_image
from pgat_slam.io.poses import write_json_atomic, write_text_atomic
from pgat_slam.io.progress import PlainProgress

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
app = typer.Typer(add_completion=False, help=__doc__.splitlines()[0])

TALL_VOXELS, TALL_RADIUS_M = 5, 20.0
NEAR_VOXELS, NEAR_RADIUS_M = 3, 10.0
SIM_EVERY = 12  # poses of a simulated route between scanned ones
KITTI_EVERY = 3  # BEV images between counted ones
BEV = BEVConfig()


def progress_iter(items, label: str):
    """Yield ``items`` with a plain progress line now and then (stderr: also when output goes to a file)."""
    items = list(items)
    bar = PlainProgress(label, len(items), every_s=20.0, every_frac=0.25)
    for k, item in enumerate(items):
        yield item
        bar.update(k + 1)


def _radius_px() -> np.ndarray:
    c = BEV.centre
    yy, xx = np.mgrid[: BEV.size, : BEV.size]
    return np.hypot(yy - c, xx - c) * BEV.resolution


_RADIUS = _radius_px()


def image_counts(image: np.ndarray) -> np.ndarray:
    """Column counts as read back from a BEV image taking its maximum (255) for the cap of 10: the true counts
    wherever some column of the image holds 4 m of something, inflated where none does."""
    return np.rint(image.astype(np.float64) * BEV.max_count / 255.0)


def structure(counts: np.ndarray) -> tuple[int, int]:
    """(tall columns within 20 m, near columns within 10 m) of a (size, size) array of column counts."""
    tall = int(((counts >= TALL_VOXELS) & (_RADIUS < TALL_RADIUS_M)).sum())
    near = int(((counts >= NEAR_VOXELS) & (_RADIUS < NEAR_RADIUS_M)).sum())
    return tall, near


def rotation_information(points: np.ndarray, voxel: float = 0.5, radius: float = 1.0,
                         max_range: float = 100.0) -> tuple[float, float]:
    """How evenly a scan's surfaces pin down its rotation, as point-to-plane ICP sees them: the rotation block of
    the information sum(J^T J), J = [p x n, n] over 0.5 m voxels and their normals, with the translation
    marginalised out. Returns (weakest / strongest eigenvalue, share of normals that are oblique: 0.3 <= |n_z|
    <= 0.8, neither ground-like nor wall-like)."""
    import open3d as o3d

    p = np.asarray(points, np.float64)[:, :3]
    p = p[np.einsum("ij,ij->i", p, p) <= max_range ** 2]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel)
    if len(cloud.points) < 20:
        return np.nan, np.nan
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=20))
    q, n = np.asarray(cloud.points), np.asarray(cloud.normals)
    J = np.concatenate([np.cross(q, n), n], 1)  # (M, 6): d residual / d (rotation, translation)
    H = J.T @ J
    S = H[:3, :3] - H[:3, 3:] @ np.linalg.solve(H[3:, 3:], H[:3, 3:].T)
    w = np.linalg.eigvalsh(S)
    nz = np.abs(n[:, 2])
    return float(w[0] / w[2]) if w[2] > 0 else 0.0, float(((nz >= 0.3) & (nz <= 0.8)).mean())


def both_readings(points: np.ndarray) -> tuple[float, ...]:
    """(tall, near) as read from the cloud's BEV image (like KITTI 05 / 06), (tall, near) of its true counts, and
    its rotation information (ratio, oblique share)."""
    counts = column_counts(points)
    return (*structure(image_counts(counts_image(counts))), *structure(counts), *rotation_information(points))


def _image_only(image: np.ndarray) -> tuple[float, ...]:
    return (*structure(image_counts(image)), np.nan, np.nan, np.nan, np.nan)


def _load_points(path: Path) -> np.ndarray:
    if path.suffix == ".bin":
        return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]
    import open3d as o3d

    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


def real_rows() -> list[tuple[str, str, list[tuple]]]:
    """(name, sensor, per-scan counts) of every real recording present."""
    from PIL import Image

    rows = []
    for seq in ("05", "06"):
        files = sorted((DATA / "kitti_bev" / seq / "imgs").glob("*.png"))[::KITTI_EVERY]
        if files:
            rows.append((f"KITTI {seq} (BEV images)", "HDL-64",
                         [_image_only(np.asarray(Image.open(f))) for f in progress_iter(files, f"KITTI {seq}")]))
    scans = sorted((DATA / "kitti_raw_hdl64_short").glob("*.pcd")) + sorted((DATA / "kitti_loop_pairs" / "scans").glob("*.bin"))
    if scans:
        rows.append(("KITTI raw + loop-pair scans", "HDL-64", [both_readings(_load_points(f)) for f in scans]))
    for name, sensor in (("mulran_riverside02_ouster", "Ouster OS1-64"), ("hku1_livox_loop", "Livox Avia")):
        files = sorted((DATA / name / "Scans").glob("*.pcd"))[::3]
        if files:
            rows.append((name, sensor, [both_readings(_load_points(f)) for f in progress_iter(files, name)]))
    return rows


def _car_counts(sim, label: str) -> list[tuple]:
    from pgat_slam.simulation import route_poses
    from pgat_slam.simulation.world import World
    from pgat_slam.simulation.writer import scan_rng

    poses = route_poses(sim)
    world = World.from_config(sim)
    index = range(0, len(poses), SIM_EVERY)
    return [both_readings(world.scan(poses[i], scan_rng(sim, i))[:, :3]) for i in progress_iter(index, label)]


def _walk_counts(config, label: str) -> list[tuple]:
    from pgat_slam.simulation.campus import Campus
    from pgat_slam.simulation.walk import walk_keyframes

    poses, _ = walk_keyframes(config)
    campus = Campus(config)
    index = range(0, len(poses), 3)
    return [both_readings(campus.scan(poses[i], np.random.default_rng([config.seed, i]), i)[:, :3])
            for i in progress_iter(index, label)]


def simulated_rows(seeds=(0, 1, 2)) -> list[tuple[str, str, list[tuple]]]:
    from pgat_slam.simulation import SimulationConfig
    from pgat_slam.simulation.profiles import PROFILES, _compact_town, profile_config

    rows = []
    for profile in PROFILES:
        for seed in seeds:
            config = profile_config(profile, seed)
            label = f"sim {profile} s{seed}"
            counts = _walk_counts(config, label) if profile == "livox_handheld" else _car_counts(config.sim, label)
            rows.append((label, profile, counts))
    # The hdl64_car town as it was before it was furnished, the ouster_keyframes town furnished, the default world.
    for profile, blocks, furnished in (("hdl64_car", (45.0, 60.0), False), ("ouster_keyframes", (60.0, 85.0), True)):
        for seed in seeds:
            sim = profile_config(profile, seed).sim
            sim = sim.model_copy(update={"world": _compact_town(False, *blocks, furnished=furnished)})
            label = f"sim {profile} s{seed}, {'furnished' if furnished else 'unfurnished'} town"
            rows.append((label, profile, _car_counts(sim, label)))
    for seed in seeds:
        rows.append((f"sim default world s{seed}", "HDL-64", _car_counts(SimulationConfig(seed=seed), f"default s{seed}")))
    return rows


def summary(counts: list[tuple]) -> dict:
    c = np.asarray(counts, float)
    pct = lambda a: None if np.isnan(a).all() else [float(np.nanpercentile(a, q)) for q in (5, 25, 50)]  # noqa: E731
    names = ("tall_image", "near_image", "tall_true", "near_true", "rotation_ratio", "oblique_share")
    return {"scans": len(c), **{f"{k}_p5_p25_p50": pct(c[:, j]) for j, k in enumerate(names)}}


@app.command()
def main(out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder")) -> None:
    start = time.time()
    rows = [(name, sensor, summary(c)) for name, sensor, c in real_rows() + simulated_rows()]
    report = {"command": "python -m benchmarks.scene_realism", "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "seconds": time.time() - start, "tall": f">= {TALL_VOXELS} voxels within {TALL_RADIUS_M:.0f} m",
              "near": f">= {NEAR_VOXELS} voxels within {NEAR_RADIUS_M:.0f} m",
              "rows": [{"name": n, "sensor": s, **r} for n, s, r in rows]}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "scene_realism.json", report)
    fmt = lambda v, d=0: "-" if v is None else " / ".join(f"{x:.{d}f}" for x in v)  # noqa: E731
    lines = ["# Structure around the sensor: real recordings and the simulator", "",
             f"`{report['command']}`: {report['date']}, {report['seconds'] / 60:.1f} min. Per scan, BEV columns "
             f"(0.4 m) with {report['tall']} (tall) and with {report['near']} (near); 5th / 25th / 50th "
             "percentile over the scans. *image*: as read back from the scan's BEV image taking its maximum for "
             "the cap of 10 voxels, the only reading KITTI 05 / 06's images allow (it inflates a scan with no "
             "column of 4 m); *true*: counted from the points. *rotation*: weakest / strongest eigenvalue of the "
             "scan's point-to-plane rotation information (0.5 m voxels, translation marginalised; near 0: a rotation "
             "the scan barely constrains); *oblique*: share of its normals neither ground- nor wall-like.", "",
             "| recording | sensor | scans | tall, image | tall, true | near, image | near, true | rotation | oblique |",
             "|---|---|---|---|---|---|---|---|---|"]
    for n, s, r in rows:
        lines.append(f"| {n} | {s} | {r['scans']} | {fmt(r['tall_image_p5_p25_p50'])} | {fmt(r['tall_true_p5_p25_p50'])} | "
                     f"{fmt(r['near_image_p5_p25_p50'])} | {fmt(r['near_true_p5_p25_p50'])} | "
                     f"{fmt(r['rotation_ratio_p5_p25_p50'], 2)} | {fmt(r['oblique_share_p5_p25_p50'], 2)} |")
    write_text_atomic(out / "scene_realism.md", "\n".join(lines) + "\n")
    typer.echo(f"wrote {out / 'scene_realism.md'}")


if __name__ == "__main__":
    app()
