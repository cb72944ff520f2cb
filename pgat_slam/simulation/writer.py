"""Writing and reading simulated sequences (KITTI-style folders with a pgat_sim.json marker).

Layout::

    OUT_DIR/
      pgat_sim.json        marker + metadata: format, version, seeds, session, config, scan count, world bounds
      velodyne/000000.bin  KITTI float32 x y z intensity in the sensor frame, one file per scan
      poses.txt            ground truth T_world_sensor, KITTI 3x4 row-major per line, one line per scan
      times.txt            seconds, one per scan
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Callable

import numpy as np
from rich.progress import Progress

from pgat_slam.io.output_files import Output, OutputLocks
from pgat_slam.io.output_folder import check_output, clean_stale, make_staging, publish, remove_staging
from pgat_slam.simulation.config import SimulationConfig
from pgat_slam.simulation.route import route_poses
from pgat_slam.simulation.world import World

log = logging.getLogger(__name__)
MARKER = "pgat_sim.json"
FORMAT, VERSION = "pgat-sim", 1
_NOISE_STREAM = 2000


def scan_rng(config: SimulationConfig, index: int) -> np.random.Generator:
    """The sensor-noise generator of scan ``index``: scans are reproducible one by one, in any order."""
    return np.random.default_rng([config.seed, _NOISE_STREAM + config.session, config.route.variant, index])


def check_out_dir(out_dir: Path, overwrite: bool) -> Path:
    """``out_dir`` as a Path, checked before anything is simulated.

    FileExistsError if it is a file, or a non-empty folder without ``overwrite``; a folder that is not a
    simulated sequence is never replaced, and the output may not be the current folder or hold it.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out_dir} is not empty (pass overwrite=True to replace it)")
        if not (out_dir / MARKER).is_file():
            raise FileExistsError(f"{out_dir} is not a simulated sequence (no {MARKER} in it), so it is not replaced; "
                                  f"move it away or choose another folder")
    check_output(out_dir, overwrite=True, option="the output folder", marker=MARKER)  # not the current folder, nor above it
    return out_dir


def write_sequence(
    out_dir: Path,
    poses: np.ndarray,
    times: np.ndarray,
    scan: Callable[[int, np.ndarray], np.ndarray],
    meta: dict,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Write scans ``scan(i, poses[i]) -> (M, 4) float32``, ``poses`` (N, 4, 4), ``times`` (N,) and the marker
    (``meta`` after the format keys, plus scan count and mean points per scan) to ``out_dir``, atomically.

    Raises FileExistsError as :func:`check_out_dir`. The scans are written into a marked staging folder beside
    ``out_dir`` (see pgat_slam.io.output_folder), removed on any error or interrupt.
    """
    out_dir = check_out_dir(out_dir, overwrite)
    with OutputLocks() as locks:  # a second simulate into the same folder refuses while this one writes
        locks.acquire(Output(out_dir, "the output folder", folder=True))
        return _write_sequence(out_dir, poses, times, scan, meta, progress)


def _write_sequence(out_dir: Path, poses, times, scan, meta: dict, progress: bool) -> Path:
    for note in clean_stale(out_dir):
        log.warning(note)
    tmp = make_staging(out_dir)
    try:
        (tmp / "velodyne").mkdir()
        n_points = np.zeros(len(poses), int)
        with Progress(disable=not progress) as bar:
            task = bar.add_task(f"simulating {out_dir.name}", total=len(poses))
            for i, pose in enumerate(poses):
                points = scan(i, pose)
                points.tofile(tmp / "velodyne" / f"{i:06d}.bin")
                n_points[i] = len(points)
                bar.advance(task)
        np.savetxt(tmp / "poses.txt", poses[:, :3, :].reshape(-1, 12), fmt="%.9e")
        np.savetxt(tmp / "times.txt", times, fmt="%.6f")
        full = {"format": FORMAT, "version": VERSION, **{k: meta[k] for k in _HEAD_KEYS if k in meta},
                "num_scans": len(poses), "points_per_scan_mean": float(n_points.mean()),
                "route_length_m": float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))),
                **{k: v for k, v in meta.items() if k not in _HEAD_KEYS}}
        (tmp / MARKER).write_text(json.dumps(full, indent=2))
        publish(tmp, out_dir)  # an old sequence is renamed aside and removed only once the new one is in place
    except BaseException:
        remove_staging(tmp)
        raise
    return out_dir


_HEAD_KEYS = ("seed", "session", "route_variant")  # written before the scan statistics


def simulate(out_dir: Path, config: SimulationConfig, progress: bool = True, overwrite: bool = False) -> Path:
    """Simulate the drive of ``config`` and write it to ``out_dir`` (atomically); returns ``out_dir``.

    Raises FileExistsError if ``out_dir`` exists and is not empty, unless ``overwrite``.
    """
    check_out_dir(out_dir, overwrite)
    poses = route_poses(config)  # (N, 4, 4)
    world = World.from_config(config)
    meta = {
        "seed": config.seed,
        "session": config.session,
        "route_variant": config.route.variant,
        "world_bounds": world.bounds,
        "frame": "poses are T_world_sensor in the world frame shared by all sessions and variants of a seed",
        "config": config.model_dump(),
    }
    return write_sequence(out_dir, poses, np.arange(len(poses)) / config.route.rate_hz,
                          lambda i, pose: world.scan(pose, scan_rng(config, i)), meta, progress, overwrite)


def is_simulated(seq_dir: Path) -> bool:
    """Whether ``seq_dir`` is a complete sequence written by :func:`simulate`."""
    try:
        return read_metadata(seq_dir)["format"] == FORMAT
    except (OSError, ValueError, KeyError, TypeError):
        return False


def read_metadata(seq_dir: Path) -> dict:
    """The contents of ``seq_dir/pgat_sim.json``."""
    path = Path(seq_dir) / MARKER
    if not path.is_file():
        raise ValueError(f"{seq_dir} is not a simulated sequence (no {MARKER})")
    return json.loads(path.read_text())


def load_poses_kitti(path: Path) -> np.ndarray:
    """KITTI pose file (3x4 row-major per line) -> (N, 4, 4)."""
    rows = np.loadtxt(path, ndmin=2)
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers per line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def read_scan(path: Path) -> np.ndarray:
    """A KITTI .bin scan -> (N, 4) float32 x y z intensity."""
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def load_simulated(seq_dir: Path) -> tuple[list[Path], np.ndarray, np.ndarray]:
    """-> (scan paths (N,), ground-truth poses (N, 4, 4) T_world_sensor, times (N,) s) of a simulated sequence."""
    seq_dir = Path(seq_dir)
    meta = read_metadata(seq_dir)
    scans = sorted((seq_dir / "velodyne").glob("*.bin"))
    poses = load_poses_kitti(seq_dir / "poses.txt")
    times = np.loadtxt(seq_dir / "times.txt", ndmin=1)
    if not len(scans) == len(poses) == len(times) == meta["num_scans"]:
        raise ValueError(
            f"{seq_dir}: {len(scans)} scans, {len(poses)} poses, {len(times)} times, metadata says {meta['num_scans']}"
        )
    return scans, poses, times
