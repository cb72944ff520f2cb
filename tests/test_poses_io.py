import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pgat_slam.io.poses import (
    align_reference,
    atomic_write,
    read_poses,
    save_npz_atomic,
    write_json_atomic,
    write_kitti,
    write_tum,
)


def random_poses(n: int = 20, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 100, (n, 3))
    return poses


def test_kitti_round_trip(tmp_path):
    poses = random_poses()
    write_kitti(tmp_path / "seq_poses_kitti.txt", poses)
    back, times = read_poses(tmp_path / "seq_poses_kitti.txt")
    assert times is None
    np.testing.assert_allclose(back, poses, atol=1e-9)
    assert len((tmp_path / "seq_poses_kitti.txt").read_text().splitlines()[0].split()) == 12


def test_tum_round_trip(tmp_path):
    poses = random_poses()
    t = 1.7e9 + np.arange(20) * 0.1
    write_tum(tmp_path / "seq_poses_tum.txt", poses, t)
    back, times = read_poses(tmp_path / "seq_poses_tum.txt")
    np.testing.assert_allclose(back, poses, atol=1e-9)
    np.testing.assert_allclose(times, t, atol=1e-6)
    _, kitti_times = read_poses(tmp_path / "seq_poses_tum.txt", fmt="tum")
    assert kitti_times is not None


def test_reader_skips_comments_and_accepts_commas(tmp_path):
    f = tmp_path / "p.txt"
    f.write_text("# timestamp tx ty tz qx qy qz qw\n\n0.0, 1, 2, 3, 0, 0, 0, 1\n")
    poses, times = read_poses(f)
    np.testing.assert_allclose(poses[0, :3, 3], [1, 2, 3])
    assert times.tolist() == [0.0]


KITTI_ROW = "1 0 0 0 0 1 0 0 0 0 1 0"


@pytest.mark.parametrize(
    "text, fmt, message",
    [
        ("", "auto", "empty"),
        ("# only a comment\n", "auto", "empty"),
        (f"{KITTI_ROW}\n{KITTI_ROW}\n1 0 0 0 0 1 0 0 0 0 1\n", "auto", r":3: 11 columns, but line 1 has 12"),
        (f"{KITTI_ROW}\n1 0 0 0 0 1 0 x 0 0 1 0\n", "auto", r":2: non-numeric value 'x'"),
        (f"{KITTI_ROW}\n1 0 0 0 0 1 0 nan 0 0 1 0\n", "auto", r":2: non-finite"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", "auto", r":1: rotation is not orthonormal"),
        ("-1 0 0 0 0 1 0 0 0 0 1 0\n", "auto", r"not orthonormal .*det = -1"),
        ("0 1 2 3 0 0 0 2\n", "auto", "quaternion is not unit"),
        ("1 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", "auto", r":2: timestamp .* earlier"),
        ("1 2 3 4 5\n", "auto", r"5 columns, expected 12 \(KITTI"),
        (f"{KITTI_ROW}\n", "tum", "12 columns, expected 8"),
    ],
)
def test_malformed_files(tmp_path, text, fmt, message):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_poses(f, fmt=fmt)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        read_poses(tmp_path / "nope.txt")


def test_align_by_index():
    ref = random_poses(10)
    a = align_reference(ref, None, 10, None)
    assert a.method == "index" and a.index.tolist() == list(range(10)) and a.matched.all()
    with pytest.raises(ValueError, match="ground truth has 10 poses but the sequence has 12 scans"):
        align_reference(ref, None, 12, None)
    with pytest.raises(ValueError, match="ground truth has 10 poses but the sequence has 12 scans"):
        align_reference(ref, np.arange(10.0), 12, np.arange(12.0), by="index")


def test_align_by_timestamp(caplog):
    ref = random_poses(10)
    ref_t = np.arange(10) * 0.1 + 100.0  # 100.0 .. 100.9
    scan_t = np.array([99.5, 100.01, 100.26, 100.49, 100.9, 101.5])
    a = align_reference(ref, ref_t, len(scan_t), scan_t, max_dt=0.02)
    assert a.method == "timestamp"
    assert a.index.tolist() == [-1, 0, -1, 5, 9, -1]
    assert a.matched.tolist() == [False, True, False, True, True, False]
    assert "3 of 6 scans have no reference pose" in caplog.text
    with pytest.raises(ValueError, match="no scan has a reference pose within"):
        align_reference(ref, ref_t, 3, np.array([0.0, 0.1, 0.2]))
    with pytest.raises(ValueError, match="needs timestamps"):
        align_reference(ref, None, 10, None, by="timestamp")


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_write(target) as f:
            f.write("partial")
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []  # no target, no temp file

    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as f:
            f.write("new")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]

    with atomic_write(target) as f:
        f.write("new")
    assert target.read_text() == "new" and list(tmp_path.iterdir()) == [target]


def test_json_and_npz_helpers(tmp_path):
    write_json_atomic(
        tmp_path / "sub" / "m.json", {"a": np.float32(1.5), "b": float("nan"), "c": np.arange(3)}
    )
    assert json.loads((tmp_path / "sub" / "m.json").read_text()) == {"a": 1.5, "b": None, "c": [0, 1, 2]}
    save_npz_atomic(tmp_path / "x.npz", poses=np.eye(4)[None])
    with np.load(tmp_path / "x.npz") as z:
        np.testing.assert_array_equal(z["poses"], np.eye(4)[None])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub", "x.npz"]
