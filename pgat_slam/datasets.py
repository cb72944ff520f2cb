"""Readers: every format kiss-icp's dataloaders read, the project's synthetic layout, and a reference pose file.

``open_sequence(path)`` returns a duck-typed sequence (``len``, ``seq[i] -> (points, timestamps)``) with
``name``, ``times`` (seconds per scan or None) and ``gt_poses`` ((N, 4, 4) T_world_sensor or None).
Scans are read by kiss-icp's own loaders (``kiss_icp.datasets.dataset_factory``); the synthetic layout
written by ``pgat-slam simulate`` (a ``pgat_sim.json`` marker, ``velodyne/*.bin``, ``poses.txt``,
``times.txt``) is recognised and its ground truth attached automatically.
"""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path

import numpy as np
from kiss_icp.datasets import available_dataloaders, dataset_factory, supported_file_extensions

from pgat_slam.poses_io import align_reference, read_poses

SIM_MARKER = "pgat_sim.json"


class SequenceError(ValueError):
    """A sequence that cannot be read; the message names what is wrong."""


def guess_dataloader(path: Path) -> str:
    """kiss-icp's own rule: .bag or metadata.yaml -> rosbag, .pcap -> ouster, .mcap -> mcap, else generic."""
    if path.is_file():
        suffix = path.suffix.lower()
        return {".bag": "rosbag", ".pcap": "ouster", ".mcap": "mcap"}.get(suffix, "generic")
    if (path / "metadata.yaml").exists():
        return "rosbag"
    return "generic"


class ScanSequence:
    """A kiss-icp dataset plus optional per-scan times and reference poses."""

    def __init__(self, dataset, name: str, times: np.ndarray | None, gt_poses: np.ndarray | None, source: Path):
        self.dataset = dataset
        self.name = name
        self.times = times
        self.gt_poses = gt_poses
        self.source = source

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        frame = self.dataset[i]
        points, stamps = frame if isinstance(frame, tuple) else (frame, np.array([]))
        return np.asarray(points, dtype=np.float64)[:, :3], np.asarray(stamps, dtype=np.float64).ravel()


def _find_times(scan_dir: Path, n: int) -> np.ndarray | None:
    """A ``times.txt`` (one time per scan) inside the scan folder or beside it, if it has n rows."""
    for candidate in (scan_dir / "times.txt", scan_dir.parent / "times.txt"):
        if candidate.is_file():
            try:
                times = np.loadtxt(candidate, ndmin=1, dtype=np.float64)
            except ValueError:
                continue
            if times.ndim == 1 and len(times) == n:
                return times
    return None


def _load_kiss_dataset(dataloader: str, path: Path, **kwargs):
    if dataloader not in available_dataloaders():
        raise SequenceError(f"unknown dataloader '{dataloader}'; available: {', '.join(available_dataloaders())}")
    if dataloader == "generic":
        if not path.is_dir():
            raise SequenceError(f"sequence folder does not exist: {path}")
        exts = tuple("." + e for e in supported_file_extensions())
        if not any(f.lower().endswith(exts) for f in os.listdir(path)):
            raise SequenceError(f"no readable scans in {path} (looked for {' '.join(exts)})")
    try:  # kiss-icp's loaders print guesses and may call sys.exit on unreadable files
        with contextlib.redirect_stdout(io.StringIO()):
            return dataset_factory(dataloader, path, **kwargs)
    except SystemExit:
        raise SequenceError(f"kiss-icp's '{dataloader}' loader cannot read the scans in {path}") from None
    except (FileNotFoundError, ValueError, KeyError, RuntimeError, ImportError) as e:
        raise SequenceError(f"kiss-icp's '{dataloader}' loader failed on {path}: {e}") from None


def open_sequence(
    path: Path | str,
    dataloader: str = "auto",
    sequence: str | None = None,
    topic: str | None = None,
    gt: Path | str | None = None,
    gt_align: str = "auto",
) -> ScanSequence:
    """Open a sequence folder/file; ``gt`` is an optional KITTI 3x4 or TUM reference pose file."""
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"sequence path does not exist: {path}")

    if (path / SIM_MARKER).is_file():  # the project's synthetic layout
        dataset = _load_kiss_dataset("generic", path / "velodyne")
        times = _find_times(path / "velodyne", len(dataset))
        sim_gt, _ = read_poses(path / "poses.txt")
        if len(sim_gt) != len(dataset):
            raise SequenceError(f"{path / 'poses.txt'} has {len(sim_gt)} poses but {path / 'velodyne'} has {len(dataset)} scans")
        seq = ScanSequence(dataset, path.name, times, sim_gt, path)
    else:
        loader = guess_dataloader(path) if dataloader == "auto" else dataloader
        kwargs = {k: v for k, v in (("sequence", sequence), ("topic", topic)) if v is not None}
        dataset = _load_kiss_dataset(loader, path, **kwargs)
        if len(dataset) == 0:
            raise SequenceError(f"no scans in {path}")
        times = _find_times(path, len(dataset)) if path.is_dir() else None
        own_gt = getattr(dataset, "gt_poses", None)
        name = str(getattr(dataset, "sequence_id", path.stem))
        seq = ScanSequence(dataset, name, times, None if own_gt is None else np.asarray(own_gt), path)

    if gt is not None:
        ref_poses, ref_times = read_poses(Path(gt))
        index = align_reference(ref_poses, ref_times, len(seq), seq.times, by=gt_align).index
        poses = np.full((len(seq), 4, 4), np.nan)
        valid = index >= 0
        poses[valid] = ref_poses[index[valid]]
        seq.gt_poses = poses
    return seq
