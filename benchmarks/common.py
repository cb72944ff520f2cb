"""Shared pieces of the benchmarks: machine facts, memory probes, and one measured run per fresh interpreter.

Every measured run happens in its own process (``python -m benchmarks.common SPEC.json RESULT.json``) so that
peak RSS of one variant never mixes with another's. A worker is named in the spec ("kiss_icp", "pgat_slam",
"kiss_slam", "pgat_memory") and returns a JSON-able dict; poses go to a .npy file named in the spec.

The KISS-SLAM worker runs under whatever interpreter has ``kiss_slam`` installed (its pins, numpy<2.3 and
typer<0.26, clash with this project's environment, so it usually lives in its own virtual environment);
it only imports kiss_slam, kiss_icp and pgat_slam.io.datasets, never torch or gtsam.
"""

from __future__ import annotations

import collections
import contextlib
import datetime as dt
import functools
import importlib
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WORKERS = {  # spec["worker"] -> "module:function"
    "kiss_icp": "benchmarks.common:bare_kiss_icp",
    "pgat_slam": "benchmarks.run:pgat_slam_worker",
    "kiss_slam": "benchmarks.common:kiss_slam_worker",
    "pgat_memory": "benchmarks.pgat_latency:memory_worker",
    "long_run": "benchmarks.long_run:pipeline_worker",
}


class WorkerError(RuntimeError):
    """A benchmark subprocess failed; the message holds the tail of its stderr."""


# -- machine and memory --------------------------------------------------------------------------------
def cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """What the numbers were measured on: CPU, cores, load average at the start, versions, date."""
    import psutil

    def version(module: str) -> str | None:
        from importlib.metadata import PackageNotFoundError, version as v

        try:
            return v(module)
        except PackageNotFoundError:
            return None

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=False).stdout.strip()
    return {
        "date": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "host": platform.node(),
        "cpu": cpu_model(),
        "logical_cores": os.cpu_count(),
        "physical_cores": psutil.cpu_count(logical=False),
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "memory_gb": round(psutil.virtual_memory().total / 2**30, 1),
        "python": platform.python_version(),
        "versions": {m: version(m) for m in ("numpy", "torch", "kiss-icp", "gtsam", "open3d", "faiss-cpu")},
        "git_commit": commit or None,
    }


def peak_rss_mb() -> float:
    """This process's peak resident set size so far (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def children_peak_rss_mb() -> float:
    """The largest peak resident set size of this process's ended (waited-for) child processes."""
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its ended (waited-for) children so far."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def rss_mb() -> float:
    """This process's current resident set size."""
    with contextlib.suppress(OSError, ValueError):
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    return peak_rss_mb()


def sensor_rate_hz(times: np.ndarray | None, default: float = 10.0) -> float:
    """Scan rate from per-scan times (median interval); ``default`` without usable times."""
    from pgat_slam.odometry.odometry import scan_period

    period = scan_period(times)
    return 1.0 / period if period else default


def percentile_ms(seconds: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(seconds) * 1e3, q))


def one_line_errors(command):
    """A benchmark command whose bad input (a missing file, a malformed sequence or argument: ValueError,
    FileNotFoundError, NotADirectoryError, PermissionError) ends in one line on stderr and exit status 2."""

    @functools.wraps(command)
    def checked(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except (ValueError, FileNotFoundError, NotADirectoryError, PermissionError) as e:
            text = f"{e.strerror}: {e.filename}" if isinstance(e, OSError) and e.filename else str(e)
            print(f"error: {' '.join(text.split()) or type(e).__name__}", file=sys.stderr, flush=True)
            raise SystemExit(2) from None

    return checked


# -- subprocess plumbing -------------------------------------------------------------------------------
def run_worker(spec: dict, python: str | None = None, timeout_s: float | None = None, progress: bool = False) -> dict:
    """Run one worker in a fresh interpreter and return its result dict.

    ``progress``: pass the worker's stderr (its progress lines) through to this process's stderr as it comes,
    for workers that run for minutes; otherwise it is kept and only its tail is shown if the worker fails.
    """
    with tempfile.TemporaryDirectory(prefix="pgat-bench-") as tmp:
        spec_path, result_path = Path(tmp) / "spec.json", Path(tmp) / "result.json"
        spec_path.write_text(json.dumps(spec))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
        cmd = [python or sys.executable, "-m", "benchmarks.common", str(spec_path), str(result_path)]
        if progress:
            tail: collections.deque[str] = collections.deque(maxlen=8)
            with subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  text=True) as proc:
                timed_out = threading.Event()

                def stop() -> None:
                    timed_out.set()
                    proc.kill()

                timer = threading.Timer(timeout_s, stop) if timeout_s else None
                if timer:
                    timer.start()
                try:
                    for line in proc.stderr:
                        tail.append(line.rstrip("\n"))
                        print(line, end="", file=sys.stderr, flush=True)
                    returncode = proc.wait()
                finally:
                    if timer:
                        timer.cancel()
            stderr_tail = "\n".join(tail)
            if timed_out.is_set():
                stderr_tail += f"\n(stopped after the {timeout_s:g} s limit)"
        else:
            done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s)
            returncode, stderr_tail = done.returncode, "\n".join(done.stderr.strip().splitlines()[-8:])
        if returncode != 0 or not result_path.is_file():
            raise WorkerError(f"worker '{spec['worker']}' exited with {returncode}:\n{stderr_tail}")
        return json.loads(result_path.read_text())


def can_import(python: str, module: str) -> bool:
    """Whether ``python`` can import ``module`` (without importing it here)."""
    try:
        return subprocess.run([python, "-c", f"import {module}"], capture_output=True, timeout=120).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


# -- trajectory and closure figures shared by benchmarks.run and benchmarks.suite -------------------------
def kiss_slam_closure_truth(closures: list[dict], gt: np.ndarray) -> dict:
    """KISS-SLAM's closures join local maps; one is true when its measured T_query_ref agrees with the
    reference's relative pose of the two local maps' key scans (pgat-slam's criterion: 1 m and 3 deg)."""
    from pgat_slam.assessment import POSE_CONSISTENT_DEG, POSE_CONSISTENT_M
    from pgat_slam.metrics import pose_difference

    true = false = unknown = 0
    for c in closures:
        a, b = gt[c["ref_scan"]], gt[c["query_scan"]]
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            unknown += 1
            continue
        err_m, err_deg = pose_difference(np.linalg.inv(b) @ a, c["T_query_ref"])
        if err_m <= POSE_CONSISTENT_M and err_deg <= POSE_CONSISTENT_DEG:
            true += 1
        else:
            false += 1
    return {"kept": len(closures), "true": true, "false": false, "unknown": unknown}


def _trajectory(gt: np.ndarray | None, poses: np.ndarray) -> dict:
    from pgat_slam.metrics import trajectory_metrics

    if gt is None or len(poses) != len(gt):
        return {}
    valid = np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)
    return trajectory_metrics(gt[valid], poses[valid]) if valid.sum() >= 3 else {}


# -- workers that need no project pipeline -------------------------------------------------------------
def _finite(points: np.ndarray) -> np.ndarray:
    return points[np.all(np.isfinite(points), axis=1)]


class Perturbed:
    """A scan sequence whose points are moved by N(0, sigma) per coordinate, the same noise on every read."""

    def __init__(self, sequence, sigma_m: float, seed: int):
        self.sequence, self.sigma_m, self.seed = sequence, sigma_m, seed
        self.name, self.times, self.gt_poses = getattr(sequence, "name", "perturbed"), sequence.times, sequence.gt_poses

    def __len__(self) -> int:
        return len(self.sequence)

    def __getitem__(self, i: int):
        points, stamps = self.sequence[i]
        points = np.array(points, dtype=np.float64)  # a copy: the wrapped sequence may cache its arrays
        rng = np.random.default_rng([self.seed, i])
        points[:, :3] += rng.normal(0.0, self.sigma_m, (len(points), 3))
        return points, stamps


def open_spec_sequence(spec: dict):
    """The spec's sequence (with its reference) and the number of scans to run."""
    from pgat_slam.io.datasets import open_sequence

    seq = open_sequence(spec["sequence"], gt=spec.get("gt"))
    if spec.get("noise_m"):  # a copy moved by sub-millimetre noise (benchmarks.odometry_sensitivity)
        seq = Perturbed(seq, spec["noise_m"], seed=spec["noise_seed"])
    n = len(seq) if spec.get("max_scans") is None else min(spec["max_scans"], len(seq))
    return seq, n


def bare_kiss_icp(spec: dict) -> dict:
    """KISS-ICP alone: ``KissICP.register_frame`` over the scans, read and cleaned as the pipeline does."""
    from kiss_icp.config.parser import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    seq, n = open_spec_sequence(spec)
    odom = KissICP(KISSConfig.model_validate(spec["kiss_config"]))
    rss0 = rss_mb()
    poses = np.empty((n, 4, 4))
    pose = np.eye(4)
    t0, c0 = time.perf_counter(), cpu_s()
    for i in range(n):
        points, stamps = seq[i]
        points = _finite(points)
        if len(points) >= spec["min_scan_points"]:  # the pipeline skips near-empty scans and holds the pose
            odom.register_frame(points, stamps if stamps.size == len(points) else np.array([]))
            pose = odom.last_pose
        poses[i] = pose
    wall, cpu = time.perf_counter() - t0, cpu_s() - c0
    np.save(spec["poses_out"], poses)
    return {"scans": n, "wall_s": wall, "cpu_s": cpu, "rss_start_mb": rss0, "peak_rss_mb": peak_rss_mb()}


def kiss_slam_worker(spec: dict) -> dict:
    """KISS-SLAM's own scan loop (``kiss_slam.pipeline.SlamPipeline._run_pipeline``), without its file outputs.

    Also returns its accepted loop closures (between local maps): the scans the two local maps start at and
    the measured T_query_ref, so the caller can check them against the reference.
    """
    from kiss_slam.config.config import KissSLAMConfig
    from kiss_slam.slam import KissSLAM

    seq, n = open_spec_sequence(spec)
    cfg = KissSLAMConfig.model_validate(spec["kiss_slam_config"])
    with contextlib.redirect_stdout(sys.stderr):  # it prints every closure attempt
        slam = KissSLAM(cfg)
        accepted: list[tuple[int, int, np.ndarray]] = []  # (ref id, query id, T_query_ref)
        compute = slam.closer.compute

        def recording_compute(*args):
            is_good, ref_id, query_id, constraint = out = compute(*args)
            if is_good:
                accepted.append((int(ref_id), int(query_id), np.asarray(constraint)))
            return out

        slam.closer.compute = recording_compute
        rss0 = rss_mb()
        t0, c0 = time.perf_counter(), cpu_s()
        for i in range(n):
            points, stamps = seq[i]
            slam.process_scan(_finite(points), stamps if stamps.size == len(points) else np.array([]))
        slam.generate_new_node()
        slam.local_map_graph.erase_last_local_map()
        poses, _ = slam.fine_grained_optimization()
        wall, cpu = time.perf_counter() - t0, cpu_s() - c0
    poses = np.asarray(poses)
    np.save(spec["poses_out"], poses)
    # scan index of each local map's key pose: poses = [I] + traj_0[1:] + traj_1[1:] + ...
    starts, s = {}, 0
    for local_map in slam.local_map_graph.local_maps():
        starts[int(local_map.id)] = s
        s += len(local_map.local_trajectory) - 1
    closures = [{"ref_scan": starts[a], "query_scan": starts[b], "T_query_ref": T.tolist()} for a, b, T in accepted]
    return {"scans": n, "wall_s": wall, "cpu_s": cpu, "rss_start_mb": rss0, "peak_rss_mb": peak_rss_mb(),
            "local_maps": len(starts), "closures": closures}


def main(spec_path: str, result_path: str) -> None:
    spec = json.loads(Path(spec_path).read_text())
    module, func = WORKERS[spec["worker"]].split(":")
    result = getattr(importlib.import_module(module), func)(spec)
    Path(result_path).write_text(json.dumps(result))


if __name__ == "__main__":
    main(*sys.argv[1:3])
