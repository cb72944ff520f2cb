"""Pose files (KITTI, TUM), reference alignment and atomic writes.

- KITTI: one pose per line, the top 3x4 of T_world_sensor row-major (12 numbers), as kiss-icp's
  ``<seq>_poses_kitti.txt``.
- TUM: ``t x y z qx qy qz qw`` per line (quaternion scalar-last), as kiss-icp's ``<seq>_poses_tum.txt``.

Every output goes through :func:`atomic_write`: an interrupted run leaves the previous file (or none),
never a truncated one.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)


class ReferenceConfig(BaseModel):
    """How a reference (ground-truth) trajectory is matched to the scans."""

    model_config = ConfigDict(extra="forbid")

    align_by: Literal["auto", "index", "prefix", "timestamp"] = Field(
        "auto",
        description="'index': pose k belongs to scan k (counts must match); 'prefix': pose k belongs to scan k, "
        "scans past the last pose have none; 'timestamp': nearest reference time within max_dt; 'auto': index "
        "when the counts match, else timestamp",
    )
    max_dt: float = Field(0.05, gt=0, description="seconds; largest scan-to-reference time gap accepted")


_REF = ReferenceConfig()
ROTATION_TOL = 1e-3  # max |R^T R - I| (Frobenius) accepted in a KITTI file; such rotations are re-projected
QUATERNION_TOL = 1e-3  # max |1 - |q|| accepted in a TUM file; such quaternions are normalised


# ----------------------------------------------------------------------------------------------------------
# Atomic writes


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path``, on error it is removed.

    For writers that want a file name rather than a file object. Parent folders are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the permissions open() would
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync_dir(path.parent)


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **open_kwargs: Any) -> Iterator[IO]:
    """Open a temporary file next to ``path`` for writing; fsync and rename it over ``path`` on success.

    On an exception the temporary file is removed and any existing ``path`` is left untouched.
    """
    if not any(c in mode for c in "wx"):
        raise ValueError(f"atomic_write needs a write mode ('w' or 'wb'), got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode.replace("x", "w"), **open_kwargs) as f:
        yield f
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (POSIX); a no-op where directories cannot be opened."""
    with suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_write(path, "w", encoding="utf-8") as f:
        f.write(text)


def _jsonable(obj: Any) -> Any:
    """numpy scalars/arrays -> Python; non-finite floats -> None (strict JSON has no NaN/Infinity)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    """Write ``obj`` as strict JSON (numpy values converted, NaN/inf written as null)."""
    write_text_atomic(path, json.dumps(_jsonable(obj), indent=indent, allow_nan=False) + "\n")


def save_npz_atomic(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """``np.savez_compressed`` to exactly ``path`` (no '.npz' appended), atomically."""
    with atomic_write(path, "wb") as f:
        np.savez_compressed(f, **arrays)


# ----------------------------------------------------------------------------------------------------------
# Writers


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError("poses contain NaN or inf")
    return poses


def write_kitti(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write (N, 4, 4) poses as KITTI lines (3x4 row-major)."""
    poses = _check_poses(poses)
    rows = poses[:, :3, :].reshape(-1, 12)
    write_text_atomic(path, "".join(" ".join(f"{v:.12g}" for v in row) + "\n" for row in rows))


def write_tum(path: str | os.PathLike, poses: np.ndarray, timestamps: np.ndarray | None = None) -> None:
    """Write (N, 4, 4) poses as TUM lines ``t x y z qx qy qz qw``; timestamps (N,) s, default: the index."""
    poses = _check_poses(poses)
    n = len(poses)
    t = np.arange(n, dtype=np.float64) if timestamps is None else np.asarray(timestamps, dtype=np.float64)
    if t.shape != (n,):
        raise ValueError(f"timestamps must have shape ({n},) to match the poses, got {t.shape}")
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # (N, 4) x y z w
    lines = [
        f"{ti:.9f} " + " ".join(f"{v:.12g}" for v in (*p[:3, 3], *qi)) + "\n"
        for ti, p, qi in zip(t, poses, q, strict=True)
    ]
    write_text_atomic(path, "".join(lines))


# ----------------------------------------------------------------------------------------------------------
# Reader

_COLUMNS = {12: "kitti", 8: "tum"}


def read_poses(
    path: str | os.PathLike, fmt: Literal["auto", "kitti", "tum"] = "auto"
) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a KITTI or TUM pose file -> (poses (N, 4, 4) T_world_sensor, timestamps (N,) or None for KITTI).

    ``fmt="auto"`` tells the format by the column count (12 -> KITTI, 8 -> TUM). Blank lines and lines
    starting with '#' are skipped; commas are accepted as separators. Raises ValueError naming the file,
    line and problem for anything malformed.
    """
    path = Path(path)
    if fmt not in ("auto", "kitti", "tum"):
        raise ValueError(f"unknown pose format {fmt!r}; use 'auto', 'kitti' or 'tum'")
    if not path.is_file():
        raise ValueError(f"pose file not found: {path}")
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            tokens = line.replace(",", " ").split()
            if not tokens or tokens[0].startswith("#"):
                continue
            if rows and len(tokens) != len(rows[0]):
                raise ValueError(
                    f"{path}:{lineno}: {len(tokens)} columns, but line {line_numbers[0]} has {len(rows[0])}"
                )
            try:
                values = [float(tok) for tok in tokens]
            except ValueError:
                bad = next(tok for tok in tokens if not _is_float(tok))
                raise ValueError(f"{path}:{lineno}: non-numeric value {bad!r}") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{path}:{lineno}: non-finite value (nan or inf)")
            rows.append(values)
            line_numbers.append(lineno)
    if not rows:
        raise ValueError(f"pose file is empty: {path}")

    ncols = len(rows[0])
    detected = _COLUMNS.get(ncols)
    if detected is None or (fmt != "auto" and detected != fmt):
        expected = {"auto": "12 (KITTI 3x4) or 8 (TUM t x y z qx qy qz qw)", "kitti": "12", "tum": "8"}[fmt]
        raise ValueError(f"{path}:{line_numbers[0]}: {ncols} columns, expected {expected}")
    data = np.asarray(rows)  # (N, 12) or (N, 8)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    if detected == "kitti":
        poses[:, :3, :] = data.reshape(-1, 3, 4)
        err = np.linalg.norm(np.swapaxes(poses[:, :3, :3], 1, 2) @ poses[:, :3, :3] - np.eye(3), axis=(1, 2))
        det = np.linalg.det(poses[:, :3, :3])
        bad = np.flatnonzero((err > ROTATION_TOL) | (det <= 0))
        if bad.size:
            k = bad[0]
            raise ValueError(
                f"{path}:{line_numbers[k]}: rotation is not orthonormal "
                f"(|R^T R - I| = {err[k]:.3g}, det = {det[k]:.3g})"
            )
        u, _, vt = np.linalg.svd(poses[:, :3, :3])
        poses[:, :3, :3] = u @ vt  # project the rounded matrices back onto SO(3)
        return poses, None

    t, xyz, quat = data[:, 0], data[:, 1:4], data[:, 4:8]
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_TOL)
    if bad.size:
        k = bad[0]
        raise ValueError(f"{path}:{line_numbers[k]}: quaternion is not unit length (|q| = {norm[k]:.6g})")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = back[0] + 1
        raise ValueError(f"{path}:{line_numbers[k]}: timestamp {t[k]} is earlier than the line before")
    poses[:, :3, :3] = Rotation.from_quat(quat / norm[:, None]).as_matrix()
    poses[:, :3, 3] = xyz
    return poses, t


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


# ----------------------------------------------------------------------------------------------------------
# Reference alignment


class ReferenceAlignment(NamedTuple):
    """Which reference pose belongs to each scan."""

    index: np.ndarray  # (n_scans,) int64 reference pose index per scan, -1 where none matched
    matched: np.ndarray  # (n_scans,) bool, index >= 0
    method: str  # "index" or "timestamp"


def align_reference(
    ref_poses: np.ndarray,
    ref_times: np.ndarray | None,
    n_scans: int,
    scan_times: np.ndarray | None,
    by: Literal["auto", "index", "prefix", "timestamp"] = _REF.align_by,
    max_dt: float = _REF.max_dt,
    names: dict[str, str] | None = None,
) -> ReferenceAlignment:
    """Match a reference trajectory to the scans of a sequence.

    ``by="index"`` pairs pose k with scan k and needs equal counts; ``by="prefix"`` pairs pose k with scan k
    for the first min(poses, scans) scans and leaves the rest without a reference; ``by="timestamp"`` takes,
    per scan, the reference pose nearest in time if it is within ``max_dt`` s; ``"auto"`` uses the index when
    the counts match and timestamps otherwise. Errors say which option would work. ``names``: {"reference":
    the file, "scans": the sequence} for the messages. Use as ``gt = ref_poses[a.index[a.matched]]``,
    ``est = est[a.matched]``.
    """
    n_ref = len(ref_poses)
    if by not in ("auto", "index", "prefix", "timestamp"):
        raise ValueError(f"unknown alignment {by!r}; use 'auto', 'index', 'prefix' or 'timestamp'")
    names = names or {}
    ref_name = names.get("reference", "the reference")
    lacking = []  # the sides without timestamps, for the messages
    if ref_times is None:
        lacking.append(f"the reference {ref_name} has no timestamps (a KITTI pose file has none; TUM has)")
    if scan_times is None:
        lacking.append("the scans have no times (no times.txt with one line per scan in, beside or above the scan "
                       "folder, and none from the loader)")
    have_times = not lacking
    if by == "auto":
        by = "index" if n_ref == n_scans or not have_times else "timestamp"
    if by == "prefix":
        k = min(n_ref, n_scans)
        index = np.full(n_scans, -1, dtype=np.int64)
        index[:k] = np.arange(k)
        return ReferenceAlignment(index, index >= 0, "prefix")
    if by == "index":
        if n_ref != n_scans:
            options = [f"--gt-align prefix pairs pose k with scan k for the first {min(n_ref, n_scans)} scans"]
            if have_times:
                options.append("--gt-align timestamp matches them by time")
            else:
                options.append("timestamp alignment is not possible: " + "; ".join(lacking))
            raise ValueError(f"ground truth has {n_ref} poses but the sequence has {n_scans} scans: "
                             + "; ".join(options))
        return ReferenceAlignment(np.arange(n_scans), np.ones(n_scans, dtype=bool), "index")

    if not have_times:
        raise ValueError("timestamp alignment needs timestamps on both sides, but " + " and ".join(lacking)
                         + "; --gt-align index or prefix pair pose k with scan k instead")
    rt = np.asarray(ref_times, dtype=np.float64)
    st = np.asarray(scan_times, dtype=np.float64)
    if rt.shape != (n_ref,):
        raise ValueError(f"reference timestamps have shape {rt.shape}, expected ({n_ref},)")
    if st.shape != (n_scans,):
        raise ValueError(f"scan timestamps have shape {st.shape}, expected ({n_scans},)")
    if n_ref == 0:
        raise ValueError("the reference trajectory is empty")
    if np.any(np.diff(rt) < 0):
        raise ValueError("reference timestamps are not sorted")
    hi = np.searchsorted(rt, st).clip(0, n_ref - 1)  # nearest is rt[hi] or rt[hi - 1]
    lo = (hi - 1).clip(0)
    nearest = np.where(np.abs(rt[lo] - st) <= np.abs(rt[hi] - st), lo, hi)
    matched = np.abs(rt[nearest] - st) <= max_dt
    if not matched.any():
        raise ValueError(
            f"no scan has a reference pose within {max_dt} s (scans span {st.min():.6g}..{st.max():.6g} s, "
            f"reference {rt.min():.6g}..{rt.max():.6g} s)"
        )
    n_missing = int((~matched).sum())
    if n_missing:
        first = np.flatnonzero(~matched)[:5].tolist()
        log.warning(
            "%d of %d scans have no reference pose within %g s (first: %s)", n_missing, n_scans, max_dt, first
        )
    return ReferenceAlignment(np.where(matched, nearest, -1), matched, "timestamp")
