"""Randomised bad input over a small real scan folder: no traceback, no lost input file, documented exit codes.

Each seed copies a few KITTI raw scans (or, without ../shared/data, scans of the tiny simulated world) into
tmp_path and breaks some of them at random: truncations, NaN/inf, a wrong dtype, empty files, random bytes,
scans in another format (under new names or as duplicates of existing ones), stray files. Then `pgat-slam run`
must exit with a documented code, print errors as one line, write a complete output folder or nothing, and
leave every input byte as it was.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import SHARED_DATA
from pipelines.cli import EXIT_CODES, app
from pgat_slam.io.output_folder import MARKER

KITTI_RAW = SHARED_DATA / "real" / "kitti_raw_hdl64_short"
N_SCANS = 6


def _read(path: Path) -> np.ndarray:
    """(N, 3) float32 points of a .bin (x y z i) or .pcd scan."""
    if path.suffix == ".bin":
        return np.fromfile(path, np.float32).reshape(-1, 4)[:, :3]
    import open3d as o3d

    return o3d.t.io.read_point_cloud(str(path)).point.positions.numpy()


def _write(path: Path, points: np.ndarray) -> None:
    if path.suffix == ".bin":
        np.hstack([points, np.zeros((len(points), 1))]).astype(np.float32).tofile(path)
    else:
        import open3d as o3d

        o3d.t.io.write_point_cloud(str(path), o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32))))


def _source_scans(small_seq: Path) -> list[Path]:
    if KITTI_RAW.is_dir():
        return sorted(KITTI_RAW.glob("*.pcd"))[:N_SCANS]
    return sorted((small_seq / "velodyne").glob("*.bin"))[:N_SCANS]  # made on the fly by the simulator


def truncate(f: Path, rng) -> None:
    data = f.read_bytes()
    f.write_bytes(data[: int(rng.integers(1, max(2, len(data) - 1)))])


def nan_inf(f: Path, rng) -> None:
    points = _read(f).copy()
    rows = rng.choice(len(points), size=max(1, len(points) // 10), replace=False)
    points[rows, rng.integers(0, 3)] = rng.choice([np.nan, np.inf, -np.inf])
    _write(f, points)


def wrong_dtype(f: Path, rng) -> None:
    np.hstack([_read(f), np.zeros((len(_read(f)), 1))]).astype(np.float64).tofile(f.with_suffix(".bin"))
    if f.suffix != ".bin":
        f.unlink()


def empty(f: Path, rng) -> None:
    f.write_bytes(b"")


def random_bytes(f: Path, rng) -> None:
    f.write_bytes(rng.bytes(int(rng.integers(1, 5000))))


def other_format(f: Path, rng) -> None:
    """The scan in the other format, under a new name (the folder now mixes formats)."""
    other = ".bin" if f.suffix == ".pcd" else ".pcd"
    _write(f.with_name(f.stem + "_b" + other), _read(f))
    f.unlink()


def duplicate_format(f: Path, rng) -> None:
    """The same scan also in the other format (to be refused: which one is meant?)."""
    _write(f.with_suffix(".bin" if f.suffix == ".pcd" else ".pcd"), _read(f))


def stray_file(f: Path, rng) -> None:
    (f.parent / "notes.txt").write_text("not a scan")


BREAKERS = [truncate, nan_inf, wrong_dtype, empty, random_bytes, other_format, stray_file] * 3 + [duplicate_format]


def _hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("seed", range(6))
def test_random_bad_input(tmp_path, small_seq, fast_config, seed):
    rng = np.random.default_rng(seed)
    scans = tmp_path / "scans"
    scans.mkdir()
    for f in _source_scans(small_seq):
        shutil.copy(f, scans / f.name)
    files = sorted(scans.iterdir())
    broken = []
    for k in rng.choice(len(files), size=3, replace=False):
        breaker = BREAKERS[int(rng.integers(len(BREAKERS)))]
        if files[k].exists():
            breaker(files[k], rng)
            broken.append(f"{breaker.__name__}({files[k].name})")
    before = _hashes(scans)
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["run", str(scans), "-o", str(out), "-c", str(fast_config), "--no-progress"])

    assert result.exception is None or isinstance(result.exception, SystemExit), (broken, repr(result.exception))
    assert result.exit_code in EXIT_CODES and result.exit_code != 1, (broken, result.output)
    assert "Traceback" not in result.output
    assert _hashes(scans) == before, broken  # no input file lost or changed
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("scans", "out"))
    assert leftovers == [], (broken, leftovers)  # no staging folder left behind
    if result.exit_code == 0:
        metrics = json.loads((out / "metrics.json").read_text())
        assert (out / MARKER).is_file() and metrics["complete"] is True
        assert metrics["scans"] == len([f for f in before if f.endswith((".bin", ".pcd"))])  # every scan counted
    else:
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert result.exit_code == 2 and len(errors) == 1, (broken, result.output)
        assert not out.exists()
