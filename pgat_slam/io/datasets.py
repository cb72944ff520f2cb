"""Readers: every format kiss-icp's dataloaders read, the project's synthetic layout, and a reference pose file.

``open_sequence(path)`` returns a duck-typed sequence (``len``, ``seq[i] -> (points, timestamps)``) with
``name``, ``times`` (seconds per scan or None) and ``gt_poses`` ((N, 4, 4) T_world_sensor or None).
Scans are read by kiss-icp's own loaders (``kiss_icp.datasets.dataset_factory``); the synthetic layout
written by ``pgat-slam simulate`` (a ``pgat_sim.json`` marker, ``velodyne/*.bin``, ``poses.txt``,
``times.txt``) is recognised and its ground truth attached automatically, and so is a KITTI-layout folder
(``velodyne/`` with ``poses.txt`` / ``times.txt`` beside or above it). A folder of scans in several formats
is read with one kiss-icp reader per format (or refused when one scan exists in two formats).

Input that is still usable although something was off is noted in the sequence's ``load_events``
(``pgat_slam.types.ScanEvent``, like the pipeline's events): .bin scans that are float64 (read
as such), dangling symlinks among the scan files (skipped). Input that would give wrong results is refused with
a one-line SequenceError naming the file: .bin scans that are neither float32 nor float64 x y z intensity, a
``times.txt`` that does not give one time per scan.
"""

from __future__ import annotations

import contextlib
import gc
import io
import math
import os
import sys
from pathlib import Path

import numpy as np
from kiss_icp.datasets import available_dataloaders, dataset_factory, supported_file_extensions
from kiss_icp.datasets.generic import GenericDataset

from pgat_slam.io.poses import align_reference, read_poses
from pgat_slam.types import ScanEvent

SIM_MARKER = "pgat_sim.json"


class SequenceError(ValueError):
    """A sequence that cannot be read; the message names what is wrong."""


class ScanReadError(ValueError):
    """One scan file that cannot be read; the message starts with the file's name."""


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
        self.reference: dict | None = None  # {"file": where the reference poses came from, "align": method}
        # where ``times`` came from: {"source": "file" (with "file"), "file names", "point field", or "none"}
        self.times_source: dict = {"source": "none" if times is None else "given"}
        # Notes about input that was off but usable (ScanEvent); the reader's own list, so it may grow while scans
        # are read (a float64 scan found in the middle of a sequence).
        self.load_events: list[ScanEvent] = getattr(dataset, "load_events", None)
        if self.load_events is None:
            self.load_events = []

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            frame = self.dataset[i]
        except ScanReadError:  # already one line naming the file
            raise
        except Exception as e:  # noqa: BLE001  (readers raise anything on a broken file: name the file)
            files = getattr(self.dataset, "scan_files", None)
            where = Path(files[i]).name if files is not None and i < len(files) else f"scan {i}"
            text = str(e).splitlines()[0] if str(e) else ""
            raise ScanReadError(f"{where}: {type(e).__name__}" + (f": {text}" if text else "")) from None
        points, stamps = frame if isinstance(frame, tuple) else (frame, np.array([]))
        return np.asarray(points, dtype=np.float64)[:, :3], np.asarray(stamps, dtype=np.float64).ravel()


TIMES_FIX = "fix it or remove it to run without times"


def _find_times(scan_dir: Path, n: int, skipped: list[int] | tuple = ()) -> tuple[np.ndarray | None, Path | None]:
    """The times (s) of the nearest ``times.txt`` in the scan folder, beside it or one above, and that file;
    (None, None) without one.

    It must hold one time per scan: a wrong row count or a line that is not a number raises SequenceError (a
    times.txt passed over would leave the outputs with times 0, 1, 2 s). A file with a row for every scan file,
    the ``skipped`` ones (dangling symlinks: positions in the natural order of all scan files) included, loses
    the rows of those.
    """
    for candidate in (scan_dir / "times.txt", scan_dir.parent / "times.txt", scan_dir.parent.parent / "times.txt"):
        if candidate.is_file():
            times = _read_times(candidate)
            if skipped and len(times) == n + len(skipped):
                times = np.delete(times, list(skipped))
            if len(times) != n:
                raise SequenceError(f"{candidate}: {len(times)} rows for {n} scans; {TIMES_FIX}")
            return times, candidate
    return None, None


# Stamps written as integers: their unit from their size (unix time in s is about 1.7e9 today).
_INTEGER_STAMP_UNITS = ((1e17, 1e-9, "ns"), (1e14, 1e-6, "us"), (1e11, 1e-3, "ms"), (1e8, 1.0, "s"))


def _as_seconds(values: np.ndarray, integer: bool) -> tuple[np.ndarray, str] | None:
    """Increasing stamps -> (seconds, unit); None when they are not stamps (frame numbers, not increasing)."""
    if len(values) < 2 or not np.all(np.isfinite(values)) or not np.all(np.diff(values) > 0):
        return None
    if not integer:
        return values, "s"
    for floor, scale, unit in _INTEGER_STAMP_UNITS:
        if values.min() >= floor:
            return values * scale, unit
    return None  # 000000, 000001, ...: frame numbers


def times_from_names(files: list[str]) -> tuple[np.ndarray, str] | None:
    """Scan times from numeric file names (``1577836980.099.pcd`` in s, ``1577836980099104000.bin`` in ns, ...),
    with their unit; None when the names are not all increasing stamps (``000000.bin`` are frame numbers)."""
    stems = [Path(f).name.rsplit(".", 1)[0] for f in files]
    try:
        values = np.asarray([float(s) for s in stems], dtype=np.float64)
    except ValueError:
        return None
    return _as_seconds(values, integer=not any("." in s or "e" in s.lower() for s in stems))


PCD_TIME_FIELDS = ("timestamp", "time", "t", "stamps", "timestamps")  # per-point time fields, by name
KISS_TIME_FIELDS = ("t", "timestamp", "timestamps", "time", "stamps")  # kiss-icp's per-point time fields, its order


def _pcd_header(f) -> dict[str, list[str]] | None:
    """The header of an open PCD file (keyword -> values, up to and with DATA), the file positioned at the first
    point; None when there is no DATA line."""
    header: dict[str, list[str]] = {}
    while True:
        line = f.readline()
        if not line:
            return None
        words = line.decode("ascii", "replace").split()
        if words and not words[0].startswith("#"):
            header[words[0].upper()] = words[1:]
        if words and words[0].upper() == "DATA":
            return header


def _pcd_binary_dtype(header: dict[str, list[str]]) -> np.dtype | None:
    """The record type of an uncompressed binary PCD (one field per FIELDS entry), None for any other layout."""
    fields, sizes, types = header.get("FIELDS", []), header.get("SIZE", []), header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(fields))
    if header["DATA"][:1] != ["binary"] or not (len(fields) == len(sizes) == len(types) == len(counts)):
        return None
    try:
        parts = [(f"_{i}_{name}", "<" + {"F": "f", "U": "u", "I": "i"}[kind] + size, (int(count),) if int(count) > 1 else ())
                 for i, (name, size, kind, count) in enumerate(zip(fields, sizes, types, counts))]
        return np.dtype(parts)
    except (KeyError, TypeError, ValueError):
        return None


def read_pcd(path: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(points (N, 3) float64, per-point times (N,) float64 or empty) of an uncompressed binary PCD file, read
    straight from its bytes: what kiss-icp's Open3D reader returns for it, the time field found by the same names
    in the same order; None for another layout (ascii, binary_compressed), which that reader handles."""
    with open(path, "rb") as f:
        header = _pcd_header(f)
        dtype = None if header is None else _pcd_binary_dtype(header)
        fields = [] if header is None else header.get("FIELDS", [])
        if dtype is None or not {"x", "y", "z"} <= set(fields):
            return None
        n = int(header.get("POINTS", [0])[0]) if "POINTS" in header else \
            int(header.get("WIDTH", [0])[0]) * int(header.get("HEIGHT", [1])[0])
        data = np.frombuffer(f.read(n * dtype.itemsize), dtype=dtype, count=n)
    name = {field: dtype.names[i] for i, field in enumerate(fields)}
    if any(dtype[name[c]].shape for c in "xyz"):
        return None
    points = np.stack([data[name[c]] for c in "xyz"], axis=1).astype(np.float64)
    stamp = next((k for k in KISS_TIME_FIELDS if k in name), None)
    stamps = np.array([]) if stamp is None else data[name[stamp]].ravel().astype(np.float64)
    return points, stamps


class PCDReader:
    """Binary PCD scans read by :func:`read_pcd`, any other PCD layout by kiss-icp's own reader (``fallback``)."""

    def __init__(self, fallback) -> None:
        self.fallback = fallback

    def __call__(self, file: str) -> tuple[np.ndarray, np.ndarray]:
        read = read_pcd(file)
        return read if read is not None else self.fallback(file)


def _pcd_first_point_time(path: str) -> tuple[float, str, bool] | None:
    """(value, field, integer) of the first point's time field of a PCD file (ascii or binary), None without one."""
    with open(path, "rb") as f:
        header = _pcd_header(f)
        if header is None:
            return None
        fields = header.get("FIELDS", [])
        name = next((n for n in PCD_TIME_FIELDS if n in fields), None)
        if name is None:
            return None
        k = fields.index(name)
        sizes = [int(v) for v in header.get("SIZE", [])]
        types = header.get("TYPE", [])
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        kind = header["DATA"][0].lower()
        if kind == "ascii":
            first = f.readline().split()
            column = sum(counts[:k])
            return float(first[column]), name, types[k] != "F"
        if kind != "binary" or len(sizes) != len(fields) or len(types) != len(fields):
            return None  # binary_compressed: not read here
        offset = sum(s * c for s, c in zip(sizes[:k], counts[:k]))
        record = f.read(sum(s * c for s, c in zip(sizes, counts)))
        code = {"F": "f", "U": "u", "I": "i"}[types[k]] + str(sizes[k])
        return float(np.frombuffer(record, dtype="<" + code, count=1, offset=offset)[0]), name, types[k] != "F"


def times_from_point_field(files: list[str]) -> tuple[np.ndarray, str] | None:
    """Scan times from an absolute per-point time field of PCD scans (the first point of each), with the field's
    name; None when there is none, or its values restart every scan (times relative to the scan's start)."""
    if not files or not all(f.lower().endswith(".pcd") for f in files):
        return None
    found = []
    for f in files:
        try:
            first = _pcd_first_point_time(f)
        except (OSError, ValueError, KeyError, IndexError):
            return None
        if first is None:
            return None
        found.append(first)
    values = np.asarray([v for v, _, _ in found], dtype=np.float64)
    integer = found[0][2]
    if not integer and values.min() < _INTEGER_STAMP_UNITS[-1][0]:
        return None  # seconds since the scan's start (or since the recording's): not absolute times
    seconds = _as_seconds(values, integer)
    return None if seconds is None else (seconds[0], found[0][1])


def scan_times(scan_dir: Path | None, dataset, skipped: list[int] | tuple = ()) -> tuple[np.ndarray | None, dict]:
    """The scans' times (s) and where they came from, in this order: a ``times.txt`` (see ``_find_times``),
    numeric stamps in the file names, an absolute per-point time field of PCD scans; else none, and the
    odometry reasons per frame. The source is ``{"source": "file" | "file names" | "point field" | "none", ...}``."""
    n = len(dataset)
    if scan_dir is not None:
        times, file = _find_times(scan_dir, n, skipped)
        if times is not None:
            return times, {"source": "file", "file": str(file)}
    files = [str(f) for f in getattr(dataset, "scan_files", [])]
    if len(files) == n and n >= 2:
        named = times_from_names(files)
        if named is not None:
            return named[0], {"source": "file names", "unit": named[1]}
        field = times_from_point_field(files)
        if field is not None:
            return field[0], {"source": "point field", "field": field[1]}
    return None, {"source": "none"}


def _read_times(path: Path) -> np.ndarray:
    """One time (s) per line; blank lines and ``#`` comments are skipped (as np.loadtxt does)."""
    times = []
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            t = float(text)
        except ValueError:
            t = math.nan
        if not math.isfinite(t):
            shown = text if len(text) <= 40 else text[:37] + "..."
            raise SequenceError(f"{path}: line {number} is not a time in seconds ({shown!r}); {TIMES_FIX}")
        times.append(t)
    return np.asarray(times, dtype=np.float64)


GENERIC_SCAN_FOLDERS = {"scans", "velodyne", "velodyne_points", "data", "pointclouds", "points", "lidar", "clouds"}


def sequence_name(path: Path) -> str:
    """The name outputs are called by: the folder (or file stem), or its parent's name when the folder has a
    generic name (``Scans``, ``velodyne``, ``velodyne_points/data``, ...)."""
    path = Path(os.path.abspath(path))
    name = path.stem if path.is_file() else path.name
    while path.name.lower() in GENERIC_SCAN_FOLDERS and path.parent != path:
        path = path.parent
        name = path.name
    return name or "sequence"


def _list_scans(path: Path) -> tuple[dict[str, list[str]], list[str]]:
    """The scan files of a folder by format, {extension: [file names]} (kiss-icp's extensions), and the names
    with those extensions that are dangling symlinks (naturally sorted)."""
    import natsort

    by_ext: dict[str, list[str]] = {}
    dangling = []
    exts = supported_file_extensions()
    for f in os.listdir(path):
        ext = f.rsplit(".", 1)[-1] if "." in f else ""
        if ext in exts:
            if (path / f).is_file():
                by_ext.setdefault(ext, []).append(f)
            elif (path / f).is_symlink() and not (path / f).exists():
                dangling.append(f)
    return by_ext, natsort.natsorted(dangling)


def _scan_files(path: Path) -> dict[str, list[str]]:
    """The scan files of a folder by format: {extension: [file names]} (kiss-icp's extensions)."""
    return _list_scans(path)[0]


READER_GUESSES = 20  # files of one format tried in turn until kiss-icp's generic loader finds a reader

# .bin scans: KITTI's velodyne layout, float32 x y z intensity (16 bytes a point). The same bytes read with the
# wrong layout (float64 read as float32) give coordinates with random exponents: far beyond any LiDAR range, or
# tiny non-zero values. Such a scan is recognised from a strided sample of its points (microseconds a scan).
BIN_POINT_BYTES = 16
MAX_COORDINATE_M = 1.0e5  # |x|, |y| or |z| beyond this (100 km) is no LiDAR point in metres
MIN_COORDINATE_M = 1.0e-20  # non-zero |x|, |y| or |z| below this is no LiDAR point either
MISREAD_SHARE = 0.01  # a scan with more than this share of such values was read with the wrong layout
CHECKED_POINTS = 1024  # points of a scan sampled for the check


def _misread(xyz: np.ndarray) -> bool:
    """True when (N, 3) coordinates are the bits of another layout: more than MISREAD_SHARE of the finite values
    of a strided sample beyond MAX_COORDINATE_M or tiny non-zero, or every x and z exactly 0 while y is not (the
    zero low words of integer-valued float64 read as float32). Non-finite values are left to the pipeline."""
    sample = xyz[:: max(1, len(xyz) // CHECKED_POINTS)]
    size = np.abs(sample)
    finite = np.isfinite(size)
    n = int(np.count_nonzero(finite))
    if n == 0:
        return False
    wild = finite & ((size > MAX_COORDINATE_M) | ((size < MIN_COORDINATE_M) & (size > 0)))
    if np.count_nonzero(wild) > MISREAD_SHARE * n:
        return True
    return not sample[:, 0].any() and not sample[:, 2].any() and bool(sample[:, 1].any())


def read_bin(file: str) -> tuple[np.ndarray, bool]:
    """(N, 3) float32 or float64 points of a .bin scan and whether it was float64 x y z intensity.

    Float32 x y z intensity (KITTI) is read as kiss-icp reads it; a file whose float32 reading is implausible
    but whose float64 reading is plausible is read as float64; anything else raises ScanReadError naming the file.
    """
    size = os.path.getsize(file)
    why = f"size {size} bytes is not a multiple of {BIN_POINT_BYTES}"
    if size % BIN_POINT_BYTES == 0:
        xyz = np.fromfile(file, dtype=np.float32).reshape((-1, 4))[:, :3]
        if not _misread(xyz):
            return xyz, False
        if size % (2 * BIN_POINT_BYTES) == 0:
            xyz = np.fromfile(file, dtype=np.float64).reshape((-1, 4))[:, :3]
            if np.isfinite(xyz).any() and not _misread(xyz):
                return xyz, True
        why = "values out of range"
    raise ScanReadError(f"{Path(file).name}: not float32 x y z intensity ({why})")


def _generic_reader(path: Path, ext: str, files: list[str]) -> GenericDataset:
    """kiss-icp's generic dataset over ``files`` (one format). kiss-icp guesses the reader from the first file
    and exits when that one is broken; here the guess is made from the first file of the format it can read."""
    dataset = GenericDataset.__new__(GenericDataset)  # its __init__ lists the folder and guesses from file 0
    dataset.sequence_id = path.name
    dataset.scans_dir = os.path.join(os.path.realpath(path), "")
    dataset.file_extension = ext
    for candidate in files[:READER_GUESSES]:
        dataset.scan_files = np.array([candidate], dtype=str)
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # kiss-icp prints its guesses
                dataset._read_point_cloud = dataset._get_point_cloud_reader()
            break
        except SystemExit:
            continue
    else:
        raise SequenceError(f"kiss-icp's generic loader cannot read any of the first {min(len(files), READER_GUESSES)} "
                            f".{ext} files in {path} (e.g. {Path(files[0]).name})")
    dataset.scan_files = np.array(files, dtype=str)
    if ext == "pcd":  # binary PCD from its bytes (Open3D's reader costs tens of ms a scan)
        dataset._read_point_cloud = PCDReader(dataset._read_point_cloud)
    return dataset


class FolderScans:
    """A folder of scans through kiss-icp's generic loader: one reader per format, all files in natural order
    (kiss-icp alone picks one reader from the first file and misreads or skips the files of other formats).
    .bin scans are read by ``read_bin`` (float32 x y z intensity, or float64 when that is what they hold).

    ``load_events`` notes what was off but usable: dangling symlinks skipped, float64 .bin scans (noted once, at
    the first one read). ``skipped`` are the positions of the dangling symlinks among all scan files."""

    def __init__(self, path: Path, by_ext: dict[str, list[str]], dangling: list[str] = ()):
        import natsort

        self.sequence_id = path.name
        self.load_events: list[ScanEvent] = []
        self._float64_noted = False
        self.readers = {ext: _generic_reader(path, ext, natsort.natsorted(str(path / n) for n in names))
                        for ext, names in by_ext.items() if ext != "bin"}
        self.scan_files = natsort.natsorted(str(path / n) for names in by_ext.values() for n in names)
        position = {name: k for k, name in enumerate(natsort.natsorted([*(Path(f).name for f in self.scan_files),
                                                                        *dangling]))}
        self.skipped = [position[name] for name in dangling]
        if dangling:
            n, first = len(dangling), dangling[0]
            self.load_events.append(ScanEvent(self.skipped[0], "dangling_symlinks", (
                f"{n} scan files are dangling symlinks and were skipped (first: {first})" if n > 1
                else f"1 scan file is a dangling symlink and was skipped ({first})")))
        if "bin" in by_ext:
            self._check_bin(path)

    def _check_bin(self, path: Path) -> None:
        """The first readable .bin scan (of the first READER_GUESSES), or SequenceError naming the first file:
        no .bin scan of the folder is float32 (or float64) x y z intensity."""
        errors = []
        for i in [i for i, f in enumerate(self.scan_files) if f.endswith(".bin")][:READER_GUESSES]:
            try:
                self[i]
                return
            except ScanReadError as e:
                errors.append(e)
        more = f" (and so are the next {len(errors) - 1} .bin files)" if len(errors) > 1 else ""
        raise SequenceError(f"{path / str(errors[0])}{more}")  # the message starts with the file's name

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, i: int):
        file = self.scan_files[i]
        ext = file.rsplit(".", 1)[-1]
        if ext != "bin":
            return self.readers[ext].read_point_cloud(file)
        points, is_float64 = read_bin(file)
        if is_float64 and not self._float64_noted:
            self._float64_noted = True
            self.load_events.append(ScanEvent(i, "scan_format", (
                f"scans are float64 x y z intensity, not KITTI's float32: read as such (first: {Path(file).name})")))
        return points.astype(np.float64), np.array([])


def _check_generic(path: Path) -> tuple[dict[str, list[str]], list[str]]:
    """The scan files of folder ``path`` by format and its dangling symlinks; SequenceError when no scan is
    there, or when one scan exists in two formats."""
    if not path.is_dir():
        raise SequenceError(f"sequence folder does not exist: {path}")
    by_ext, dangling = _list_scans(path)
    if not by_ext and dangling:
        raise SequenceError(f"all {len(dangling)} scan files in {path} are dangling symlinks (first: {dangling[0]} "
                            f"-> {os.readlink(path / dangling[0])})")
    if not by_ext:
        exts = " ".join("." + e for e in supported_file_extensions())
        raise SequenceError(f"no readable scans in {path} (looked for {exts})")
    if len(by_ext) > 1:
        stems: dict[str, list[str]] = {}
        for ext, names in by_ext.items():
            for n in names:
                stems.setdefault(n.rsplit(".", 1)[0], []).append(ext)
        twice = sorted(s for s, exts in stems.items() if len(exts) > 1)
        if twice:
            found = ", ".join(f"{len(v)} .{k}" for k, v in sorted(by_ext.items()))
            raise SequenceError(f"{path} mixes scan formats ({found}) and {len(twice)} scans exist in more than one "
                                f"(e.g. {twice[0]}); keep one format per folder")
    return by_ext, dangling


def _one_scan(path: Path) -> FolderScans:
    """A scan file given as the sequence: a sequence of that one scan (SequenceError for another kind of file)."""
    ext = path.suffix.lstrip(".")
    if ext not in supported_file_extensions():
        exts = " ".join("." + e for e in supported_file_extensions())
        raise SequenceError(f"{path} is a file, not a scan ({exts}) nor a recording (.bag .pcap .mcap); give a "
                            f"folder of scans, one scan file, or --dataloader")
    return FolderScans(path.parent, {ext: [path.name]})


_NEEDS = {"sequence": "--sequence (the sequence id, e.g. 00)", "topic": "--topic (the point-cloud topic)"}
_OPTIONAL_TOPIC = {"rosbag", "mcap"}  # these pick the only point-cloud topic themselves when none is given


def _loader_kwargs(dataloader: str, kwargs: dict) -> dict:
    """Check that the options a kiss-icp loader requires are given; rosbag/mcap may go without a topic."""
    import importlib
    import inspect

    from kiss_icp.datasets import dataloader_types

    try:
        cls = getattr(importlib.import_module(f"kiss_icp.datasets.{dataloader}"), dataloader_types()[dataloader])
        params = inspect.signature(cls.__init__).parameters
    except Exception:  # noqa: BLE001  (an optional dependency is missing: the loader's own error says which)
        return kwargs
    kwargs = dict(kwargs)
    for name in ("sequence", "topic"):
        if name in params and params[name].default is inspect.Parameter.empty and name not in kwargs:
            if name == "topic" and dataloader in _OPTIONAL_TOPIC:
                kwargs["topic"] = None
            else:
                raise SequenceError(f"--dataloader {dataloader} needs {_NEEDS[name]}")
    return kwargs


def _load_kiss_dataset(dataloader: str, path: Path, **kwargs):
    if dataloader not in available_dataloaders():
        raise SequenceError(f"unknown dataloader '{dataloader}'; available: {', '.join(available_dataloaders())}")
    if dataloader == "generic":
        return _one_scan(path) if path.is_file() else FolderScans(path, *_check_generic(path))
    kwargs = _loader_kwargs(dataloader, kwargs)
    printed = io.StringIO()
    error = None
    with _quiet_cleanup():
        try:  # kiss-icp's loaders print guesses and may call sys.exit on unreadable files
            with contextlib.redirect_stdout(printed):
                return dataset_factory(dataloader, path, **kwargs)
        except SystemExit:
            topics = [line.strip() for line in printed.getvalue().splitlines() if line.strip().startswith("--topic")]
            hint = f"; choose one: {', '.join(topics)}" if topics else ""
            error = SequenceError(f"kiss-icp's '{dataloader}' loader cannot read {path}{hint}")
        except Exception as e:  # noqa: BLE001  (third-party loaders raise anything on a file they cannot parse)
            text = str(e).splitlines()[0] if str(e) else ""
            error = SequenceError(f"kiss-icp's '{dataloader}' loader cannot read {path}: {type(e).__name__}"
                                  + (f": {text}" if text else ""))
    raise error


@contextlib.contextmanager
def _quiet_cleanup():
    """A loader that fails half-way through its __init__ may raise again in its __del__ (rosbag's does), which
    Python prints as a traceback; such errors are dropped here, once the failure has been turned into a line."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        yield
    finally:
        gc.collect()
        sys.unraisablehook = hook


def kitti_layout(path: Path) -> tuple[Path, Path | None] | None:
    """A KITTI-layout folder: scans in ``path/velodyne`` (none beside it) -> (scan folder, poses.txt or None).
    The reference is ``poses.txt`` (LiDAR poses) in ``path`` or above it. KITTI odometry's own
    ``poses/<seq>.txt`` holds camera poses and is not attached: ``--dataloader kitti`` converts those."""
    scans = path / "velodyne"
    if not path.is_dir() or not scans.is_dir() or _scan_files(path) or not _scan_files(scans):
        return None
    candidates = [path / "poses.txt", path.parent / "poses.txt"]
    return scans, next((c for c in candidates if c.is_file()), None)


def open_sequence(
    path: Path | str,
    dataloader: str = "auto",
    sequence: str | None = None,
    topic: str | None = None,
    gt: Path | str | None = None,
    gt_align: str = "auto",
) -> ScanSequence:
    """Open a sequence folder/file; ``gt`` is an optional KITTI 3x4 or TUM reference pose file.

    The sequence's ``reference`` records where its reference poses came from ({"file", "align"}, or None).
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"sequence path does not exist: {path}")

    layout = kitti_layout(path) if dataloader in ("auto", "generic") and not (path / SIM_MARKER).is_file() else None
    if (path / SIM_MARKER).is_file():  # the project's synthetic layout
        dataset = _load_kiss_dataset("generic", path / "velodyne")
        times, times_source = scan_times(path / "velodyne", dataset, dataset.skipped)
        sim_gt, _ = read_poses(path / "poses.txt")
        if len(sim_gt) != len(dataset):
            raise SequenceError(f"{path / 'poses.txt'} has {len(sim_gt)} poses but {path / 'velodyne'} has {len(dataset)} scans")
        seq = ScanSequence(dataset, path.name, times, sim_gt, path)
        seq.reference = {"file": str(path / "poses.txt"), "align": "index"}
    elif layout is not None:  # KITTI layout: velodyne/ with poses.txt and times.txt beside or above it
        scans, poses_file = layout
        dataset = _load_kiss_dataset("generic", scans)
        times, times_source = scan_times(scans, dataset, dataset.skipped)
        seq = ScanSequence(dataset, sequence_name(path), times, None, path)
        if poses_file is not None and gt is None:
            gt = poses_file
    else:
        loader = guess_dataloader(path) if dataloader == "auto" else dataloader
        kwargs = {k: v for k, v in (("sequence", sequence), ("topic", topic)) if v is not None}
        dataset = _load_kiss_dataset(loader, path, **kwargs)
        if len(dataset) == 0:
            raise SequenceError(f"no scans in {path}")
        times, times_source = scan_times(path if path.is_dir() else None, dataset, getattr(dataset, "skipped", ()))
        own_gt = getattr(dataset, "gt_poses", None)
        name = sequence_name(path) if loader == "generic" else str(getattr(dataset, "sequence_id", path.stem))
        seq = ScanSequence(dataset, name, times, None if own_gt is None else np.asarray(own_gt), path)
        if own_gt is not None:
            seq.reference = {"file": f"the '{loader}' loader's reference", "align": "index"}

    seq.times_source = times_source
    if gt is not None:
        ref_poses, ref_times = read_poses(Path(gt))
        alignment = align_reference(ref_poses, ref_times, len(seq), seq.times, by=gt_align,
                                    names={"reference": str(gt), "scans": str(path)})
        poses = np.full((len(seq), 4, 4), np.nan)
        valid = alignment.index >= 0
        poses[valid] = ref_poses[alignment.index[valid]]
        seq.gt_poses = poses
        seq.reference = {"file": str(gt), "align": alignment.method}
    return seq
