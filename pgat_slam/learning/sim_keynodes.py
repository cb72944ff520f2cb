"""Keynode sequences straight from the simulator (no scans written): P-GAT's training and test data.

For one ``SimulationConfig`` (world seed, session, route variant): the ground-truth route, a keynode every
``spacing_m`` of travel (the first one at a per-session random offset in [0, spacing_m), so that two
sessions of one route do not sample the very same spots, as in real multi-session data), a raycast scan
at each keynode only, and one global descriptor per scan from an :class:`~pgat_slam.place.descriptors.Encoder`.

Odometry-like position error (``DriftConfig``): in SLAM, P-GAT sees odometry (or optimised) positions, not
ground truth. P-GAT only looks at positions inside one subgraph, relative to its centroid, so what it
sees of odometry drift is the slow, smooth distortion of the path over a window. We model it as a smooth
random error field along travel, e(s) = white noise smoothed by a Gaussian of sigma ``length_m / 2``,
scaled to RMS ``rms_m`` per horizontal axis (``rms_z_m`` vertically), added to the ground truth.
The defaults (1.0 m RMS, 200 m) distort a 100 m stretch of the path by the order of KISS-ICP's drift
(docs/results/place_recognition.md, "Notes carried from the code"), while the error stays bounded, so the
labels that training and evaluation derive from the same positions (``pgat_slam.learning.training`` and
``pgat_slam.learning.evaluation`` take one position array) stay within a few metres of the truth (positives
< 10 m, negatives >= 50 m, evaluation radius 25 m).
Unbounded integrated drift (hundreds of metres of heading error) would corrupt those labels.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.ndimage import gaussian_filter1d

from pgat_slam.place.descriptors import Encoder
from pgat_slam.learning.keynode_data import KeynodeSequence, load_npz, save_npz
from pgat_slam.metrics import path_distances
from pgat_slam.simulation import SimulationConfig, World, route_poses, scan_rng

_OFFSET_STREAM, _DRIFT_STREAM = 3001, 3002
WORLD_OFFSET_M = 100_000.0  # metres between the frames of two world seeds (see simulated_sessions)
CACHE_VERSION = 1  # bump when the keynode recipe changes: old cache files are then ignored


class DriftConfig(BaseModel):
    """Smooth, bounded odometry-like error added to keynode positions (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="add the error (False: ground-truth positions)")
    rms_m: float = Field(1.0, ge=0, description="RMS of the error per horizontal axis, metres")
    rms_z_m: float = Field(0.3, ge=0, description="RMS of the vertical error, metres")
    length_m: float = Field(200.0, gt=0, description="smoothing length along travel (Gaussian sigma = length_m / 2), metres")


class SimKeynodeConfig(BaseModel):
    """How keynodes are taken from a simulated drive."""

    model_config = ConfigDict(extra="forbid")

    spacing_m: float = Field(10.0, gt=0, description="travel between keynodes, metres (the pipeline's default)")
    random_offset: bool = Field(True, description="start each session's keynodes at a random travel in [0, spacing)")
    drift: DriftConfig = Field(default_factory=DriftConfig)


def keynode_indices(poses: np.ndarray, spacing_m: float, offset_m: float = 0.0) -> np.ndarray:
    """Scan indices of the keynodes: the first scan at >= offset_m of travel, then one every spacing_m.

    poses (N,4,4) -> (K,) int64. Same rule as ``KeynodeSelector`` (a keynode once the travel since the
    last one reaches spacing_m), applied to ground-truth travel.
    """
    if spacing_m <= 0:
        raise ValueError(f"spacing_m must be > 0, got {spacing_m}")
    if not 0 <= offset_m:
        raise ValueError(f"offset_m must be >= 0, got {offset_m}")
    travel = path_distances(poses[:, :3, 3])
    out, next_at = [], offset_m
    for i, t in enumerate(travel):
        if t >= next_at:
            out.append(i)
            next_at = t + spacing_m
    return np.asarray(out, np.int64)


def drift_error(travel: np.ndarray, cfg: DriftConfig, rng: np.random.Generator) -> np.ndarray:
    """Smooth random position error (n,3) metres at the cumulative travel values (n,) (see module doc)."""
    if not cfg.enabled or len(travel) == 0:
        return np.zeros((len(travel), 3))
    grid = np.arange(0.0, travel[-1] + 2.0, 1.0)  # 1 m samples along the path
    pad = int(3 * cfg.length_m)
    noise = rng.normal(size=(len(grid) + 2 * pad, 3))
    smooth = gaussian_filter1d(noise, cfg.length_m / 2, axis=0, mode="wrap")[pad:-pad]  # (G,3)
    smooth /= smooth.std(0).clip(1e-12) if len(grid) > 1 else 1.0
    smooth *= [cfg.rms_m, cfg.rms_m, cfg.rms_z_m]
    return np.stack([np.interp(travel, grid, smooth[:, k]) for k in range(3)], 1)


def _rng(sim: SimulationConfig, stream: int) -> np.random.Generator:
    return np.random.default_rng([sim.seed, sim.session, sim.route.variant, stream])


def sequence_name(sim: SimulationConfig) -> str:
    """The name of a simulated drive's keynode sequence; :func:`world_seed` reads the world back from it."""
    return f"sim-seed{sim.seed}-session{sim.session}-variant{sim.route.variant}"


def world_seed(name: str) -> int | None:
    """The world seed of a ``sequence_name``, None for any other name."""
    m = re.match(r"sim-seed(\d+)-session\d+-variant\d+$", name)
    return int(m.group(1)) if m else None


def keynode_scans(
    sim: SimulationConfig, cfg: SimKeynodeConfig
) -> tuple[np.ndarray, np.ndarray, Iterator[np.ndarray]]:
    """(scan indices (K,), keynode poses (K,4,4) ground truth, a generator of their scans (N,3) float64)."""
    poses = route_poses(sim)
    offset = _rng(sim, _OFFSET_STREAM).uniform(0, cfg.spacing_m) if cfg.random_offset else 0.0
    idx = keynode_indices(poses, cfg.spacing_m, offset)
    world = World(sim.world, sim.seed, sim.session, sim.lidar)

    def scans() -> Iterator[np.ndarray]:
        for i in idx:  # the scan the writer would store at index i (same noise stream)
            yield world.scan(poses[i], scan_rng(sim, int(i)))[:, :3].astype(np.float64)

    return idx, poses[idx], scans()


def simulated_keynodes(
    sim: SimulationConfig,
    encoder: Encoder,
    cfg: SimKeynodeConfig | None = None,
    on_keynode: Callable[[], None] | None = None,
) -> KeynodeSequence:
    """The keynode sequence of one simulated drive: positions (GT + optional drift), descriptors, times."""
    cfg = cfg or SimKeynodeConfig()
    idx, poses, scans = keynode_scans(sim, cfg)
    desc = np.zeros((len(poses), encoder.dim), np.float32)
    for k, points in enumerate(scans):
        desc[k] = encoder.encode(points)
        if on_keynode is not None:
            on_keynode()
    empty = np.linalg.norm(desc, axis=1) == 0
    if empty.any():  # a keynode that saw nothing in range: KeynodeSequence refuses zero descriptors
        raise ValueError(f"{sequence_name(sim)}: {int(empty.sum())} keynodes have an all-zero descriptor")
    pos = poses[:, :3, 3]
    travel = path_distances(pos)
    pos = pos + drift_error(travel, cfg.drift, _rng(sim, _DRIFT_STREAM))
    name = sequence_name(sim)
    return KeynodeSequence(name, pos, desc, idx / sim.route.rate_hz, run_id=name)  # scan i at i / rate_hz


def cache_key(sim: SimulationConfig, encoder: Encoder, cfg: SimKeynodeConfig) -> str:
    """Hash of everything that determines a cached sequence."""
    enc_cfg = getattr(encoder, "cfg", None)
    payload = {
        "version": CACHE_VERSION,
        "sim": sim.model_dump(mode="json"),
        "keynodes": cfg.model_dump(mode="json"),
        "encoder": encoder.name,
        "dim": encoder.dim,
        "encoder_cfg": enc_cfg.model_dump(mode="json") if hasattr(enc_cfg, "model_dump") else None,
        "encoder_extra": getattr(encoder, "cache_token", None),  # e.g. a hash of learned weights
    }
    return hashlib.sha1(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


def simulated_sessions(
    seeds: Sequence[int],
    sessions: Sequence[int],
    variants: Sequence[int],
    encoder: Encoder,
    cfg: SimKeynodeConfig | None = None,
    cache_dir: Path | None = None,
    base: SimulationConfig | None = None,
    progress: bool = True,
    timings: dict[str, float] | None = None,
    world_offset_m: float = WORLD_OFFSET_M,
) -> list[KeynodeSequence]:
    """Keynode sequences of every (seed, session, variant), in that nested order, cached as npz.

    ``base`` gives the world, LiDAR and route settings (default: ``SimulationConfig()``); the cache file
    ``<cache_dir>/<name>-<hash>.npz`` is keyed by the full simulation, keynode and encoder configuration.
    Positions of world seed s are shifted by s * ``world_offset_m`` along x: training and evaluation treat
    all runs as one world frame, and the towns of different seeds overlap in their own coordinates, so
    without the shift a street of world 1 would "match" a street of world 2. P-GAT only sees positions
    relative to each subgraph, so the shift changes nothing else (the cache stores unshifted positions).
    ``timings``, if given, receives the seconds each freshly simulated sequence took (cache hits: none).
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    cfg = cfg or SimKeynodeConfig()
    base = base or SimulationConfig()
    sims = []
    for seed in seeds:
        for session in sessions:
            for variant in variants:
                route = base.route.model_copy(update={"variant": variant})
                sims.append(base.model_copy(update={"seed": seed, "session": session, "route": route}))
    if not sims:
        raise ValueError("simulated_sessions: no (seed, session, variant) combination given")
    out: list[KeynodeSequence] = []
    columns = (TextColumn("[bold]keynodes[/] {task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, disable=not progress) as bar:
        overall = bar.add_task("sessions", total=len(sims))
        for sim in sims:
            path = None if cache_dir is None else Path(cache_dir) / f"{sequence_name(sim)}-{cache_key(sim, encoder, cfg)}.npz"
            if path is not None and path.is_file():
                seq = load_npz(path)[0]
                seq.run_id = seq.name
            else:
                task = bar.add_task(sequence_name(sim), total=None)
                t0 = time.perf_counter()
                seq = simulated_keynodes(sim, encoder, cfg, on_keynode=lambda: bar.advance(task))
                if timings is not None:
                    timings[seq.name] = time.perf_counter() - t0
                bar.remove_task(task)
                if path is not None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    tmp = path.with_suffix(".tmp.npz")
                    save_npz(tmp, [seq])
                    tmp.replace(path)
            seq.positions = seq.positions + [sim.seed * world_offset_m, 0.0, 0.0]
            out.append(seq)
            bar.advance(overall)
    return out
