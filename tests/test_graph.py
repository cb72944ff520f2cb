import gtsam
import numpy as np
import pytest

from pgat_slam.graph import GraphConfig, PoseGraph, X, loop_factor
from pgat_slam.types import LoopClosure, Verification


def _pose(x, y, yaw):
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def _circle(n=60, radius=80.0):
    return [_pose(radius * np.cos(a), radius * np.sin(a), a + np.pi / 2) for a in 2 * np.pi * np.arange(n) / n]


def _drifted(gt, bias=(0.05, 0.02, 0.003)):
    odo = [gt[0]]
    for a, b in zip(gt[:-1], gt[1:]):
        odo.append(odo[-1] @ np.linalg.inv(a) @ b @ _pose(*bias))
    return odo


def _closure(gt, q, m):
    return LoopClosure(q, m, np.linalg.inv(gt[m]) @ gt[q], np.eye(6), 1.0, "test", Verification(True, "accepted", np.eye(4)))


def _ate(graph, gt):
    return float(np.sqrt(np.mean([np.sum((graph.pose(k)[:3, 3] - gt[k][:3, 3]) ** 2) for k in range(len(gt))])))


def test_loop_closures_remove_most_drift_and_gnc_rejects_an_outlier():
    gt = _circle()
    graph = PoseGraph(GraphConfig())
    for k, pose in enumerate(_drifted(gt)):
        graph.add_keynode(k, pose)
    drift = _ate(graph, gt)
    graph.add_loop_closures([_closure(gt, len(gt) - 1 - j, j) for j in range(3)])
    closed = _ate(graph, gt)
    assert closed < 0.3 * drift
    wrong = LoopClosure(30, 5, _pose(2.0, 0.0, 0.2), np.eye(6), 1.0, "test", Verification(True, "accepted", np.eye(4)))
    graph.add_loop_closures([wrong])
    rejected = graph.finalize()
    assert [(c.query_id, c.match_id) for c in rejected] == [(30, 5)]
    assert _ate(graph, gt) < 1.1 * closed
    assert (30, 5) not in [(c.query_id, c.match_id) for c in graph.loop_closures]


def test_without_gnc_an_outlier_bends_the_map():
    gt = _circle()
    results = {}
    for gnc in (False, True):
        graph = PoseGraph(GraphConfig(gnc=gnc, robust_kernel="none"))
        for k, pose in enumerate(_drifted(gt)):
            graph.add_keynode(k, pose)
        graph.add_loop_closures([_closure(gt, len(gt) - 1 - j, j) for j in range(3)])
        graph.add_loop_closures([LoopClosure(30, 5, np.eye(4), np.eye(6), 1.0, "t", Verification(True, "a", np.eye(4)))])
        graph.finalize()
        results[gnc] = _ate(graph, gt)
    assert results[False] > 3 * results[True]


def test_loop_factor_is_robust_and_oriented_match_to_query():
    cfg = GraphConfig()
    f = loop_factor(cfg, _closure(_circle(), 10, 2))
    assert f.keys() == [X(2), X(10)]
    assert isinstance(f.noiseModel(), gtsam.noiseModel.Robust)
    assert not isinstance(loop_factor(cfg, _closure(_circle(), 10, 2), robust=False).noiseModel(), gtsam.noiseModel.Robust)


def test_odometry_sigmas_grow_with_distance():
    from pgat_slam.graph import odometry_noise

    near = odometry_noise(GraphConfig(), 1.0).sigmas()
    far = odometry_noise(GraphConfig(), 50.0).sigmas()
    assert np.all(far > near)
    with pytest.raises(Exception):
        GraphConfig(robust_kernel="tukeyy")


def test_huber_is_not_trapped_by_a_long_drift_where_cauchy_is():
    """Why Huber is the iSAM2 default: after a long drift the first closures have huge residuals;
    Cauchy's vanishing influence leaves most of the drift in place, Huber's bounded one does not."""
    n = 100
    gt = _circle(n, radius=150.0)
    odo = _drifted(gt, bias=(0.05, 0.02, 0.002))
    ate = {}
    for kernel in ("huber", "cauchy"):
        graph = PoseGraph(GraphConfig(robust_kernel=kernel, gnc=False))
        for k, pose in enumerate(odo):
            graph.add_keynode(k, pose)
        graph.add_loop_closures([_closure(gt, n - 1 - j, j) for j in range(3)])
        ate[kernel] = _ate(graph, gt)
    assert ate["huber"] < 0.5 * ate["cauchy"]


def test_single_poses_equal_the_full_estimate_after_every_update():
    """PoseGraph reads one keynode's pose from iSAM2 (calculateEstimatePose3) instead of converting the whole
    estimate after every keynode: the same values, bit for bit, as calculateEstimate() and poses(), also right
    after loop closures; the initial guesses built from them give the same graph as before."""
    gt = _circle(40)
    graph = PoseGraph(GraphConfig())
    for k, pose in enumerate(_drifted(gt)):
        graph.add_keynode(k, pose)
        if k in (30, 39):
            graph.add_loop_closures([_closure(gt, k, k - 30)])
        full = graph._isam.calculateEstimate()
        for i in {0, k // 2, k}:
            np.testing.assert_array_equal(graph.pose(i), full.atPose3(X(i)).matrix())
    poses = graph.poses()
    full = graph._isam.calculateEstimate()
    assert all(np.array_equal(poses[i], full.atPose3(X(i)).matrix()) for i in range(len(gt)))
    graph.finalize()  # GNC's result replaces iSAM2's as the estimate
    assert graph.pose(5).shape == (4, 4) and np.isfinite(graph.pose(5)).all()
