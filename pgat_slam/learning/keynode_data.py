"""Keynode sequences (positions + global descriptors per run) for P-GAT training and evaluation, and loaders.

npz layout (one file):
- ``positions``: (n, 3) or (n, 2) float, metres, one world frame shared by all runs (2-D gets z = 0);
- ``descriptors``: (n, E) float, one global descriptor per keynode (L2-normalised on load);
- optional ``timestamps``: (n,) float seconds;
- optional ``run_ids``: (n,) int or str, the run of each keynode: a multi-run file is split into one
  sequence per distinct id, in order of first appearance, keeping the keynodes' order within each run;
- optional ``names``: (R,) str, one name per run (in the order above), otherwise ``<file stem>`` or
  ``<file stem>/<run id>``.
One npz per run works as well: pass several paths to ``load_npz``.

Pickle layout (the reference P-GAT code): a list with one entry per run, each ``[descriptors (n x E),
positions (n x 2 or 3)]``; 2-D positions get z = 0.
"""

from __future__ import annotations

import pickle
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pgat_slam.metrics import path_distances


@dataclass
class KeynodeSequence:
    """One run: keynode positions and descriptors, in travel order."""

    name: str
    positions: np.ndarray  # (n, 3) float64 metres, world frame
    descriptors: np.ndarray  # (n, E) float32, L2-normalised
    timestamps: np.ndarray | None = None  # (n,) float64 seconds
    run_id: str | None = None  # session / run identifier

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] not in (2, 3):
            raise ValueError(f"{self.name}: positions must be (n, 2) or (n, 3), got {pos.shape}")
        if pos.shape[1] == 2:
            pos = np.concatenate([pos, np.zeros((len(pos), 1))], axis=1)
        desc = np.asarray(self.descriptors, dtype=np.float32)
        if desc.ndim != 2:
            raise ValueError(f"{self.name}: descriptors must be (n, E), got {desc.shape}")
        if len(desc) != len(pos):
            raise ValueError(f"{self.name}: {len(pos)} positions but {len(desc)} descriptors")
        if len(pos) == 0:
            raise ValueError(f"{self.name}: no keynodes")
        if not np.isfinite(pos).all():
            raise ValueError(f"{self.name}: positions contain NaN or inf")
        if not np.isfinite(desc).all():
            raise ValueError(f"{self.name}: descriptors contain NaN or inf")
        norms = np.linalg.norm(desc, axis=1, keepdims=True)
        if (norms == 0).any():
            raise ValueError(f"{self.name}: descriptor {int(np.argmin(norms))} is all zeros")
        self.positions, self.descriptors = pos, desc / norms
        if self.timestamps is not None:
            ts = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
            if len(ts) != len(pos):
                raise ValueError(f"{self.name}: {len(pos)} positions but {len(ts)} timestamps")
            if not np.isfinite(ts).all():
                raise ValueError(f"{self.name}: timestamps contain NaN or inf")
            self.timestamps = ts

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def descriptor_dim(self) -> int:
        return self.descriptors.shape[1]

    def travel(self) -> np.ndarray:
        """(n,) cumulative travelled distance in metres along the keynodes, starting at 0."""
        return path_distances(self.positions)


def check_descriptor_dims(sequences: Sequence[KeynodeSequence]) -> int:
    """The common descriptor dimension of ``sequences``; ValueError if empty or mixed."""
    if not sequences:
        raise ValueError("no keynode sequences given")
    dims = {s.descriptor_dim for s in sequences}
    if len(dims) != 1:
        raise ValueError(f"sequences have different descriptor dimensions {sorted(dims)}")
    return dims.pop()


def load_npz(paths: str | Path | Sequence[str | Path]) -> list[KeynodeSequence]:
    """Load one or more npz files in the layout of the module docstring."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    out: list[KeynodeSequence] = []
    for path in map(Path, paths):
        if not path.is_file():
            raise FileNotFoundError(f"keynode file not found: {path}")
        with np.load(path, allow_pickle=False) as z:
            for key in ("positions", "descriptors"):
                if key not in z:
                    raise ValueError(f"{path}: missing array '{key}' (has {sorted(z.files)})")
            pos, desc = z["positions"], z["descriptors"]
            ts = z.get("timestamps")
            names = [str(n) for n in z["names"]] if "names" in z else None
            if "run_ids" not in z:
                out.append(KeynodeSequence(names[0] if names else path.stem, pos, desc, ts))
                continue
            run_ids = z["run_ids"]
            if len(run_ids) != len(pos):
                raise ValueError(f"{path}: {len(pos)} positions but {len(run_ids)} run_ids")
            _, first = np.unique(run_ids, return_index=True)
            order = run_ids[np.sort(first)]
            if names is not None and len(names) != len(order):
                raise ValueError(f"{path}: {len(order)} runs but {len(names)} names")
            for r, rid in enumerate(order):
                sel = run_ids == rid
                name = names[r] if names else f"{path.stem}/{rid}"
                out.append(KeynodeSequence(name, pos[sel], desc[sel], None if ts is None else ts[sel], str(rid)))
    return out


def save_npz(path: str | Path, sequences: Sequence[KeynodeSequence]) -> None:
    """Write ``sequences`` as one multi-run npz (readable by ``load_npz``)."""
    check_descriptor_dims(sequences)
    arrays = {
        "positions": np.concatenate([s.positions for s in sequences]),
        "descriptors": np.concatenate([s.descriptors for s in sequences]),
        "run_ids": np.concatenate([np.full(len(s), i) for i, s in enumerate(sequences)]),
        "names": np.array([s.name for s in sequences]),
    }
    if all(s.timestamps is not None for s in sequences):
        arrays["timestamps"] = np.concatenate([s.timestamps for s in sequences])
    np.savez(path, **arrays)


def load_reference_pickle(path: str | Path) -> list[KeynodeSequence]:
    """Load the reference code's pickle: a list per run of [descriptors (n x E), positions (n x 2|3)].

    Pickle runs arbitrary code on load: only open files you trust.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"keynode file not found: {path}")
    with path.open("rb") as f:
        runs = pickle.load(f)
    if not isinstance(runs, (list, tuple)) or not runs:
        raise ValueError(f"{path}: expected a non-empty list of runs, got {type(runs).__name__}")
    out = []
    for i, run in enumerate(runs):
        if not isinstance(run, (list, tuple)) or len(run) != 2:
            raise ValueError(f"{path}: run {i} must be [descriptors, positions]")
        out.append(KeynodeSequence(f"{path.stem}/{i}", np.asarray(run[1]), np.asarray(run[0]), run_id=str(i)))
    return out


def make_synthetic_runs(
    num_runs: int = 2,
    length_m: float = 1500.0,
    spacing_m: float = 10.0,
    descriptor_dim: int = 32,
    noise: float = 1.5,
    lateral_jitter_m: float = 2.0,
    seed: int = 0,
) -> list[KeynodeSequence]:
    """Toy runs over one smooth random path, for tests and demos.

    Each keynode's descriptor is a smooth function of its position (random Fourier features of xy,
    correlation length about 30 m) plus Gaussian noise of relative size ``noise``; every run re-samples the
    path with a random start offset and lateral jitter. Base retrieval is then ambiguous and neighbours'
    context helps, which is what P-GAT is for.
    """
    rng = np.random.default_rng(seed)
    s = np.arange(0.0, length_m, 1.0)
    heading = np.cumsum(rng.normal(0.0, 0.05, len(s)))  # rad, a smooth random walk of the heading
    path = np.stack([np.cumsum(np.cos(heading)), np.cumsum(np.sin(heading))], 1)  # (L,2) 1 m steps
    freqs = rng.normal(0.0, 1.0 / 30.0, (descriptor_dim, 2))
    phases = rng.uniform(0.0, 2 * np.pi, descriptor_dim)
    runs = []
    for r in range(num_runs):
        arc = np.arange(rng.uniform(0.0, spacing_m), length_m - 1.0, spacing_m)
        xy = np.stack([np.interp(arc, s, path[:, k]) for k in range(2)], 1)
        xy = xy + rng.normal(0.0, lateral_jitter_m / 2, xy.shape)
        clean = np.cos(xy @ freqs.T + phases)  # (n,E)
        clean /= np.linalg.norm(clean, axis=1, keepdims=True)
        desc = clean + noise * rng.normal(0.0, 1.0 / np.sqrt(descriptor_dim), clean.shape)
        pos = np.concatenate([xy, rng.normal(0.0, 0.1, (len(xy), 1))], 1)
        runs.append(KeynodeSequence(f"toy{r}", pos, desc, timestamps=arc / 10.0, run_id=str(r)))
    return runs


def load_keynode_files(paths: Sequence[Path]) -> list[KeynodeSequence]:
    """npz files (``keynode_data`` layout) and reference-code pickles (.pkl / .pickle) -> sequences."""
    out: list[KeynodeSequence] = []
    for path in map(Path, paths):
        if path.suffix in (".pkl", ".pickle"):
            out += load_reference_pickle(path)
        elif path.suffix == ".npz":
            out += load_npz(path)
        else:
            raise ValueError(f"{path}: unknown keynode file type '{path.suffix}' (expected .npz, .pkl or .pickle)")
    return out
