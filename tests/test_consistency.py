"""PCM on synthetic closures: a drifting odometry around a loop, true closures, outliers, a false group."""

from __future__ import annotations

import numpy as np
import pytest

from pgat_slam.verification.consistency import Closure, ConsistencyChecker, ConsistencyConfig

N = 120  # keynodes, 1 m apart on a circle of 100 m circumference: 100..119 revisit 0..19


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = x, y
    return T


def truth() -> list[np.ndarray]:
    r = 100 / (2 * np.pi)
    return [pose(r * np.sin(a), r * (1 - np.cos(a)), a) for a in 2 * np.pi * np.arange(N) / 100]


def checker(rng: np.random.Generator, config: ConsistencyConfig | None = None) -> tuple[ConsistencyChecker, list]:
    """A checker fed with the odometry of ``truth()`` drifting by 0.03 deg and 0.5 cm per metre."""
    gt = truth()
    c = ConsistencyChecker(config or ConsistencyConfig())
    c.add_keynode(np.eye(4))
    for a, b in zip(gt[:-1], gt[1:]):
        step = np.linalg.inv(a) @ b @ pose(0.005, rng.normal(0, 0.002), np.radians(0.03))
        c.add_keynode(step)
    return c, gt


def true_closure(gt, q: int, m: int, rng, noise: float = 0.05) -> Closure:
    T = np.linalg.inv(gt[m]) @ gt[q] @ pose(rng.normal(0, noise), rng.normal(0, noise), rng.normal(0, 0.003))
    return Closure(("true", q, m), q, m, T)


def test_odometry_chain_and_identity_cycle():
    rng = np.random.default_rng(0)
    c, gt = checker(rng)
    assert len(c.odometry) == N and c.travel[-1] == pytest.approx(N - 1, rel=0.01)
    a, b = true_closure(gt, 105, 5, rng, 0), true_closure(gt, 108, 8, rng, 0)
    assert c.pair_distance(a, b) < 1.0  # a few metres of drift-free legs: the cycle closes
    assert c.unary_distance(a) < c.bound  # 100 m of travel: the drift is within the bound


def test_consistent_group_kept_outliers_rejected():
    rng = np.random.default_rng(1)
    c, gt = checker(rng)
    committed, statuses = [], {}
    for q in range(100, N):
        m = q - 100
        for cl in [true_closure(gt, q, m, rng)]:
            status, now = c.add(cl)
            statuses[cl.key] = status
            committed += now
        if q % 3 == 0:  # an outlier: the right place, the pose 1.5-3 m off
            off = rng.uniform(1.5, 3.0) * np.array([np.cos(q), np.sin(q)])
            bad = Closure(("bad", q, m + 2), q, m + 2, np.linalg.inv(gt[m + 2]) @ gt[q] @ pose(*off, 0.0))
            status, now = c.add(bad)
            statuses[bad.key] = status
            committed += now
    keys = [cl.key for cl in committed]
    assert all(k[0] == "true" for k in keys), keys
    assert len(keys) == N - 100  # every true closure, the first one once the second supported it
    assert all(statuses[k] != "committed" for k in statuses if k[0] == "bad")
    assert statuses[("true", 100, 0)] == "pending"  # the first, lone closure waits


def test_mutually_consistent_false_group_is_rejected():
    """Closures that put the revisit 20 m off agree with each other but not with the odometry."""
    rng = np.random.default_rng(2)
    c, gt = checker(rng)
    W = pose(20.0, -5.0, np.radians(10))  # one wrong placement of the query segment
    group = [Closure(("false", q, q - 100), q, q - 100, np.linalg.inv(gt[q - 100]) @ W @ gt[q])
             for q in range(100, 110)]
    assert c.pair_distance(group[0], group[5]) < c.bound  # they agree with each other ...
    for cl in group:
        status, now = c.add(cl)
        assert status == "inconsistent with odometry" and not now  # ... but never enter the graph
    assert not c.committed and not c.pending


def test_lone_closure_waits_and_min_support_one_does_not():
    rng = np.random.default_rng(3)
    c, gt = checker(rng)
    assert c.add(true_closure(gt, 110, 10, rng)) == ("pending", [])
    status, now = c.add(true_closure(gt, 112, 12, rng))
    assert status == "committed" and [cl.key for cl in now] == [("true", 110, 10), ("true", 112, 12)]
    c1, gt = checker(rng, ConsistencyConfig(min_support=1))
    assert c1.add(true_closure(gt, 110, 10, rng))[0] == "committed"


def test_inconsistent_with_committed_is_dropped():
    rng = np.random.default_rng(4)
    c, gt = checker(rng)
    c.add(true_closure(gt, 110, 10, rng))
    c.add(true_closure(gt, 111, 11, rng))
    bad = Closure("bad", 113, 13, np.linalg.inv(gt[13]) @ gt[113] @ pose(2.0, 0.0, np.radians(4)))
    assert c.add(bad) == ("inconsistent with committed closures", [])


def test_disabled_commits_everything():
    rng = np.random.default_rng(5)
    c, gt = checker(rng, ConsistencyConfig(enabled=False))
    far = Closure("far", 110, 10, pose(50.0, 0.0, 0.0))
    assert c.add(far) == ("committed", [far])


def test_state_round_trips_through_arrays():
    rng = np.random.default_rng(6)
    c, gt = checker(rng)
    c.add(true_closure(gt, 110, 10, rng))  # pending
    c.add(Closure(7, 115, 15, np.linalg.inv(gt[15]) @ gt[115]))  # commits both
    c.add(Closure(8, 100, 3, np.linalg.inv(gt[3]) @ gt[100] @ pose(0.0, 0.0, np.radians(0.1))))
    c.committed[0].key = 5  # int keys for storage
    back = ConsistencyChecker.from_arrays(c.config, c.to_arrays())
    np.testing.assert_allclose(np.asarray(back.odometry), np.asarray(c.odometry))
    assert [x.key for x in back.committed] == [x.key for x in c.committed]
    assert [x.key for x in back.pending] == [x.key for x in c.pending]
    assert back.unary_distance(back.committed[1]) == pytest.approx(c.unary_distance(c.committed[1]))


def test_support_must_come_from_distinct_keynodes():
    """Two closures to one match keynode are not support for each other (they agree whenever that keynode's
    cloud aliases): with distinct_support they wait, and a later pair to distinct keynodes that contradicts them
    through the odometry is committed instead; without it the first pair is committed and the second refused."""
    rng = np.random.default_rng(4)
    c, gt = checker(rng)
    # the first pair: both queries register to keynode 0, 2.5 m and 3 deg off in the same way (an alias)
    alias = pose(2.5, 0.5, np.radians(3.0))
    same_match = [Closure(("alias", q), q, 0, np.linalg.inv(gt[0]) @ gt[q] @ alias) for q in (100, 101)]
    distinct = [true_closure(gt, q, q - 100, rng, 0.01) for q in (102, 103)]
    assert c.consistent(*same_match) and c.consistent(*distinct) and not c.consistent(same_match[1], distinct[0])

    statuses = [c.add(cl)[0] for cl in same_match + distinct]
    assert statuses == ["pending", "pending", "pending", "committed"]
    assert [cl.key for cl in c.committed] == [cl.key for cl in distinct]

    plain, _ = checker(np.random.default_rng(4), ConsistencyConfig(distinct_support=False))
    statuses = [plain.add(cl)[0] for cl in same_match + distinct]
    assert statuses[:2] == ["pending", "committed"] and set(statuses[2:]) == {"inconsistent with committed closures"}


def test_the_chi_square_bound_is_scipys():
    from scipy.stats import chi2

    from pgat_slam.verification.consistency import _chi2_bound

    for p in (0.5, 0.9, 0.99, 0.999):
        for dof in (2, 3, 6):
            assert _chi2_bound(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-9)
