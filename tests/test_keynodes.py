"""Keynode clouds from the keynode's own scans (submaps), the recent-keynode exclusion, the shipped configs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pgat_slam.config import ConfigError, load_config
from pgat_slam.place.detectors import KeynodeDatabase
from pgat_slam.keynodes import KeynodeConfig, SubmapBuilder

REPO = Path(__file__).resolve().parents[1]


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[0, 3] = x
    return T


def test_submap_is_the_keynodes_own_scans_in_its_frame():
    """Scans 0.5 m apart each see one world point; keynode at scan 5 with 2 scans each side."""
    cfg = KeynodeConfig(cloud="submap", submap_scans=2, submap_m=10.0, cloud_range=100.0)
    builder = SubmapBuilder(cfg)
    landmark = np.array([20.0, 3.0, 1.0])  # world frame
    done = {}
    for i in range(10):
        pose = _pose(0.5 * i, 0.1 * i)
        seen = (np.linalg.inv(pose) @ np.append(landmark + [0, 0, 0.01 * i], 1))[:3][None]  # (1, 3), tagged by i
        done.update(dict(builder.add_scan(pose, seen)))
        if i == 5:
            past = builder.keynode_cloud(0)
            key = pose
    assert past.shape == (3, 3)  # scans 3, 4, 5: the past half and the keynode scan
    full = done[0]
    assert full.shape == (5, 3)  # scans 3..7: two more once they arrived
    world = full @ key[:3, :3].T + key[:3, 3]  # back to the world: the landmark each time
    np.testing.assert_allclose(world[:, :2], np.tile(landmark[:2], (5, 1)), atol=1e-9)
    np.testing.assert_allclose(np.sort(world[:, 2] - 1.0), 0.01 * np.arange(3, 8), atol=1e-9)


def test_submap_stops_at_submap_m_and_crops():
    cfg = KeynodeConfig(cloud="submap", submap_scans=10, submap_m=1.0, cloud_range=5.0)
    builder = SubmapBuilder(cfg)
    point = np.array([[1.0, 0.0, 0.0], [50.0, 0.0, 0.0]])  # the far one is beyond cloud_range
    done = {}
    for i in range(8):
        done.update(dict(builder.add_scan(_pose(0.4 * i), point)))
        if i == 4:
            assert len(builder.keynode_cloud(0)) == 3  # scans 2, 3, 4 lie within 1 m of travel
    assert len(done[0]) == 5  # and scans 5, 6 after it; 7 is 1.2 m on


def test_recent_keynodes_excluded_by_time_and_count_as_well_as_travel():
    db = KeynodeDatabase()
    for k in range(30):  # jittery odometry: 2 m of "travel" per keynode, one keynode per second
        db.add(k, _pose(2.0 * k), float(k), np.zeros(4), np.zeros((2, 2)), np.zeros((1, 3)))
    assert db.eligible(29, 10.0) == 25  # travel alone: keynodes 0..24
    assert db.eligible(29, 10.0, exclude_recent_s=15.0) == 15  # timestamps 0..14
    assert db.eligible(29, 10.0, exclude_recent_keynodes=20) == 10
    assert db.eligible(29, 0.0) == 29  # never the query itself


def test_overlapping_submaps_are_refused():
    with pytest.raises(ConfigError, match="exclude_recent_keynodes"):
        load_config(None, keynodes={"cloud": "submap", "submap_scans": 10}, detector={"exclude_recent_keynodes": 20})


@pytest.mark.parametrize("name", ["livox_handheld.yaml", "ouster_keyframes.yaml"])
def test_shipped_configs_load_and_use_own_scans(name):
    cfg = load_config(REPO / "configs" / name)
    assert cfg.keynodes.cloud in ("scan", "submap")  # never a crop of the odometry's local map
    assert cfg.consistency.enabled
