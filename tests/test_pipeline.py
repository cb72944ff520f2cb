"""The pipeline under data faults, interruptions and errors; and its determinism.

Every run uses the first scans of the session's tiny simulated sequence, so nothing here depends on how
well the odometry tracks: the tests check completion, what is logged, what is (not) written, and bytes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pgat_slam.config import dump_config
from pgat_slam.io.datasets import open_sequence
from pgat_slam.io.output_folder import MARKER
from pipelines.run import run_sequence
from pipelines.slam import READ_AHEAD, BackEnd

from conftest import sim_config as fast_config, write_subsequence

REPO = Path(__file__).resolve().parents[1]
DETECTORS = ["none", "descriptor"]


class FaultySequence:
    """A view of a sequence with faults: scans dropped, scans altered by ``fault(i, points)``, times edited."""

    def __init__(self, base, n: int, drop: range = range(0), fault=None):
        self.base = base
        self.index = [i for i in range(n) if i not in drop]
        self.name = base.name
        self.fault = fault
        self.times = None if base.times is None else np.asarray(base.times, dtype=np.float64)[self.index]
        self.gt_poses = None if base.gt_poses is None else np.asarray(base.gt_poses)[self.index]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int):
        points, stamps = self.base[self.index[i]]
        return (self.fault(i, points), stamps) if self.fault else (points, stamps)


@pytest.fixture(scope="module")
def short_seq(tiny_sequence, tmp_path_factory) -> Path:
    return write_subsequence(tiny_sequence, tmp_path_factory.mktemp("short") / "short", 60)


def run(seq, out: Path, **kwargs) -> dict:
    return run_sequence(seq, out, kwargs.pop("config", fast_config()), DETECTORS, progress=False, **kwargs)


def leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


# -- scan faults: the run completes and says what happened ------------------------------------------------

def _nan_points(i, p):
    p = p.copy()
    p[::10] = np.nan
    return p


def _corrupt(i, p):
    raise ValueError("cannot reshape array of size 7 into shape (4)")  # what a truncated .bin gives


FAULTS = {
    "empty": (dict(fault=lambda i, p: p[:0] if i == 20 else p), "too_few_points", "0 valid points"),
    "nan": (dict(fault=lambda i, p: _nan_points(i, p) if i == 20 else p), "non_finite", "non-finite points dropped"),
    "range_spike": (dict(fault=lambda i, p: 10 * p if i == 20 else p), "range_spike", "beyond the odometry max_range"),
    "unreadable": (dict(fault=lambda i, p: _corrupt(i, p) if i == 20 else p), "unreadable", "unreadable scan"),
    "dropped_run": (dict(drop=range(20, 40)), "time_gap", "scans missing"),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_scan_fault_is_survived_and_reported(short_seq, tmp_path, capsys, fault):
    kwargs, kind, words = FAULTS[fault]
    seq = FaultySequence(open_sequence(short_seq), 60 if "drop" in kwargs else 40, **kwargs)
    m = run(seq, tmp_path / "out")
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["complete"] and saved["scans"] == 40
    hits = [e for e in saved["events"] if e["kind"] == kind]
    assert len(hits) == 1 and hits[0]["scan"] == 20, saved["events"]
    assert words in hits[0]["event"]
    poses = np.loadtxt(tmp_path / "out" / "short_descriptor_poses_kitti.txt")
    assert poses.shape == (40, 12) and np.isfinite(poses).all()

    from pipelines.cli import print_summary

    print_summary(m)
    assert words in " ".join(capsys.readouterr().err.split())  # rich wraps long lines


def test_duplicated_timestamp_is_reported(short_seq, tmp_path):
    seq = FaultySequence(open_sequence(short_seq), 40)
    seq.times[25] = seq.times[24]
    m = run(seq, tmp_path / "out")
    assert [(e["scan"], e["kind"]) for e in m["events"]] == [(25, "timestamp")]


def test_clean_run_reports_no_events(short_seq, tmp_path):
    m = run(FaultySequence(open_sequence(short_seq), 40), tmp_path / "out")
    assert m["complete"] and m["events"] == []


# -- short sequences and sequences without revisits ---------------------------------------------------------

def test_single_scan_sequence_completes(short_seq, tmp_path):
    m = run(FaultySequence(open_sequence(short_seq), 1), tmp_path / "out")
    assert m["scans"] == 1 and m["keynodes"] == 1 and m["loops"]["descriptor"]["kept"] == 0


def test_no_registrable_scan_writes_nothing(short_seq, tmp_path):
    seq = FaultySequence(open_sequence(short_seq), 5, fault=lambda i, p: p[:0])
    with pytest.raises(ValueError, match="no keynode"):
        run(seq, tmp_path / "out")
    assert not (tmp_path / "out").exists() and leftovers(tmp_path / "out") == []


def test_no_revisit_reports_zero_closures(short_seq, tmp_path):
    m = run(FaultySequence(open_sequence(short_seq), 40), tmp_path / "out")  # 4 s of driving: no revisit
    loops = m["loops"]["descriptor"]
    assert m["complete"] and loops["kept"] == 0 and loops["false"] == 0


# -- interrupted and failed runs ----------------------------------------------------------------------------

class Interrupting(FaultySequence):
    """Raises KeyboardInterrupt when scan ``at`` is read (or sends SIGINT ``signals`` times)."""

    def __init__(self, base, n: int, at: int, signals: int = 0):
        super().__init__(base, n)
        self.at, self.signals = at, signals

    def __getitem__(self, i: int):
        if i == self.at:
            if not self.signals:
                raise KeyboardInterrupt
            for _ in range(self.signals):
                os.kill(os.getpid(), signal.SIGINT)
        return super().__getitem__(i)


def _with_process(process: str):
    cfg = fast_config()
    cfg.odometry.process = process
    return cfg


def _completed_when_read(scan: int, process: str) -> int:
    """Scans completed when scan ``scan`` is read: an odometry in a child process is handed scans READ_AHEAD ahead."""
    return scan if process == "same" else scan - (READ_AHEAD - 1)


@pytest.mark.parametrize("process", ["same", "child"])
def test_keyboard_interrupt_keeps_partial_results(short_seq, tmp_path, process):
    out = tmp_path / "out"
    m = run(Interrupting(open_sequence(short_seq), 40, at=20), out, rrd=out / "recording.rrd",
            config=_with_process(process))
    partial = tmp_path / "out.partial"  # an interrupted run is never published under the final name
    assert not out.exists() and m["out_dir"] == str(partial) and (partial / "INCOMPLETE").is_file()
    saved = json.loads((partial / "metrics.json").read_text())
    kept = _completed_when_read(20, process)  # the interrupt came while scan 20 was read
    assert saved["complete"] is False and saved["scans"] == kept and m["complete"] is False
    assert saved["events"][-1] == {"scan": kept, "kind": "interrupted", "event": "interrupted by SIGINT"}
    assert len(np.loadtxt(partial / "short_odometry_poses_kitti.txt")) == kept
    assert (partial / "recording.rrd").stat().st_size > 0 and not (partial / "recording.rrd.partial").exists()
    assert leftovers(partial) == []


@pytest.mark.skipif(not hasattr(signal, "SIGINT") or os.name == "nt", reason="POSIX signals")
@pytest.mark.parametrize("process", ["same", "child"])
def test_ctrl_c_stops_after_the_current_scan(short_seq, tmp_path, process):
    before = signal.getsignal(signal.SIGINT)  # the default, or SIG_IGN where the tests run in the background
    m = run(Interrupting(open_sequence(short_seq), 40, at=20, signals=1), tmp_path / "out", config=_with_process(process))
    # the scan being completed when scan 20 was read is finished, then the loop stops
    assert m["complete"] is False and m["scans"] == _completed_when_read(20, process) + 1
    assert signal.getsignal(signal.SIGINT) is before  # the handler the run found is back


def test_interrupt_half_way_through_a_scan_writes_nothing(short_seq, tmp_path, monkeypatch):
    add = BackEnd.add_keynode

    def add_then_interrupt(self, *args, **kwargs):
        if self.name == "descriptor":  # "none" already holds the keynode: the state is torn
            raise KeyboardInterrupt
        return add(self, *args, **kwargs)

    monkeypatch.setattr(BackEnd, "add_keynode", add_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        run(open_sequence(short_seq), tmp_path / "out")
    assert not (tmp_path / "out").exists() and leftovers(tmp_path / "out") == []


def test_exception_mid_way_leaves_old_output_untouched(short_seq, tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    (out / MARKER).touch()  # an earlier run's folder
    scans = FaultySequence(open_sequence(short_seq), 40)
    from pgat_slam.odometry.odometry import Odometry

    register = Odometry.register
    calls = []

    def failing(self, points, stamps=None, **kwargs):
        calls.append(1)
        if len(calls) == 20:
            raise RuntimeError("odometry exploded")
        return register(self, points, stamps, **kwargs)

    monkeypatch.setattr(Odometry, "register", failing)  # in this process: the odometry must run here
    with pytest.raises(RuntimeError, match="exploded"):
        run(scans, out, overwrite=True, rrd=out / "recording.rrd", config=_with_process("same"))
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "old.txt"] and leftovers(out) == []
    with pytest.raises(RuntimeError, match="exploded"):
        calls.clear()
        run(scans, tmp_path / "fresh", rrd=tmp_path / "fresh.rrd", config=_with_process("same"))  # rrd outside
    assert not (tmp_path / "fresh").exists() and not (tmp_path / "fresh.rrd").exists()
    assert leftovers(tmp_path / "fresh") == []


def test_overwrite_replaces_the_old_output(short_seq, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    (out / MARKER).touch()  # an earlier run's folder (one without the marker is refused: test_user_failures)
    run(FaultySequence(open_sequence(short_seq), 10), out, overwrite=True)
    assert not (out / "old.txt").exists() and (out / "metrics.json").is_file() and leftovers(out) == []


# -- determinism ---------------------------------------------------------------------------------------------

def test_same_input_gives_the_same_bytes(short_seq, tmp_path):
    """Twice in this process and once through the CLI in a fresh one: identical poses and candidates.

    Needs registration.max_num_threads = 1 in every KISS-ICP of this process: kiss-icp's TBB reductions
    differ in the last bits with more threads, and the first KissICP a process makes fixes the thread
    count for the whole process (whatever later configurations say).
    """
    cfg = fast_config()
    (tmp_path / "config.yaml").write_text(dump_config(cfg))
    for k in (1, 2):
        run(open_sequence(short_seq), tmp_path / f"run{k}", config=cfg, max_scans=30)
    cli = subprocess.run(
        [sys.executable, "-m", "pipelines.cli", "run", str(short_seq), "--out", str(tmp_path / "run3"),
         "--config", str(tmp_path / "config.yaml"), "--detector", "descriptor", "--no-progress", "--max-scans", "30"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert cli.returncode == 0, cli.stderr
    files = sorted(p.name for p in (tmp_path / "run1").iterdir() if p.name.endswith(("_kitti.txt", "_tum.txt")))
    assert len(files) == 4
    for name in [*files, "loop_candidates.json"]:
        first = (tmp_path / "run1" / name).read_bytes()
        assert (tmp_path / "run2" / name).read_bytes() == first, name
        assert (tmp_path / "run3" / name).read_bytes() == first, name



def test_clean_scan_drops_non_finite_rows_and_keeps_finite_scans_as_they_are():
    from pipelines.slam import clean_scan

    points = np.arange(30, dtype=np.float64).reshape(10, 3)
    kept, note = clean_scan(points)
    assert kept is points and note is None  # nothing to drop: no copy
    points[[2, 7], [0, 2]] = [np.nan, np.inf]
    kept, note = clean_scan(points)
    assert len(kept) == 8 and np.isfinite(kept).all() and note == "2 non-finite points dropped"


def test_odometry_in_a_child_process_gives_the_same_run(short_seq, tmp_path):
    """Scans registered in a child process (read ahead, beside loop closing) or here: the same poses and closures."""
    runs = {p: run(open_sequence(short_seq), tmp_path / p, config=_with_process(p)) for p in ("same", "child")}
    poses = {p: np.loadtxt(tmp_path / p / "short_odometry_poses_kitti.txt") for p in runs}
    assert np.array_equal(poses["same"], poses["child"])
    for p in runs:
        assert runs[p]["complete"] and runs[p]["scans"] == 60
    assert {k: v for k, v in runs["same"]["trajectories"]["descriptor"].items() if "time" not in k} == \
        {k: v for k, v in runs["child"]["trajectories"]["descriptor"].items() if "time" not in k}
    assert "odometry_wait" in runs["child"]["timing_s"] and "odometry_wait" not in runs["same"]["timing_s"]
