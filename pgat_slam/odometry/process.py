"""The odometry in a child process, so that scan registration runs beside loop closing on another core.

KISS-ICP holds Python's global interpreter lock while it registers a scan, so a thread would not run the loop
closer beside it; a process does. The pipeline hands scans over as soon as they are read (``submit``, which does
not wait) and takes the poses back in the same order (``result``). The odometry depends on nothing the loop closer
computes, so it receives exactly the scans, in exactly the order, that an in-process ``Odometry`` would: the poses
are the same, bit for bit, whichever runs it (``InlineOdometry`` is the in-process twin with the same interface).

Each result carries the seconds the child spent registering the scan and its ``OdometryHealth`` after that scan,
so that a run stopped early reports the health of the scans it kept, not of those registered ahead.
"""

from __future__ import annotations

import os
import pickle
import queue
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from pgat_slam.odometry.odometry import Odometry, OdometryConfig, OdometryHealth

# A child costs about 2 s of a core to start (an interpreter, numpy, KISS-ICP) and makes its first scan wait for
# that; a run this long earns it back (measured: 22 KITTI scans ran at 0.6-0.7x of KISS-ICP with a child, 0.93-0.97x
# without; 314 hku1 scans 1.5x faster with one).
AUTO_CHILD_MIN_SCANS = 200


class InlineOdometry:
    """``Odometry`` behind the submit / result interface, in this process (a scan is registered by ``result``)."""

    in_child = False

    def __init__(self, config: OdometryConfig, period: float | None = None):
        self._odometry = Odometry(config)
        self._odometry.set_scan_period(period)
        self._queue: deque = deque()

    def submit(self, points: np.ndarray, stamps: np.ndarray, scan_time: float | None) -> None:
        self._queue.append((points, stamps, scan_time))

    def result(self) -> tuple[np.ndarray, float, OdometryHealth]:
        """The next submitted scan's pose (4, 4), the seconds its registration took and the health after it."""
        t0 = time.perf_counter()
        points, stamps, scan_time = self._queue.popleft()
        pose = self._odometry.register(points, stamps, time=scan_time)
        return pose, time.perf_counter() - t0, self._odometry.health

    def local_map(self) -> np.ndarray:
        """KISS-ICP's local map after the scans registered so far (keynodes.cloud: local_map)."""
        return self._odometry.local_map()

    def close(self) -> None:
        self._queue.clear()


def _serve() -> None:
    """The child (``python -m pgat_slam.odometry.process``, or ``_serve()`` in a fresh interpreter): a config,
    then scans on stdin; poses on stdout.

    Messages are pickles. Its stdout is kept for them alone (anything printed goes to stderr). It stops at the end
    of its input: when the parent closes the pipe or dies.
    """
    channel = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    requests = sys.stdin.buffer
    config_json, period = pickle.load(requests)
    config = OdometryConfig.model_validate_json(config_json)

    def send(message) -> None:
        pickle.dump(message, channel, protocol=pickle.HIGHEST_PROTOCOL)
        channel.flush()

    try:
        if config.deterministic:
            from pgat_slam.odometry.odometry import pin_threads

            pin_threads()
        odometry = Odometry(config)
        odometry.set_scan_period(period)
        while True:
            try:
                request = pickle.load(requests)
            except EOFError:
                return
            t0 = time.perf_counter()
            points, stamps, scan_time = request
            pose = odometry.register(points, stamps, time=scan_time)
            send(("pose", (pose, time.perf_counter() - t0, odometry.health)))
    except Exception as e:  # noqa: BLE001  (the parent raises it)
        send(("error", _portable(e)))


def _portable(e: Exception) -> Exception:
    """The exception itself if it survives pickling, else a RuntimeError naming it."""
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(e).__name__}: {e}")


def open_odometry(config: OdometryConfig, period: float | None, local_map: bool,
                  scans: int | None = None) -> "InlineOdometry | OdometryProcess":
    """The odometry as ``config.process`` asks. auto: a child process where more than one core is available, the
    run has at least AUTO_CHILD_MIN_SCANS ``scans`` (None: unknown, counts as long) and ``local_map`` is not
    needed (a child registers ahead of the scan whose local map would be asked for)."""
    process = config.process
    if process == "auto":
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        long_enough = scans is None or scans >= AUTO_CHILD_MIN_SCANS
        process = "child" if cores > 1 and long_enough and not local_map else "same"
    if process == "child" and local_map:
        raise ValueError("odometry.process child cannot give keynodes.cloud local_map (the child registers ahead of "
                         "the keynode's scan): use odometry.process same or auto")
    return OdometryProcess(config, period) if process == "child" else InlineOdometry(config, period)


class OdometryProcess:
    """``Odometry`` in a child interpreter (a fresh ``python`` that imports this package from where this process
    found it: nothing of this process, its threads, locks or main script, is inherited or re-run).

    ``submit`` queues a scan and returns at once (a thread writes it to the child); ``result`` returns the poses in
    submission order, waiting for the child where it has not finished. An error in the child is raised by
    ``result``; so is the child's death. The child runs in its own session, so Ctrl-C at the terminal reaches only
    this process, which handles it (the pipeline stops after the current scan).
    """

    in_child = True

    def __init__(self, config: OdometryConfig, period: float | None = None):
        # this very package, whatever the working directory holds (``-m`` would look there first)
        root = str(Path(__file__).resolve().parents[2])
        code = f"import sys; sys.path.insert(0, {root!r}); from pgat_slam.odometry.process import _serve; _serve()"
        self._process = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         start_new_session=True)
        self._outbox: queue.Queue = queue.Queue()
        self._outbox.put((config.model_dump_json(), period))
        self._writer = threading.Thread(target=self._write, name="pgat-slam odometry feeder", daemon=True)
        self._writer.start()

    def _write(self) -> None:
        stdin = self._process.stdin
        try:
            while (message := self._outbox.get()) is not None:
                pickle.dump(message, stdin, protocol=pickle.HIGHEST_PROTOCOL)
                stdin.flush()
            stdin.close()
        except (BrokenPipeError, OSError, ValueError):  # the child is gone: result() reports it
            pass

    def submit(self, points: np.ndarray, stamps: np.ndarray, scan_time: float | None) -> None:
        self._outbox.put((points, stamps, scan_time))

    def result(self) -> tuple[np.ndarray, float, OdometryHealth]:
        """The next submitted scan's pose (4, 4), the seconds its registration took and the health after it."""
        try:
            kind, value = pickle.load(self._process.stdout)
        except (EOFError, pickle.UnpicklingError) as e:
            code = self._process.wait(timeout=5.0)
            raise RuntimeError(f"the odometry process ended unexpectedly (exit code {code})") from e
        if kind == "error":
            raise value
        return value

    def close(self) -> None:
        """Stop the child at once (scans still queued are of no use any more) and wait for it."""
        if self._process.poll() is None:
            self._process.kill()
        self._process.wait(timeout=10.0)
        self._outbox.put(None)
        for pipe in (self._process.stdin, self._process.stdout):
            try:
                pipe.close()
            except OSError:
                pass


if __name__ == "__main__":
    _serve()
