"""Input files that used to give silent wrong results or unclear messages (issue 30).

Scans in the KITTI .bin layout that are really float64; a times.txt that does not fit the scans; dangling
symlinks among the scans; a bad P-GAT device in the config; one scan file given as the sequence; a folder,
a damaged file or a non-map given as --map; the list of encoders an unknown name is answered with. Every
case uses a handful of small scans written in tmp_path.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pgat_slam.config import Config, ConfigError, load_config
from pgat_slam.io.datasets import ScanReadError, SequenceError, open_sequence
from pipelines.cli import app

N_SCANS = 4
POINTS = 1500
STEP_M = 1.3  # m the sensor moves along x between scans


def _cloud(i: int) -> np.ndarray:
    """(POINTS, 4) x y z intensity of scan ``i``: one random box of points, seen from STEP_M * i along x."""
    xyz = np.random.default_rng(0).uniform([-30, -30, -2], [30, 30, 5], (POINTS, 3)) - [STEP_M * i, 0, 0]
    return np.hstack([xyz, np.random.default_rng(i).uniform(0, 1, (POINTS, 1))])


def _write_scans(folder: Path, n: int = N_SCANS, dtype=np.float32, names: str = "{:06d}.bin") -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for i in range(n):
        f = folder / names.format(i)
        _cloud(i).astype(dtype).tofile(f)
        files.append(f)
    return files


def _cli(*args) -> tuple[int, str]:
    result = CliRunner().invoke(app, [*map(str, args)])
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, " ".join(result.output.split())  # rich wraps long lines at the runner's width


# -- .bin scans: float32 x y z intensity, or float64 read as such, or refused ---------------------------------
def test_float32_bin_scans_read_exactly_as_before(tmp_path):
    files = _write_scans(tmp_path / "scans")
    seq = open_sequence(tmp_path / "scans")
    for i, f in enumerate(files):
        expected = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)  # kiss-icp's reading
        points, _ = seq[i]
        assert points.dtype == np.float64 and np.array_equal(points, expected)
    assert seq.load_events == []


def test_float64_bin_scans_are_read_as_float64_with_one_note(tmp_path):
    _write_scans(tmp_path / "scans", dtype=np.float64)
    seq = open_sequence(tmp_path / "scans")
    assert len(seq) == N_SCANS
    for i in range(N_SCANS):
        np.testing.assert_array_equal(seq[i][0], _cloud(i)[:, :3])
    # the travel the scans show is the true one (read as float32 they held garbage near the origin)
    shift = np.mean(seq[0][0][:, 0]) - np.mean(seq[N_SCANS - 1][0][:, 0])
    assert shift == pytest.approx(STEP_M * (N_SCANS - 1), abs=1e-9)
    notes = [e for e in seq.load_events if e.kind == "scan_format"]
    assert len(notes) == 1 and notes[0].scan == 0 and "float64" in notes[0].event, seq.load_events
    assert "\n" not in notes[0].event


def test_one_float64_scan_among_float32_ones_is_read_and_noted_where_it_is(tmp_path):
    files = _write_scans(tmp_path / "scans")
    _cloud(2).astype(np.float64).tofile(files[2])
    seq = open_sequence(tmp_path / "scans")
    assert seq.load_events == []
    np.testing.assert_array_equal(seq[2][0], _cloud(2)[:, :3])
    seq[2]  # read again (the pipeline may): still one note
    assert [(e.scan, e.kind) for e in seq.load_events] == [(2, "scan_format")]


def test_bin_scans_that_are_neither_float32_nor_float64_are_refused_naming_the_file(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    rng = np.random.default_rng(0)
    for i in range(N_SCANS):
        (scans / f"{i:06d}.bin").write_bytes(rng.bytes(32 * 200))  # random bits: absurd values either way
    with pytest.raises(SequenceError, match=r"000000\.bin: not float32 x y z intensity \(values out of range\)") as e:
        open_sequence(scans)
    assert "\n" not in str(e.value)
    code, output = _cli("run", scans, "-o", tmp_path / "out", "--no-progress")
    assert code == 2 and output.count("error:") == 1 and "000000.bin: not float32 x y z intensity" in output, output
    assert not (tmp_path / "out").exists()


def test_bin_scan_of_a_size_no_point_layout_fits_is_refused_with_its_size(tmp_path):
    files = _write_scans(tmp_path / "scans")
    files[1].write_bytes(files[1].read_bytes()[:-4])  # 1500 * 16 - 4 bytes
    seq = open_sequence(tmp_path / "scans")  # one unreadable scan: the pipeline skips it with an event
    with pytest.raises(ScanReadError) as e:
        seq[1]
    assert str(e.value) == f"000001.bin: not float32 x y z intensity (size {POINTS * 16 - 4} bytes is not a multiple of 16)"
    for f in files:
        f.write_bytes(f.read_bytes()[:-4])
    with pytest.raises(SequenceError, match="is not a multiple of 16"):
        open_sequence(tmp_path / "scans")


def test_empty_bin_scan_is_still_an_empty_scan(tmp_path):
    files = _write_scans(tmp_path / "scans")
    files[1].write_bytes(b"")
    points, _ = open_sequence(tmp_path / "scans")[1]
    assert points.shape == (0, 3)  # the pipeline skips it as a scan with too few points


# -- times.txt ---------------------------------------------------------------------------------------------
def _sequence_with_times(tmp_path: Path, text: str) -> Path:
    folder = tmp_path / "run1"
    _write_scans(folder / "scans")
    (folder / "times.txt").write_text(text)
    return folder / "scans"


def test_times_txt_with_fewer_rows_than_scans_is_refused(tmp_path):
    scans = _sequence_with_times(tmp_path, "0.0\n0.1\n0.2\n")
    with pytest.raises(SequenceError) as e:
        open_sequence(scans)
    assert str(e.value) == (f"{scans.parent / 'times.txt'}: 3 rows for {N_SCANS} scans; fix it or remove it to "
                            f"run without times")


def test_times_txt_with_more_rows_than_scans_is_refused(tmp_path):
    scans = _sequence_with_times(tmp_path, "".join(f"{0.1 * i:.1f}\n" for i in range(N_SCANS + 2)))
    with pytest.raises(SequenceError, match=f"times.txt: {N_SCANS + 2} rows for {N_SCANS} scans"):
        open_sequence(scans)


def test_times_txt_with_a_line_that_is_not_a_number_names_the_line(tmp_path):
    scans = _sequence_with_times(tmp_path, "0.0\n0.1\nabc\n0.3\n")
    with pytest.raises(SequenceError, match=r"times.txt: line 3 is not a time in seconds \('abc'\)"):
        open_sequence(scans)
    code, output = _cli("run", scans, "-o", tmp_path / "out", "--no-progress")
    assert code == 2 and output.count("error:") == 1 and "line 3" in output, output


def test_times_txt_that_fits_is_read_and_an_absent_one_is_no_times(tmp_path):
    scans = _sequence_with_times(tmp_path, "# seconds\n0.0\n0.1\n\n0.2\n0.3\n")  # comments and blank lines: fine
    np.testing.assert_array_equal(open_sequence(scans).times, [0.0, 0.1, 0.2, 0.3])
    (scans.parent / "times.txt").unlink()
    assert open_sequence(scans).times is None


def test_simulator_layout_times_txt_is_checked_too(tmp_path):
    from pgat_slam.io.datasets import SIM_MARKER

    seq = tmp_path / "sim"
    _write_scans(seq / "velodyne")
    (seq / SIM_MARKER).write_text("{}")
    (seq / "poses.txt").write_text("".join("1 0 0 0 0 1 0 0 0 0 1 0\n" for _ in range(N_SCANS)))
    (seq / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(SequenceError, match=f"times.txt: 2 rows for {N_SCANS} scans"):
        open_sequence(seq)


# -- dangling symlinks -------------------------------------------------------------------------------------
def test_dangling_symlinks_among_the_scans_are_skipped_with_a_note(tmp_path):
    scans = tmp_path / "scans"
    files = _write_scans(scans, n=6)
    for f in (files[3], files[5]):
        target = tmp_path / "elsewhere" / f.name
        target.parent.mkdir(exist_ok=True)
        os.replace(f, target)
        f.symlink_to(target)
        target.unlink()  # the link now points nowhere
    seq = open_sequence(scans)
    assert len(seq) == 4
    events = [e for e in seq.load_events if e.kind == "dangling_symlinks"]
    assert len(events) == 1, seq.load_events
    assert events[0].event == "2 scan files are dangling symlinks and were skipped (first: 000003.bin)"
    assert events[0].scan == 3  # where the first one would have been
    (tmp_path / "times.txt").write_text("".join(f"{i}.0\n" for i in range(6)))  # a row for every entry
    np.testing.assert_array_equal(open_sequence(scans).times, [0.0, 1.0, 2.0, 4.0])  # the dangling ones' rows dropped


def test_only_dangling_symlinks_is_refused(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(3):
        (scans / f"{i:06d}.bin").symlink_to(tmp_path / "gone" / f"{i:06d}.bin")
    with pytest.raises(SequenceError, match=r"all 3 scan files in .* are dangling symlinks \(first: 000000.bin ->"):
        open_sequence(scans)


# -- detector.pgat.device ----------------------------------------------------------------------------------
def test_pgat_device_is_checked_in_the_config(tmp_path):
    (tmp_path / "c.yaml").write_text("detector:\n  pgat:\n    device: banana\n")
    with pytest.raises(ConfigError) as e:
        load_config(tmp_path / "c.yaml")
    assert str(e.value) == "bad value for 'detector.pgat.device': 'banana' is not a device (cpu, cuda, cuda:N, mps)"
    for device in ("cpu", "cuda", "cuda:1", "mps"):
        assert Config.model_validate({"detector": {"pgat": {"device": device}}}).detector.pgat.device == device
    code, output = _cli("run", tmp_path / "nowhere", "-c", tmp_path / "c.yaml", "--no-progress")
    assert code == 2 and "detector.pgat.device" in output and "checkpoint" not in output, output


# -- one scan file as the sequence -------------------------------------------------------------------------
def test_one_scan_file_is_a_one_scan_sequence(tmp_path):
    files = _write_scans(tmp_path / "scans", n=2)
    seq = open_sequence(files[1])
    assert len(seq) == 1 and seq.name == "000001" and seq.times is None
    np.testing.assert_array_equal(seq[0][0], _cloud(1)[:, :3].astype(np.float32))
    code, output = _cli("run", files[1], "-o", tmp_path / "out", "--detector", "descriptor", "--no-progress")
    assert code == 0 and (tmp_path / "out" / "000001_odometry_poses_kitti.txt").is_file(), output


def test_a_file_no_loader_reads_says_so(tmp_path):
    (tmp_path / "notes.txt").write_text("not a scan")
    with pytest.raises(SequenceError, match=r"notes.txt is a file, not a scan \(.bin .pcd"):
        open_sequence(tmp_path / "notes.txt")


# -- --map: a folder, a damaged file, not a map -----------------------------------------------------------
def _map_config() -> Config:
    cfg = Config()
    cfg.detector.name = "descriptor"  # no P-GAT checkpoint to compare
    return cfg


@pytest.fixture
def map_file(tmp_path) -> Path:
    """A map of 5 keynodes (random clouds along x)."""
    from pgat_slam.loop_closer import LoopCloser
    from pgat_slam.multisession.map_file import save_closer_map

    closer = LoopCloser(_map_config())
    for k in range(5):
        pose = np.eye(4)
        pose[0, 3] = 10.0 * k
        closer.add_keynode(k, pose, _cloud(k)[:, :3], float(k))
    save_closer_map(tmp_path / "map.npz", closer, checkpoint_sha256="")
    return tmp_path / "map.npz"


def _rewrite(path: Path, **changes) -> None:
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays.update(changes)
    np.savez(path, **arrays)


def test_map_that_is_a_folder_says_give_the_npz(tmp_path):
    from pgat_slam.multisession.map_file import load_map

    (tmp_path / "maps").mkdir()
    with pytest.raises(ValueError) as e:
        load_map(tmp_path / "maps", _map_config())
    assert str(e.value) == f"{tmp_path / 'maps'} is a folder; give the .npz file written by --save-map"


def test_map_whose_arrays_disagree_is_damaged(map_file):
    from pgat_slam.multisession.map_file import load_map

    load_map(map_file, _map_config())  # the file as written loads
    with np.load(map_file) as f:
        descriptors = f["descriptors"]
    _rewrite(map_file, descriptors=descriptors[:4])
    with pytest.raises(ValueError) as e:
        load_map(map_file, _map_config())
    text = str(e.value)
    assert text.startswith(f"{map_file}: map arrays disagree (") and "descriptors" in text and "5 keynodes" in text, text
    assert text.endswith("the file is damaged or not a pgat-slam map") and "\n" not in text
    code, output = _cli("run", map_file.parent / "nowhere", "--map", map_file, "--detector", "descriptor",
                        "--no-progress")
    assert code == 2 and "map arrays disagree" in output, output


@pytest.mark.parametrize("change", ["cloud_sizes", "closure_ids", "missing", "config"])
def test_map_with_other_damage_is_one_line(map_file, change):
    from pgat_slam.multisession.map_file import load_map

    with np.load(map_file) as f:
        arrays = {k: f[k] for k in f.files}
    if change == "cloud_sizes":  # more points claimed than the clouds hold
        _rewrite(map_file, cloud_sizes=arrays["cloud_sizes"] + 1)
    elif change == "closure_ids":  # a closure to a keynode the map does not hold
        _rewrite(map_file, closure_ids=np.array([[4, 99]]), closure_poses=np.eye(4)[None])
    elif change == "missing":
        del arrays["poses"]
        np.savez(map_file, **arrays)
    else:
        _rewrite(map_file, config_json=np.array("{\"odometry\": 3}"))
    with pytest.raises(ValueError) as e:
        load_map(map_file, _map_config())
    assert str(e.value).startswith(f"{map_file}: ") and "\n" not in str(e.value)
    assert "damaged or not a pgat-slam map" in str(e.value), str(e.value)


def test_truncated_or_foreign_npz_is_one_line(map_file, tmp_path):
    from pgat_slam.multisession.map_file import load_map

    data = map_file.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    (tmp_path / "text.npz").write_text("not a map")
    np.save(tmp_path / "array.npy", np.arange(3))
    np.savez(tmp_path / "other.npz", x=np.arange(3))
    broken = tmp_path / "badmember.npz"  # the map with one member that is not an array
    with zipfile.ZipFile(map_file) as src, zipfile.ZipFile(broken, "w") as z:
        for name in src.namelist():
            z.writestr(name, b"garbage" if name == "ids.npy" else src.read(name))
    no_zip = "not an .npz (no complete zip archive)"
    for path, says in ((tmp_path / "cut.npz", no_zip), (tmp_path / "text.npz", no_zip), (tmp_path / "array.npy", no_zip),
                       (broken, "ids is not an array"),
                       (tmp_path / "other.npz", "is not a pgat-slam map (format")):
        with pytest.raises(ValueError) as e:
            load_map(path, _map_config())
        text = str(e.value)
        assert text.startswith(str(path)) and says in text and "not a pgat-slam map" in text and "\n" not in text, text


# -- encoder names -----------------------------------------------------------------------------------------
def test_unknown_encoder_lists_every_builtin_encoder():
    from pgat_slam.place.descriptors import DescriptorConfig, make_encoder

    with pytest.raises(ValueError) as e:
        make_encoder(DescriptorConfig(encoder="nope"))
    for name in ("scancontext", "bev-polar", "bev-fourier", "bev-cnn", "bev-fourier-views"):
        assert name in str(e.value), str(e.value)


def test_encoder_list_is_complete_without_importing_torch():
    code = ("import sys; from pgat_slam.place.descriptors import available_encoders as a; print(','.join(a())); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[0].split(",") == ["bev-cnn", "bev-fourier", "bev-fourier-views", "bev-polar", "scancontext"]
    assert out[1] == "False"


def test_builtin_bev_encoder_names_are_those_the_module_registers():
    import pgat_slam.place.bev_encoders  # noqa: F401  (registers them)
    from pgat_slam.place.descriptors import _REGISTRY, BEV_ENCODERS

    assert {name for name in _REGISTRY if name.startswith("bev")} == set(BEV_ENCODERS)
