"""``python -m benchmarks.motion_realism``: does the simulator move like the real sensor classes?

Cars: per-scan yaw rate (deg per scan at 10 Hz) and its change from one scan to the next (what a
constant-velocity motion model misses at a corner's entry) for KITTI odometry 05 and 06
(../shared/data/real/kitti_bev, ground truth, 10 Hz) and for the simulator's car routes: the hdl64_car
profile's seeds, the same routes without the profile's steering limit (circular corners), and the default
world (demo, P-GAT training data). Hand-held: rotation between keyframes, turn rate, yaw rate and the change
of the rotation step for hku1_livox_loop (LIO poses and times) and the livox_handheld profile's walks. Poses
only: no scan is simulated, so this runs in seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from pgat_slam.simulation import SimulationConfig, route_poses
from pgat_slam.simulation.profiles import profile_config
from pgat_slam.simulation.walk import walk_keyframes

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
app = typer.Typer(add_completion=False)


def _poses(path: Path) -> np.ndarray:
    """KITTI 3x4 rows -> (N, 4, 4), rotations re-orthonormalised (text files round them)."""
    from scipy.spatial.transform import Rotation

    rows = np.loadtxt(path).reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3] = rows
    poses[:, :3, :3] = Rotation.from_matrix(poses[:, :3, :3]).as_matrix()
    return poses


def _steps(poses: np.ndarray) -> np.ndarray:
    """Relative rotations of consecutive poses (N - 1, 3, 3)."""
    return np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])


def car_row(name: str, poses: np.ndarray, rate_hz: float = 10.0) -> str:
    """Yaw rate per scan and its change per scan (deg), lateral acceleration (m/s^2) of a drive at ``rate_hz``."""
    rel = _steps(poses)
    yaw = np.degrees(np.arctan2(rel[:, 1, 0], rel[:, 0, 0]))  # (N - 1,) signed, deg per scan
    change = np.abs(np.diff(yaw))
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * rate_hz
    lateral = speed * np.radians(np.abs(yaw)) * rate_hz
    return (f"| {name} | {len(poses)} | {np.abs(yaw).max():.2f} | {np.percentile(np.abs(yaw), 99):.2f} | "
            f"{change.max():.2f} | {np.percentile(change, 99.9):.2f} | {np.percentile(change, 99):.2f} | "
            f"{lateral.max():.2f} |")


def walk_row(name: str, poses: np.ndarray, times: np.ndarray) -> str:
    """Rotation between keyframes, turn rate, yaw rate and the constant-velocity miss of a hand-held walk."""
    from scipy.spatial.transform import Rotation

    rel = Rotation.from_matrix(_steps(poses))
    angle = np.degrees(np.linalg.norm(rel.as_rotvec(), axis=1))
    dt = np.diff(times)
    rate = angle / dt
    yaw = np.unwrap(Rotation.from_matrix(poses[:, :3, :3]).as_euler("zyx")[:, 0])
    yaw_rate = np.degrees(np.abs(np.diff(yaw))) / dt
    miss = np.degrees(np.linalg.norm((rel[1:] * rel[:-1].inv()).as_rotvec(), axis=1))
    return (f"| {name} | {len(poses)} | {np.median(angle):.1f} / {np.percentile(angle, 95):.1f} / {angle.max():.1f} | "
            f"{np.median(rate):.0f} / {np.percentile(rate, 95):.0f} / {rate.max():.0f} | "
            f"{np.percentile(yaw_rate, 95):.0f} / {yaw_rate.max():.0f} | "
            f"{np.median(miss):.1f} / {np.percentile(miss, 95):.1f} / {miss.max():.1f} |")


@app.command()
def main(seeds: int = typer.Option(3, help="simulator seeds per profile")) -> None:
    print("Cars (10 Hz): yaw rate and its change, deg per scan; lateral acceleration, m/s^2\n")
    print("| drive | scans | yaw max | yaw p99 | change max | change p99.9 | change p99 | lateral max |")
    print("|---|---|---|---|---|---|---|---|")
    for seq in ("05", "06"):
        path = DATA / "kitti_bev" / seq / "pose.txt"
        if path.is_file():
            print(car_row(f"KITTI {seq}", _poses(path)))
    for seed in range(seeds):
        sim = profile_config("hdl64_car", seed).sim
        print(car_row(f"hdl64_car s{seed}", route_poses(sim)))
        circular = sim.model_copy(update={"route": sim.route.model_copy(update={"max_yaw_accel_dps2": None})})
        print(car_row(f"hdl64_car s{seed}, circular corners", route_poses(circular)))
    print(car_row("default world (demo)", route_poses(SimulationConfig())))

    print("\nHand-held keyframes: rotation between keyframes (deg), turn rate (deg/s), yaw rate (deg/s) and the change "
          "of the rotation step (deg, what constant velocity misses), as median / p95 / max\n")
    print("| walk | keyframes | rotation | turn rate | yaw rate p95 / max | step change |")
    print("|---|---|---|---|---|---|")
    hku1 = DATA / "hku1_livox_loop"
    if (hku1 / "odom_poses.txt").is_file():
        print(walk_row("hku1_livox_loop (LIO)", _poses(hku1 / "odom_poses.txt"), np.loadtxt(hku1 / "times.txt")))
    for seed in range(seeds):
        poses, times = walk_keyframes(profile_config("livox_handheld", seed, length=60.0))
        print(walk_row(f"livox_handheld s{seed} (60 m)", poses, times))


if __name__ == "__main__":
    app()
