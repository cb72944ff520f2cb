"""False loop factors against the back end: a synthetic two-lap drive with drifting odometry."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.robustness import INJECTED, Recording, ate, false_closures, markdown, replay, robustness_table
from pgat_slam.graph import GraphConfig
from pgat_slam.types import LoopClosure, Verification
from pipelines.slam import FrontEnd


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = x, y
    return T


def two_laps(seed: int = 0, spacing: float = 10.0) -> tuple[Recording, list[LoopClosure]]:
    """Two laps of a 200 m x 100 m block, one keynode (= one scan) every 10 m; odometry with a yaw bias;
    a true closure from every third keynode of lap 2 to the same place in lap 1."""
    rng = np.random.default_rng(seed)
    corners = np.array([[0, 0], [200, 0], [200, 100], [0, 100], [0, 0]], dtype=float)
    lap = []
    for a, b in zip(corners[:-1], corners[1:]):
        steps = int(np.linalg.norm(b - a) / spacing)
        yaw = np.arctan2(*(b - a)[::-1])
        lap += [_pose(*(a + (b - a) * s / steps), yaw) for s in range(steps)]
    reference = np.array(lap + lap)  # (K, 4, 4)
    odom = [reference[0]]
    for a, b in zip(reference[:-1], reference[1:]):
        step = np.linalg.inv(a) @ b
        noise = _pose(*rng.normal(0, 0.05, 2), np.radians(0.4) + rng.normal(0, np.radians(0.05)))
        odom.append(odom[-1] @ step @ noise)
    k = len(lap)
    front = FrontEnd(odom_poses=odom, scan_keynode=list(range(2 * k)), keynode_scans=list(range(2 * k)))
    info = np.diag([0.02**-2] * 3 + [0.2**-2] * 3)
    closures = []
    for q in range(k + 1, 2 * k, 3):
        T = np.linalg.inv(reference[q - k]) @ reference[q] @ _pose(*rng.normal(0, 0.05, 2), rng.normal(0, 0.005))
        closures.append(LoopClosure(q, q - k, T, info, 1.0, "descriptor", Verification(True, "accepted", T)))
    return Recording(front, reference, closures), closures


def test_false_closures_join_far_places():
    rec, _ = two_laps()
    info = np.eye(6)
    fake = false_closures(rec.keynode_reference, 12, np.random.default_rng(1), info, min_separation=50.0)
    pos = rec.keynode_reference
    assert len({(c.query_id, c.match_id) for c in fake}) == 12
    for c in fake:
        assert c.match_id < c.query_id and np.linalg.norm(pos[c.query_id] - pos[c.match_id]) > 50
        assert np.linalg.norm(c.T_match_query[:3, 3]) < 3 and c.detector == INJECTED and not rec.is_true(c)
    with pytest.raises(ValueError, match="apart"):
        false_closures(rec.keynode_reference, 12, np.random.default_rng(1), info, min_separation=1e4)


def test_gnc_rejects_injected_factors_and_keeps_the_map():
    rec, closures = two_laps()
    odometry_only = replay(rec.front, [], GraphConfig())
    rows = {r["variant"]: r for r in robustness_table(rec, fraction=0.2, seed=0)}
    default, plain = rows["robust+gnc"], rows["plain"]
    assert default["closures_true"] == len(closures) == 20 and default["injected"] == 4
    assert default["rejected_injected"] == 4 and default["survived_injected"] == 0
    assert default["rejected_by_gnc"] == 4  # no true closure lost
    assert default["ate_clean_m"] < 0.2 * ate(rec, odometry_only)  # the closures do fix the drift
    assert default["ratio"] < 1.1
    assert plain["survived_injected"] == 4 and plain["ratio"] > 2  # without robustness the map breaks
    assert rows["robust"]["ratio"] > default["ratio"]
    table = markdown(list(rows.values()), "two laps")
    assert table.count("\n| ") == 4 and "| robust+gnc | 4 | 4 (4) | 0 |" in table
