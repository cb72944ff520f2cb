"""Output folders that never cost a user a file.

Every folder pgat-slam writes is built in a hidden staging folder beside it (``.OUT.partial-<pid>``) and
renamed into place when done; it holds a marker file (``.pgat-slam-output``). The rules:

- a folder is replaced (``--overwrite``, ``demo``) only when it holds the marker: pgat-slam wrote it;
- the output folder is never the current folder nor a folder holding it (its relations to the inputs:
  ``pgat_slam.io.output_files``);
- staging folders are removed on any exit; those of processes that are gone are removed by the next run
  (when they hold the marker) or reported (when they do not);
- a run that did not finish is published as ``OUT.partial/`` with an ``INCOMPLETE`` file, never as ``OUT``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import psutil

MARKER = ".pgat-slam-output"
INCOMPLETE = "INCOMPLETE"
PARTIAL_SUFFIX = ".partial"
_STAGING_KINDS = ("partial", "old")  # .OUT.partial-<pid> (being written), .OUT.old-<pid> (being replaced)


class OutputFolderError(ValueError):
    """The output folder cannot be used; the message says why and what to do."""


class OutputExistsError(OutputFolderError):
    """The output folder exists and --overwrite was not given."""


def _resolved(path: Path | str) -> Path:
    return Path(os.path.abspath(Path(path).expanduser())).resolve()


def _relation(out: Path, other: Path) -> str | None:
    """How ``out`` relates to ``other`` (both resolved): 'is', 'holds', 'lies inside' or None."""
    if out == other:
        return "is"
    if out in other.parents:
        return "holds"
    if other in out.parents:
        return "lies inside"
    return None


def partial_path(out_dir: Path) -> Path:
    """Where a run that did not finish is published."""
    out_dir = _resolved(out_dir)
    return out_dir.with_name(out_dir.name + PARTIAL_SUFFIX)


def is_ours(folder: Path) -> bool:
    return (Path(folder) / MARKER).is_file()


def check_output(out_dir: Path | str, overwrite: bool, option: str = "--out", marker: str = MARKER) -> Path:
    """Refuse an output folder that would replace or mix with what pgat-slam did not write; returns it resolved.
    Its relations to the command's inputs (the sequence, the reference, ...) are checked by
    ``pgat_slam.io.output_files.check_paths``, with every other output path.

    ``marker``: the file whose presence in a non-empty ``out_dir`` shows that pgat-slam wrote it."""
    given = out_dir
    out = _resolved(out_dir)
    cwd = _resolved(Path.cwd())
    if _relation(out, cwd) in ("is", "holds"):
        raise OutputFolderError(f"{option} {given} is the current folder or holds it; choose a new folder such as "
                                f"results/run")
    if out.exists() and not out.is_dir():
        raise OutputFolderError(f"{option} {given} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise OutputExistsError(f"output folder exists: {given} (pass --overwrite to replace it)")
        if not (out / marker).is_file():
            raise OutputFolderError(f"{given} was not written by pgat-slam (no {marker} file in it), so it is not "
                                    f"replaced; move it away or choose another {option}")
    partial = partial_path(out)
    if partial.exists() and not is_ours(partial):
        raise OutputFolderError(f"{partial} exists and was not written by pgat-slam; an interrupted run would be "
                                f"published there: move it away")
    return out


def _pid_alive(pid: int) -> bool:
    try:
        return psutil.pid_exists(pid)
    except (OverflowError, ValueError):
        return False


def clean_stale(out_dir: Path) -> list[str]:
    """Remove staging folders of ``out_dir`` left by processes that are gone; returns one note per folder."""
    out = _resolved(out_dir)
    notes = []
    if not out.parent.is_dir():
        return notes
    for kind in _STAGING_KINDS:
        for p in sorted(out.parent.glob(f".{out.name}.{kind}-*")):
            pid = p.name.rsplit("-", 1)[1]
            if not pid.isdigit() or _pid_alive(int(pid)) or not p.is_dir():
                continue  # a run in progress, or not a staging folder at all
            if is_ours(p):
                shutil.rmtree(p, ignore_errors=True)
                notes.append(f"removed a stale staging folder {p} (process {pid} is gone)")
            else:
                notes.append(f"left {p} in place: it looks like a staging folder of process {pid}, which is gone, "
                             f"but holds no {MARKER} file")
    return notes


def staging_path(out_dir: Path) -> Path:
    out = _resolved(out_dir)
    return out.parent / f".{out.name}.partial-{os.getpid()}"


def make_staging(out_dir: Path) -> Path:
    """Create the (marked) staging folder of ``out_dir``, replacing a leftover of this very process."""
    staging = staging_path(out_dir)
    try:
        if staging.exists() and is_ours(staging):
            shutil.rmtree(staging)
        staging.mkdir(parents=True)
        (staging / MARKER).write_text("written by pgat-slam; a folder with this file may be replaced by "
                                      "pgat-slam --overwrite\n")
    except OSError as e:
        raise OutputFolderError(f"cannot create the output folder {_resolved(out_dir)}: "
                                f"{e.strerror or e} ({e.filename or staging})") from None
    return staging


def remove_staging(staging: Path) -> None:
    if Path(staging).is_dir() and is_ours(staging):
        shutil.rmtree(staging, ignore_errors=True)


def _replace(src: Path, dst: Path) -> None:
    """Rename ``src`` onto ``dst``; an old ``dst`` (ours) is renamed aside first and deleted last, so a crash
    at any moment leaves a complete folder: the old one (maybe under its hidden name) or the new one."""
    old = dst.parent / f".{dst.name}.old-{os.getpid()}"
    if dst.exists():
        os.replace(dst, old)
    os.replace(src, dst)
    if old.exists():
        shutil.rmtree(old) if old.is_dir() else old.unlink()


def publish(staging: Path, out_dir: Path, complete: bool = True, why: str = "") -> Path:
    """Move the staging folder into place: ``out_dir`` when complete, else ``out_dir.partial`` with an
    INCOMPLETE file (an older complete ``out_dir`` stays as it was). Returns where it went."""
    out = _resolved(out_dir)
    partial = partial_path(out)
    if complete:
        _replace(staging, out)
        if partial.is_dir() and is_ours(partial):  # an earlier interrupted run, now superseded
            shutil.rmtree(partial, ignore_errors=True)
        return out
    (staging / INCOMPLETE).write_text(f"this run did not finish{': ' + why if why else ''}; the files here cover "
                                      f"only part of the sequence\n")
    _replace(staging, partial)
    return partial
