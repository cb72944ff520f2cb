"""The end-to-end pipeline: scans -> KISS-ICP -> keynodes -> LoopCloser -> iSAM2 pose graph -> outputs.

One pass over the scans drives one or more back ends (odometry only, the descriptor detector, P-GAT)
on the same keynode stream, each live and causal: a keynode is handed to every back end the moment it
is declared, and loop decisions use only what came before it. ``--compare`` is therefore one run.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections import defaultdict, deque
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from pgat_slam.assessment import BackEndRun, RunResult
from pgat_slam.config import Config
from pgat_slam.io.datasets import ScanReadError
from pgat_slam.graph import PoseGraph
from pgat_slam.keynodes import KeynodeSelector, SubmapBuilder, keynode_cloud
from pgat_slam.feature_cache import FeatureCache
from pgat_slam.loop_closer import LoopCloser
from pgat_slam.odometry.odometry import OdometryHealth, pin_threads, scan_period
from pgat_slam.odometry.process import open_odometry
from pgat_slam.io.output_folder import OutputExistsError  # noqa: F401  (re-exported)
from pgat_slam.io.progress import PlainProgress
from pgat_slam.types import LoopClosure, ScanEvent

MIN_SCAN_POINTS = 100  # scans with fewer valid points are skipped (the pose is held)
TIME_GAP_FACTOR = 3.0  # a time step above this many median scan periods is reported as a gap
RANGE_SPIKE_FACTOR = 5.0  # a scan whose median range jumps by this factor against the recent ones is skipped
RANGE_WINDOW = 20  # recent scans whose median ranges are the reference for range spikes
MILLIMETRE_MEDIAN_RANGE = 1000.0  # m; a scan whose median range exceeds this is in the wrong units (mm?)
OUT_OF_RANGE_SCANS = 10  # this many scans in a row with (nearly) every point outside the range limits: an error
STILL_MIN_SCANS = 10  # registered scans needed before a trajectory that never moved is judged
READ_AHEAD = 8  # scans read and handed to an odometry in a child process before the current one is completed


@dataclass
class ReadScan:
    """A scan read and checked, and (unless skipped) handed to the odometry; completed later, in order."""

    index: int
    points: np.ndarray  # (N, 3) finite points, sensor frame
    skip: tuple[str, str] | None = None  # (kind, why) when the scan is not registered
    error: Exception | None = None  # raised when the scan is completed (a fault that ends the run)


class ScanUnitsError(ValueError):
    """The scans cannot be registered as they are (wrong units, every point outside the range limits)."""


@dataclass
class BackEnd:
    """One loop-closure configuration: a LoopCloser feeding its closures to its own pose graph."""

    name: str
    closer: LoopCloser
    graph: PoseGraph
    closures: list[LoopClosure] = field(default_factory=list)
    rejected_by_gnc: list[LoopClosure] = field(default_factory=list)
    graph_time: float = 0.0

    @classmethod
    def create(cls, name: str, config: Config, features: FeatureCache | None = None) -> "BackEnd":
        """``features``: what this back end shares with the run's others (each keynode's descriptor, Scan Context
        views and downsampled cloud, prepared clouds, registrations); its own when None."""
        cfg = config.model_copy(deep=True)
        cfg.detector.name = name
        return cls(name, LoopCloser(cfg, features=features), PoseGraph(cfg.graph))

    @property
    def closes_loops(self) -> bool:
        """False for the odometry-only back end, which needs no descriptor and asks no loop closer."""
        return self.name != "none"

    def add_keynode(self, keynode_id: int, pose: np.ndarray, cloud: np.ndarray, timestamp: float,
                    scan: np.ndarray | None = None) -> list[LoopClosure]:
        """``scan``: the keynode's own scan (sensor frame) where ``cloud`` is a submap built around it."""
        t0 = time.perf_counter()
        self.graph.add_keynode(keynode_id, pose)
        self.graph_time += time.perf_counter() - t0
        if not self.closes_loops:
            return []
        closures = self.closer.add_keynode(keynode_id, self.graph.pose(keynode_id), cloud, timestamp, scan=scan)
        if closures:
            t0 = time.perf_counter()
            self.graph.add_loop_closures(closures)
            self.closer.update_poses(self.graph.poses())
            self.graph_time += time.perf_counter() - t0
            self.closures += closures
        return closures

    def finish(self) -> None:
        t0 = time.perf_counter()
        self.rejected_by_gnc = self.graph.finalize()
        self.graph_time += time.perf_counter() - t0

    @property
    def timings(self) -> dict[str, float]:
        return {**self.closer.timings, "graph": self.graph_time}


@dataclass
class FrontEnd:
    """What the odometry pass leaves behind, per scan and per keynode."""

    odom_poses: list[np.ndarray] = field(default_factory=list)  # per scan (held pose for skipped scans)
    scan_keynode: list[int] = field(default_factory=list)  # per scan: index of its governing keynode
    keynode_scans: list[int] = field(default_factory=list)  # per keynode: the scan it was taken at
    events: list[ScanEvent] = field(default_factory=list)  # skipped scans and data faults, logged
    timings: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    interrupted: bool = False
    stop_signal: str | None = None  # what stopped an interrupted run: "SIGINT" (Ctrl-C) or "SIGTERM"
    odometry_health: dict = field(default_factory=dict)  # pgat_slam.odometry.odometry.OdometryHealth.as_dict()
    odometry_process: str = ""  # where the scans were registered: "child" (a child process) or "same"

    def scan_poses(self, keynode_poses: list[np.ndarray]) -> np.ndarray:
        """Every scan's pose from its keynode's (optimised) pose and the odometry offset to it."""
        out = np.empty((len(self.odom_poses), 4, 4))
        for i, (pose, k) in enumerate(zip(self.odom_poses, self.scan_keynode)):
            T_k_i = np.linalg.inv(self.odom_poses[self.keynode_scans[k]]) @ pose
            out[i] = keynode_poses[k] @ T_k_i
        return out


def clean_scan(points: np.ndarray) -> tuple[np.ndarray, str | None]:
    """Drop non-finite points; returns the points and a note about what was wrong (None if nothing)."""
    if np.isfinite(points).all():  # the usual case: one pass, no copy
        return points, None
    finite = np.all(np.isfinite(points), axis=1)
    return points[finite], f"{int((~finite).sum())} non-finite points dropped"


class SlamPipeline:
    """Runs a sequence through odometry and the requested back ends, and writes the outputs.

    Data faults never stop a run: unreadable, empty or implausible scans are skipped (the pose is held)
    and, like time gaps and non-increasing timestamps, logged in ``front.events``. Ctrl-C or SIGTERM during
    the scan loop stops it after the current scan (the results so far are kept, ``front.interrupted``,
    ``front.stop_signal``); a second one aborts at once (KeyboardInterrupt). Progress: a live bar on a
    terminal, plain lines (PlainProgress) elsewhere.
    """

    def __init__(self, sequence, config: Config, detectors: list[str], logger=None, progress: bool = True):
        self.sequence = sequence
        self.notes: list[str] = []  # what the run decided about its input, for the console and metrics.json
        if sequence.times is None and config.detector.exclude_recent_s > 0:
            # without scan times a keynode's time is its index: a time window would count frames, not seconds
            config = config.model_copy(deep=True)
            self.notes.append(f"no scan times: detector.exclude_recent_s ({config.detector.exclude_recent_s:g} s) "
                              f"does not apply; recent keynodes are excluded by travel "
                              f"({config.detector.exclude_recent_m:g} m) and count "
                              f"({config.detector.exclude_recent_keynodes})")
            config.detector.exclude_recent_s = 0.0
        self.config = config
        self._period = scan_period(sequence.times)  # median scan period, s (None without times)
        # first, so that a child process starts while the back ends load (P-GAT's weights, FAISS)
        self._odometry = open_odometry(config.odometry, self._period, local_map=config.keynodes.cloud == "local_map",
                                       scans=len(sequence))
        # one cache of per-keynode features (descriptor, Scan Context, clouds, registrations) for every back end
        self.features = FeatureCache()
        self.backends = [BackEnd.create(name, config, self.features) for name in detectors]
        self.logger = logger  # a pgat_slam.io.visualization.RerunLogger or None
        self.progress = progress
        self.front = FrontEnd()
        self._submaps: SubmapBuilder | None = None  # keynode submaps (keynodes.cloud: submap), made by run()
        self._stop_requested = False
        self._recent_ranges: deque[float] = deque(maxlen=RANGE_WINDOW)  # median range of recent scans, m
        self._registered = 0  # scans registered and completed
        self._submitted = 0  # scans handed to the odometry (read ahead of the completed ones)
        self._health: OdometryHealth | None = None  # the odometry's health after the last completed scan
        self._out_of_range = 0  # consecutive scans with (nearly) every point outside the odometry's range limits
        self._scan_change = 0.0  # m; largest change of a scan's median range against the first scan's
        self._first_scan: tuple[float, np.ndarray] | None = None  # median range and centroid of the first scan

    # -- the scan loop ----------------------------------------------------------------------------------
    def run(self, max_scans: int | None = None) -> FrontEnd:
        cfg, front = self.config, self.front
        if cfg.odometry.deterministic:
            pin_threads()
        selector = KeynodeSelector(cfg.keynodes)
        self._submaps = SubmapBuilder(cfg.keynodes) if cfg.keynodes.cloud == "submap" else None
        n = len(self.sequence) if max_scans is None else min(max_scans, len(self.sequence))
        times = self.sequence.times
        odometry = self._odometry
        if odometry is None:
            raise RuntimeError("a SlamPipeline runs once: make a new one for another run")
        self._odometry = None
        ahead = READ_AHEAD if odometry.in_child else 1  # in this process a scan is registered when it is completed
        front.odometry_process = "child" if odometry.in_child else "same"
        columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                   TextColumn("{task.fields[info]}")]
        live = self.progress and sys.stderr.isatty()
        plain = PlainProgress(self.sequence.name, n) if self.progress and not live else None
        read: deque[ReadScan] = deque()  # scans read and handed to the odometry, not yet completed
        next_read = 0
        try:
            with Progress(*columns, disable=not live, transient=False) as bar, self._deferred_stop():
                task = bar.add_task(f"{self.sequence.name}", total=n, info="")
                for i in range(n):
                    try:
                        if self._stop_requested:
                            raise KeyboardInterrupt
                        while len(read) < ahead and next_read < n:
                            read.append(self._read(next_read, odometry, times))
                            next_read += 1
                        self._scan(read.popleft(), odometry, selector, times)
                    except KeyboardInterrupt:
                        if not self._consistent(i):  # raised half-way through a scan: nothing safe to keep
                            raise
                        front.interrupted = True
                        front.stop_signal = front.stop_signal or "SIGINT"
                        front.events = [e for e in front.events if e.scan < i]  # not of scans read ahead
                        front.events.append(ScanEvent(i, "interrupted", f"interrupted by {front.stop_signal}"))
                        break
                    info = f"{len(front.keynode_scans)} keynodes" + "".join(
                        f", {b.name}: {len(b.closures)} loops" for b in self.backends if b.closes_loops)
                    bar.update(task, advance=1, info=info)
                    if plain is not None:
                        plain.update(i + 1, info)
        finally:
            odometry.close()
        # what the loader noticed while reading (float64 scans, dangling symlinks), among the scan events
        loaded = [e for e in getattr(self.sequence, "load_events", [])
                  if not front.interrupted or e.scan < len(front.odom_poses)]
        front.events = sorted(loaded + front.events, key=lambda e: e.scan)
        if not front.keynode_scans:
            why = "the run was interrupted before" if front.interrupted else "no scan could be registered, so there is"
            raise ValueError(f"{self.sequence.name}: {why} no keynode; nothing to write")
        health = self._health or OdometryHealth()
        health.scans = self._registered
        # the same pose for every scan while the scans change: registration never worked
        poses = np.asarray(front.odom_poses)
        moved = float(np.abs(poses - poses[0]).max())
        health.still = bool(self._registered >= STILL_MIN_SCANS and moved < 1e-9 and self._scan_change > 0.01)
        front.odometry_health = health.as_dict()
        for b in self.backends:
            b.finish()
        return front

    def result(self) -> RunResult:
        """The finished run as the assessment reads it (typed, no reference to this pipeline)."""
        seq, front, cfg = self.sequence, self.front, self.config
        n = len(front.odom_poses)
        return RunResult(
            sequence=seq.name, odom_poses=np.asarray(front.odom_poses).reshape(n, 4, 4),
            keynode_scans=list(front.keynode_scans),
            gt_poses=None if seq.gt_poses is None else np.asarray(seq.gt_poses)[:n],
            reference=getattr(seq, "reference", None), events=list(front.events),
            odometry_health=front.odometry_health, odometry_process=front.odometry_process,
            interrupted=front.interrupted, stop_signal=front.stop_signal,
            true_closure_radius=cfg.output.true_closure_radius, min_gap_m=cfg.detector.exclude_recent_m,
            backends=[BackEndRun(b.name, list(b.closer.decisions), list(b.closures), list(b.graph.loop_closures),
                                 list(b.rejected_by_gnc)) for b in self.backends if b.closes_loops])

    def __del__(self) -> None:  # a pipeline made and never run: stop its odometry process
        odometry = getattr(self, "_odometry", None)
        if odometry is not None:
            odometry.close()

    def _consistent(self, i: int) -> bool:
        """True when exactly scans 0..i-1 are processed and every back end holds every keynode."""
        front = self.front
        k = len(front.keynode_scans)
        return (len(front.odom_poses) == len(front.scan_keynode) == i
                and all(len(b.graph.keynode_ids) == k and (not b.closes_loops or len(b.closer.db.ids) == k)
                        for b in self.backends))

    @contextmanager
    def _deferred_stop(self):
        """While the scan loop runs, the first SIGINT or SIGTERM only asks it to stop after the current scan;
        a second one goes to the handler that was there before (the CLI's), else raises KeyboardInterrupt."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {}

        def request_stop(signum, frame):
            if self._stop_requested:
                handler = previous.get(signum)
                if callable(handler):
                    handler(signum, frame)
                raise KeyboardInterrupt
            self._stop_requested = True
            self.front.stop_signal = signal.Signals(signum).name

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, request_stop)
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _event(self, i: int, kind: str, text: str, gap_s: float | None = None) -> None:
        self.front.events.append(ScanEvent(i, kind, text, gap_s))

    def _check_scan(self, i: int, points: np.ndarray, times) -> tuple[str, str] | None:
        """Log timing faults; returns (kind, why) when the scan must be skipped, else None."""
        if times is not None and i > 0:
            dt = float(times[i] - times[i - 1])
            if dt <= 0:
                self._event(i, "timestamp", f"timestamp does not increase ({times[i]:.6f} after {times[i - 1]:.6f})")
            elif self._period and dt > TIME_GAP_FACTOR * self._period:
                self._event(i, "time_gap", f"time gap of {dt:.3f} s ({dt / self._period:.0f}x the median scan "
                            f"period {self._period:.3f} s): scans missing?", gap_s=dt)
        if len(points) < MIN_SCAN_POINTS:
            return "too_few_points", f"{len(points)} valid points (< {MIN_SCAN_POINTS})"
        ranges = np.sqrt(np.einsum("ij,ij->i", points, points))  # (N,) m; a third of np.linalg.norm's time
        median = float(np.median(ranges))
        if median > MILLIMETRE_MEDIAN_RANGE:
            if self._submitted == 0:  # from the start: the whole sequence is in another unit
                raise ScanUnitsError(f"scan {i}: median range {median:.0f} m: the scans look like millimetres (or "
                                     "another unit); pgat-slam needs metres")
            return "range_spike", f"median range {median:.0f} m (> {MILLIMETRE_MEDIAN_RANGE:g} m: not metres?)"
        recent = float(np.median(self._recent_ranges)) if len(self._recent_ranges) >= 5 else None
        self._recent_ranges.append(median)  # skipped scans count too: a lasting change is accepted soon
        if recent and not recent / RANGE_SPIKE_FACTOR <= median <= recent * RANGE_SPIKE_FACTOR:
            max_range = self.config.odometry.data.max_range
            return "range_spike", (f"range spike: median range {median:.1f} m against {recent:.1f} m in the recent "
                                   f"scans, {np.mean(ranges > max_range):.0%} of points beyond the odometry "
                                   f"max_range ({max_range:g} m)")
        data = self.config.odometry.data
        in_range = int(np.count_nonzero((ranges >= data.min_range) & (ranges <= data.max_range)))
        if in_range < MIN_SCAN_POINTS:
            self._out_of_range += 1
            if self._out_of_range >= OUT_OF_RANGE_SCANS:
                raise ScanUnitsError(f"scan {i}: {self._out_of_range} scans in a row with (almost) every point outside "
                                     f"odometry.data range limits [{data.min_range:g}, {data.max_range:g}] m (median "
                                     f"range {median:.1f} m)")
            return "out_of_range", (f"{in_range} points within odometry.data range limits [{data.min_range:g}, "
                                    f"{data.max_range:g}] m (< {MIN_SCAN_POINTS})")
        self._out_of_range = 0
        centroid = np.ones(len(points)) @ points / len(points)  # (3,); a matrix product: faster than mean(axis=0)
        if self._first_scan is None:
            self._first_scan = (median, centroid)
        self._scan_change = max(self._scan_change, abs(median - self._first_scan[0]),
                                float(np.linalg.norm(centroid - self._first_scan[1])))
        return None

    def _read(self, i: int, odometry, times) -> ReadScan:
        """Read and check scan ``i``, and hand it to the odometry unless it is skipped."""
        t0 = time.perf_counter()
        try:
            points, stamps = self.sequence[i]
        except Exception as e:  # an unreadable file: log it, hold the pose, go on
            points, stamps = np.zeros((0, 3)), np.array([])
            self._event(i, "unreadable", f"unreadable scan {e}" if isinstance(e, ScanReadError)
                        else f"unreadable scan: {type(e).__name__}: {e}")
        points, note = clean_scan(points)
        if note:
            self._event(i, "non_finite", note)
        try:
            skip = self._check_scan(i, points, times)
        except ScanUnitsError as e:  # raised when the scan is reached: the scans before it are completed first
            return ReadScan(i, points, error=e)
        if skip is None:
            odometry.submit(points, stamps, None if times is None else float(times[i]))
            self._submitted += 1
        self.front.timings["reading"] += time.perf_counter() - t0
        return ReadScan(i, points, skip)

    def _scan(self, scan: ReadScan, odometry, selector: KeynodeSelector, times) -> None:
        """Complete a read scan: its pose, keynode, the back ends' loop closing, logging."""
        front, cfg, i, points = self.front, self.config, scan.index, scan.points
        if scan.error is not None:
            raise scan.error
        skip = scan.skip
        if skip is not None:
            self._event(i, skip[0], f"skipped: {skip[1]}")
            # hold the last pose (the identity, where the odometry frame will start, before the first scan)
            front.odom_poses.append(front.odom_poses[-1] if front.odom_poses else np.eye(4))
            front.scan_keynode.append(max(len(front.keynode_scans) - 1, 0))
            return

        t0 = time.perf_counter()
        pose, seconds, self._health = odometry.result()
        self._registered += 1
        front.timings["odometry"] += seconds  # the registration's own time, wherever it ran
        if odometry.in_child:  # how long this process waited for it: where the odometry is the slower stage
            front.timings["odometry_wait"] += time.perf_counter() - t0
        front.odom_poses.append(pose)
        is_keynode = selector.update(pose)
        if self._submaps is not None:  # older keynodes' submaps take this scan; completed ones are handed over
            t0 = time.perf_counter()
            for k, cloud in self._submaps.add_scan(pose, points):
                for b in self.backends:
                    if b.closes_loops:  # the odometry-only back end keeps no keynode clouds
                        b.closer.set_cloud(k, cloud)
            front.timings["keynode"] += time.perf_counter() - t0
        if is_keynode:
            t0 = time.perf_counter()
            k = len(front.keynode_scans)
            front.keynode_scans.append(i)
            if self._submaps is not None:
                cloud = self._submaps.keynode_cloud(k)
            else:
                local_map = odometry.local_map() if cfg.keynodes.cloud == "local_map" else None
                cloud = keynode_cloud(cfg.keynodes, pose, points, local_map)
            front.timings["keynode"] += time.perf_counter() - t0
            stamp = float(times[i]) if times is not None else float(i)
            scan = points if self._submaps is not None else None  # the submap cross-check's own evidence
            for b in self.backends:
                closures = b.add_keynode(k, pose, cloud, stamp, scan=scan)
                if self.logger is not None:
                    self.logger.log_closures(b, closures)
        front.scan_keynode.append(len(front.keynode_scans) - 1)
        if self.logger is not None:
            t0 = time.perf_counter()
            self.logger.log_scan_step(self, i, pose, points, is_keynode)
            front.timings["logging"] += time.perf_counter() - t0
