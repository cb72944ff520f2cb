"""The odometry in a child process: the same poses as in this process, errors and the child's death raised here."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from pgat_slam.io.datasets import open_sequence
from pgat_slam.odometry.odometry import OdometryConfig
from pgat_slam.odometry.process import InlineOdometry, OdometryProcess, open_odometry

from conftest import sim_config, write_subsequence


@pytest.fixture(scope="module")
def short_seq(tiny_sequence, tmp_path_factory):
    return write_subsequence(tiny_sequence, tmp_path_factory.mktemp("odoproc") / "seq", 25)


def _config() -> OdometryConfig:
    cfg = sim_config().odometry
    cfg.deterministic = True  # one thread: reruns give the same bits
    return cfg


def test_poses_and_health_are_the_same_in_a_child_process(short_seq):
    seq = open_sequence(short_seq)
    scans = [seq[i] for i in range(25)]
    here, child = InlineOdometry(_config()), OdometryProcess(_config())
    try:
        for points, stamps in scans:  # all handed over before the first pose is taken
            child.submit(points, stamps, None)
        for points, stamps in scans:
            here.submit(points, stamps, None)
            pose, seconds, health = here.result()
            pose_child, seconds_child, health_child = child.result()
            assert np.array_equal(pose, pose_child) and seconds_child > 0
            assert health_child.as_dict() == health.as_dict()
    finally:
        child.close()


def test_an_error_in_the_child_is_raised_here():
    """The child's own exception, type and message, not a report that the child died."""
    child = OdometryProcess(_config())
    try:
        child.submit("not points", np.array([]), None)
        with pytest.raises(ValueError, match="could not convert string to float"):
            child.result()
    finally:
        child.close()


def test_the_childs_death_is_raised_here(short_seq):
    child = OdometryProcess(_config())
    try:
        os.kill(child._process.pid, signal.SIGKILL)
        child.submit(*open_sequence(short_seq)[0], None)
        with pytest.raises(RuntimeError, match="odometry process ended unexpectedly"):
            child.result()
    finally:
        child.close()


def test_auto_runs_here_when_the_local_map_is_needed_or_the_run_is_short():
    from pgat_slam.odometry.process import AUTO_CHILD_MIN_SCANS

    cfg = _config()
    assert isinstance(open_odometry(cfg, None, local_map=True), InlineOdometry)
    assert isinstance(open_odometry(cfg, None, local_map=False, scans=AUTO_CHILD_MIN_SCANS - 1), InlineOdometry)
    if len(os.sched_getaffinity(0)) > 1:
        child = open_odometry(cfg, None, local_map=False, scans=AUTO_CHILD_MIN_SCANS)
        assert isinstance(child, OdometryProcess)
        child.close()
    cfg.process = "same"
    assert isinstance(open_odometry(cfg, None, local_map=False), InlineOdometry)
    cfg.process = "child"
    with pytest.raises(ValueError, match="local_map"):
        open_odometry(cfg, None, local_map=True)
