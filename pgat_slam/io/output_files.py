"""One rule for every path a pgat-slam command writes: checked before any work, never onto an input.

A command lists its outputs (the ``--out`` folder, ``--save-map``, ``--rrd``, a checkpoint and its companions,
a report) and its inputs (the sequence, ``--gt``, ``--config``, ``--map``, a checkpoint it reads);
:func:`claim_outputs` then, before anything is computed:

- refuses an output that is an input, lies inside the input sequence, or (a folder) holds an input that
  ``--overwrite`` would delete;
- refuses two outputs of the same command on one path (a file inside the ``--out`` folder is fine: it is
  written into the folder's staging copy; one inside another run's output folder is not);
- refuses a path whose folder cannot be written (it probes with a temporary file);
- refuses an existing output unless ``--overwrite`` is given *and* pgat-slam wrote it (a marker file in a
  folder, a header or field it recognises in a file: :func:`written_by_pgat_slam`);
- locks every output, so a second command writing the same path at the same time refuses at once.

Files are written under a temporary name beside the target and renamed when complete
(:func:`pgat_slam.io.poses.atomic_path`); a run that did not finish publishes its files under
:func:`partial_file`'s name (``map.partial.npz``), never the real one. Folders follow
:mod:`pgat_slam.io.output_folder`.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from pgat_slam.io.output_folder import MARKER, OutputExistsError, OutputFolderError, _resolved, check_output

PNG_SOFTWARE = "pgat-slam"  # the PNG tEXt 'Software' value of every figure pgat-slam writes
YAML_HEADER = "# written by pgat-slam"  # first line of a configuration file pgat-slam writes
MAP_FORMAT_NAME = "pgat-slam-map/"  # pgat_slam.loop_closer.MAP_FORMAT without its version
CHECKPOINT_FORMAT_NAME = "pgat-slam-checkpoint/"  # pgat_slam.place.model.CHECKPOINT_FORMAT without its version
JSON_KEY = "written_by"  # {"written_by": "pgat-slam", ...} in every JSON report written outside an output folder


@dataclass(frozen=True)
class Output:
    """One path a command writes: ``option`` names it in messages (``--save-map``), ``folder`` marks an
    output folder (checked by :func:`pgat_slam.io.output_folder.check_output`), ``kind`` what a file holds."""

    path: Path
    option: str
    folder: bool = False
    kind: str | None = None  # what a file output holds (pgat_slam_kind): only a file of that kind is replaced


@dataclass(frozen=True)
class Input:
    """One path a command reads, named by its option (``--gt``, ``SEQUENCE``). ``resumable``: the file is
    read whole before anything is written and may be an output's partial name (``--resume model.partial.pt``
    into ``--out model.pt``): training continues it and renames it to the real name when complete."""

    path: Path
    option: str
    resumable: bool = False


def partial_file(path: Path | str) -> Path:
    """Where an incomplete file output lands: ``map.npz`` -> ``map.partial.npz`` (``name`` -> ``name.partial``)."""
    path = Path(path)
    if path.suffix:
        return path.with_name(f"{path.stem}.partial{path.suffix}")
    return path.with_name(path.name + ".partial")


# ---- recognising a file pgat-slam wrote ----------------------------------------------------------------------

def _npz_format(path: Path) -> str:
    """The ``format`` entry of an .npz ('' without one); reads that entry alone."""
    import numpy as np

    with np.load(path, allow_pickle=False) as f:
        return str(f["format"]) if "format" in f.files else ""


def _torch_archive_holds(path: Path, needle: bytes) -> bool:
    with zipfile.ZipFile(path) as z:
        pickles = [n for n in z.namelist() if n.endswith("data.pkl")]
        return any(needle in z.read(n) for n in pickles)


def _png_software(path: Path) -> str:
    """The value of a PNG's tEXt 'Software' chunk ('' without one)."""
    import struct

    with open(path, "rb") as f:
        if f.read(8) != b"\x89PNG\r\n\x1a\n":
            return ""
        while True:
            head = f.read(8)
            if len(head) < 8:
                return ""
            length, kind = struct.unpack(">I4s", head)
            if kind == b"IDAT":  # text chunks that matter come before the image data
                return ""
            data = f.read(length)
            f.read(4)  # CRC
            if kind == b"tEXt" and data.startswith(b"Software\x00"):
                return data.split(b"\x00", 1)[1].decode("latin-1")


def pgat_slam_kind(path: Path | str) -> str | None:
    """What pgat-slam file ``path`` is, read from its content (not its name): "map" (an .npz with the map
    format), "checkpoint" (a torch archive with the checkpoint format), "recording" (a Rerun recording of
    app id pgat-slam), "figure" (a PNG with pgat-slam's Software text), "report" (JSON with ``written_by``),
    "config" (YAML with pgat-slam's first line); None for anything else, unreadable included."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
        if head.startswith(b"PK"):
            if _npz_format(path).startswith(MAP_FORMAT_NAME):
                return "map"
            if _torch_archive_holds(path, CHECKPOINT_FORMAT_NAME.encode()):
                return "checkpoint"
            return None
        if head.startswith(b"RRF"):
            return "recording" if b"pgat-slam" in head else None
        if head.startswith(b"\x89PNG"):
            return "figure" if _png_software(path) == PNG_SOFTWARE else None
        if head.startswith(YAML_HEADER.encode()):
            return "config"
        if head.lstrip().startswith(b"{"):
            with open(path, encoding="utf-8") as f:
                data = json.load(f)
            return "report" if isinstance(data, dict) and data.get(JSON_KEY) == "pgat-slam" else None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, UnicodeDecodeError):
        return None
    return None


def written_by_pgat_slam(path: Path | str, kind: str | None = None) -> bool:
    """True when ``path`` is a file pgat-slam wrote (of ``kind`` when given): :func:`pgat_slam_kind`."""
    found = pgat_slam_kind(path)
    return found is not None and (kind is None or found == kind)


# ---- checks --------------------------------------------------------------------------------------------------

def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists():
        p = p.parent
    return p


def _check_writable(folder: Path, option: str, given: Path) -> None:
    """The folder that will hold ``given`` (or its nearest existing ancestor) takes a new file."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise OutputFolderError(f"{option} {given}: {base} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=base, prefix=".pgat-slam-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputFolderError(f"{option} {given}: cannot write into {base} ({e.strerror or e})") from None


def _inside(path: Path, folder: Path) -> bool:
    return folder in path.parents


def check_file_output(out: Output, overwrite: bool) -> None:
    """A file output: its folder writable; an existing file replaced only with ``overwrite`` when pgat-slam
    wrote it; its partial name not taken by a file of the user's."""
    path = _resolved(out.path)
    if path.is_dir():
        raise OutputFolderError(f"{out.option} {out.path} is a folder; give a file name such as "
                                f"{Path(out.path) / _default_name(out.option)}")
    _check_writable(path.parent, out.option, out.path)
    marked = next((f for f in path.parents if (f / MARKER).is_file()), None)
    if marked is not None:
        raise OutputFolderError(f"{out.option} {out.path} lies inside {marked}, the output folder of another "
                                f"pgat-slam run, which its next --overwrite would delete; choose a path outside it")
    if path.exists():
        if not overwrite:
            raise OutputExistsError(f"{out.option} {out.path} exists (pass --overwrite to replace it)")
        found = pgat_slam_kind(path)
        if found is None:
            raise OutputFolderError(f"{out.option} {out.path} was not written by pgat-slam, so it is not replaced; "
                                    f"move it away or choose another path")
        if out.kind is not None and found != out.kind:
            raise OutputFolderError(f"{out.option} {out.path} is a pgat-slam {found}, not a {out.kind}, so it is not "
                                    f"replaced; choose another path")
    partial = partial_file(path)
    if partial.exists() and not written_by_pgat_slam(partial, out.kind):
        raise OutputFolderError(f"{partial} exists and was not written by pgat-slam; an interrupted run would be "
                                f"published there: move it away")


def _default_name(option: str) -> str:
    return {"--save-map": "map.npz", "--rrd": "recording.rrd", "--json": "report.json"}.get(option, "output")


def check_paths(outputs: list[Output], inputs: list[Input], overwrite: bool) -> None:
    """Every rule of this module's docstring except the lock; raises OutputFolderError (a ValueError) naming
    the option and path at the first broken rule."""
    outputs = [o for o in outputs if o.path is not None]
    inputs = [i for i in inputs if i.path is not None]
    resolved = {id(o): _resolved(o.path) for o in outputs}
    folders = [o for o in outputs if o.folder]
    for o in outputs:
        p = resolved[id(o)]
        for i in inputs:
            q = _resolved(i.path)
            if p == q:
                raise OutputFolderError(f"{o.option} {o.path} is the {i.option} input; choose another path")
            if q.is_dir() and _inside(p, q):
                raise OutputFolderError(f"{o.option} {o.path} lies inside the {i.option} input {i.path}; choose a "
                                        f"path outside it")
            if o.folder and _inside(q, p) and p.exists():
                raise OutputFolderError(f"{o.option} {o.path} holds the {i.option} input {i.path}, which replacing the "
                                        f"folder would delete; choose another {o.option} or move {i.path} out of it")
            if not o.folder and partial_file(p) == q and not i.resumable:
                raise OutputFolderError(f"{o.option} {o.path}: its partial name is the {i.option} input {i.path}")
    for a_index, a in enumerate(outputs):
        for b in outputs[a_index + 1:]:
            pa, pb = resolved[id(a)], resolved[id(b)]
            if pa == pb:
                raise OutputFolderError(f"{a.option} and {b.option} are the same path {a.path}; give each its own")
            for f, other, pf, po in ((a, b, pa, pb), (b, a, pb, pa)):
                if f.folder and other.folder and (_inside(pf, po) or _inside(po, pf)):
                    raise OutputFolderError(f"{f.option} {f.path} and {other.option} {other.path} nest; give each "
                                            f"its own folder")
    for o in outputs:
        if o.folder:
            continue
        holder = next((f for f in folders if _inside(resolved[id(o)], resolved[id(f)])), None)
        if holder is None:  # a file inside an output folder is staged with the folder and replaced with it
            check_file_output(o, overwrite)
    for f in folders:
        check_output(f.path, overwrite, option=f.option)


# ---- locks ---------------------------------------------------------------------------------------------------

def lock_path(path: Path | str) -> Path:
    p = _resolved(path)
    return p.parent / f".{p.name}.lock"


@dataclass
class OutputLocks:
    """Advisory locks (flock) on ``.<name>.lock`` beside each output, held until :meth:`release`."""

    held: list[tuple[Path, int]] = field(default_factory=list)

    def acquire(self, out: Output) -> None:
        import fcntl

        path = lock_path(out.path)
        if any(p == path for p, _ in self.held):
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                holder = _lock_holder(path)
                raise OutputFolderError(f"{out.option} {out.path} is being written by another pgat-slam command"
                                        f"{f' (process {holder})' if holder else ''}; wait for it or choose another "
                                        f"path") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(path).st_ino
            except FileNotFoundError:
                same = False
            if same:  # not a lock file its holder removed between our open and our flock
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self.held.append((path, fd))

    def release(self) -> None:
        for path, fd in reversed(self.held):
            try:
                path.unlink()
            except OSError:
                pass
            os.close(fd)
        self.held.clear()

    def __enter__(self) -> "OutputLocks":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _lock_holder(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def claim_outputs(outputs: list[Output], inputs: list[Input], overwrite: bool) -> OutputLocks:
    """Check every output against every rule, then lock them and check again (two commands racing for one
    path cannot both pass); returns the locks (release them when done, or use as a context manager)."""
    check_paths(outputs, inputs, overwrite)
    outputs = [o for o in outputs if o.path is not None]
    folders = [_resolved(o.path) for o in outputs if o.folder]
    locks = OutputLocks()
    try:
        for o in outputs:
            if not any(_inside(_resolved(o.path), f) for f in folders):  # a file inside an output folder: its lock
                locks.acquire(o)
        check_paths(outputs, inputs, overwrite)
    except BaseException:
        locks.release()
        raise
    return locks


__all__ = ["Input", "Output", "OutputLocks", "PNG_SOFTWARE", "YAML_HEADER", "JSON_KEY", "check_paths",
           "claim_outputs", "lock_path", "partial_file", "pgat_slam_kind", "written_by_pgat_slam"]
