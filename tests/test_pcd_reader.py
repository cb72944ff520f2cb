"""Binary PCD scans are read from their bytes (``datasets.read_pcd``) with the result kiss-icp's Open3D reader
gives; other layouts go to that reader."""

from __future__ import annotations

import numpy as np
import pytest

from pgat_slam.io.datasets import PCDReader, open_sequence, read_pcd


def _write_pcd(path, fields: list[tuple[str, str, int, int]], rows: np.ndarray, data: str = "binary") -> None:
    """fields: (name, type F/U/I, size, count); rows: a structured array with those fields in order."""
    header = ["# .PCD v0.7", "VERSION 0.7", "FIELDS " + " ".join(f[0] for f in fields),
              "SIZE " + " ".join(str(f[2]) for f in fields), "TYPE " + " ".join(f[1] for f in fields),
              "COUNT " + " ".join(str(f[3]) for f in fields), f"WIDTH {len(rows)}", "HEIGHT 1",
              "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(rows)}", f"DATA {data}"]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        if data == "binary":
            f.write(rows.tobytes())
        else:
            for r in rows:
                f.write((" ".join(repr(float(v)) if np.ndim(v) == 0 else " ".join(map(repr, map(float, v))) for v in r)
                         + "\n").encode())


def _rows(n: int, rng, time_type: str = "f4") -> np.ndarray:
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                      ("rgb", "<f4", (3,)), ("t", "<" + time_type)])
    rows = np.zeros(n, dtype)
    for c in "xyz":
        rows[c] = rng.normal(0, 20, n)
    rows["intensity"], rows["ring"] = rng.random(n), rng.integers(0, 64, n)
    rows["t"] = np.arange(n) * (1 if time_type.startswith("u") else 1e-5)
    rows["x"][3] = np.nan  # organised clouds keep NaN points: they are read as they are
    return rows


FIELDS = lambda t: [("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1), ("intensity", "F", 4, 1),  # noqa: E731
                    ("ring", "U", 2, 1), ("rgb", "F", 4, 3), ("t", t[0].upper(), int(t[1]), 1)]


@pytest.mark.parametrize("time_type", ["f4", "u4", "f8"])
def test_binary_pcd_reads_as_open3d_does(tmp_path, time_type):
    o3d = pytest.importorskip("open3d")
    rows = _rows(500, np.random.default_rng(0), time_type)
    path = tmp_path / "scan.pcd"
    _write_pcd(path, FIELDS(time_type), rows)
    points, stamps = read_pcd(str(path))
    cloud = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(points, cloud.point.positions.numpy().astype(np.float64))
    np.testing.assert_array_equal(stamps, cloud.point["t"].numpy().ravel().astype(np.float64))
    assert points.dtype == np.float64 and stamps.dtype == np.float64 and np.isnan(points[3, 0])


def test_other_layouts_go_to_the_fallback_reader(tmp_path):
    rows = _rows(50, np.random.default_rng(1))
    path = tmp_path / "scan.pcd"
    _write_pcd(path, FIELDS("f4"), rows, data="ascii")
    assert read_pcd(str(path)) is None
    called = []
    reader = PCDReader(lambda f: called.append(f) or (np.zeros((1, 3)), np.array([])))
    reader(str(path))
    assert called == [str(path)]


def test_a_folder_of_binary_pcd_scans_reads_the_same_through_the_sequence(tmp_path):
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(2)
    for i in range(3):
        _write_pcd(tmp_path / f"{i:06d}.pcd", FIELDS("f4"), _rows(300, rng))
    seq = open_sequence(tmp_path)
    for i in range(3):
        points, stamps = seq[i]
        cloud = o3d.t.io.read_point_cloud(str(tmp_path / f"{i:06d}.pcd"))
        np.testing.assert_array_equal(points, cloud.point.positions.numpy().astype(np.float64))
        assert len(stamps) == 300
