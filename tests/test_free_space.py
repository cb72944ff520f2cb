"""The free-space check: a pose that puts one scan's points where the other scan saw empty space is caught, and
so is a step too long as well as one too short; what a scan did not see is never held against a pose."""

import numpy as np

from pgat_slam.odometry.odometry import free_space_share, range_image


def _street(x0: float, x1: float, spacing: float = 0.1) -> np.ndarray:
    """Trees (square columns 0.3 m wide, 4 m tall) scattered either side of a clear road along the x axis, from
    x0 to x1 (world frame): no wall that a step along the road could slide on."""
    rng = np.random.default_rng(0)
    z = np.arange(-1.0, 3.0, spacing)
    trees = rng.uniform([x0, -15.0], [x1, 15.0], size=(2 * int(x1 - x0), 2))
    trees = trees[np.abs(trees[:, 1]) > 2.0]
    side = np.arange(0.0, 0.3, spacing)
    ring = np.r_[np.c_[side, 0 * side], np.c_[side, 0 * side + 0.3], np.c_[0 * side, side], np.c_[0 * side + 0.3, side]]
    return np.vstack([np.c_[np.repeat(ring + t, len(z), axis=0), np.tile(z, len(ring))] for t in trees])


def _scan(world: np.ndarray, x: float, reach: float = 30.0) -> np.ndarray:
    """What a sensor at (x, 0, 0) sees of ``world`` within ``reach``, in its own frame: the nearest point in each
    direction (0.25 deg cells), as a LiDAR's first return."""
    local = world - [x, 0.0, 0.0]
    local = local[np.linalg.norm(local, axis=1) < reach]
    r = np.linalg.norm(local, axis=1)
    cell = np.floor(4 * np.degrees(np.arctan2(local[:, 1], local[:, 0]))).astype(int) * 10000 + \
        np.floor(4 * np.degrees(np.arcsin(local[:, 2] / r))).astype(int)
    order = np.lexsort((r, cell))
    first = order[np.r_[True, cell[order][1:] != cell[order][:-1]]]
    return local[first]


def _shift(points: np.ndarray, dx: float) -> np.ndarray:
    return points + [dx, 0.0, 0.0]


def test_the_right_step_has_no_conflict_and_a_wrong_one_has():
    world = _street(-40.0, 80.0)
    previous, current = _scan(world, 0.0), _scan(world, 10.0)  # the sensor moved 10 m along the street
    image = range_image(previous)
    right = free_space_share(image, _shift(current, 10.0))  # the current scan placed in the previous frame
    stuck = free_space_share(image, _shift(current, 1.0))  # a registration that stayed near the previous pose
    assert right < 0.02
    assert stuck > 0.1


def test_a_step_too_long_shows_in_the_other_direction():
    world = _street(-40.0, 80.0)
    previous, current = _scan(world, 0.0), _scan(world, 10.0)
    overshoot = 16.0
    # the previous scan placed in the current scan's frame by the inverse of the overshooting step
    back = free_space_share(range_image(current), _shift(previous, -overshoot))
    right = free_space_share(range_image(current), _shift(previous, -10.0))
    assert right < 0.02 < 0.1 < back


def test_what_the_scan_did_not_see_is_not_judged():
    previous = _scan(_street(-40.0, 80.0), 0.0)
    previous = previous[previous[:, 1] > 0]  # it saw only the left side
    image = range_image(previous)
    right_side = np.c_[np.linspace(2, 20, 50), np.full(50, -2.0), np.zeros(50)]  # in front of nothing it saw
    assert np.isnan(free_space_share(image, right_side))  # no evidence either way, not a clean pose
    assert np.isnan(free_space_share(image, np.empty((0, 3))))


def test_the_odometry_drops_a_candidate_that_contradicts_the_previous_scan():
    from pgat_slam.odometry.odometry import Odometry

    world = _street(-40.0, 80.0)
    odo = Odometry()
    odo._prev_points = _scan(world, 0.0)
    current = _scan(world, 10.0)

    def at(x):
        pose = np.eye(4)
        pose[0, 3] = x
        return pose

    candidates = [("stuck", at(1.0)), ("right", at(10.0)), ("overshoot", at(16.0)), ("nowhere", at(300.0))]
    kept, shares = odo._free_of_conflict(candidates, current, np.eye(4), lambda c: c[1])
    assert [c[0] for c in kept] == ["right", "nowhere"]  # a pose that cannot be judged is left to the map fit
    assert shares[1] < 0.02 < 0.1 < min(shares[0], shares[2]) and np.isnan(shares[3])
    odo.config.health.free_space_margin = None  # off: every candidate stays
    assert odo._free_of_conflict(candidates, current, np.eye(4), lambda c: c[1])[0] == candidates


def test_a_low_overlap_is_excused_only_without_a_free_space_conflict(monkeypatch):
    """After a gap with no scan time to say so, a right pose overlaps the previous scan little and is not a failure
    because it keeps to the previous scan's free space (test_odometry_priors); the same low overlap under a pose
    that contradicts it is a failure, reported as such, and the recovery keeps the candidate that does not."""
    import test_odometry_priors as priors

    world = priors.scene(2)
    cfg = priors.OdometryConfig()
    cfg.data.max_range, cfg.data.deskew = 30.0, False
    cfg.mapping.voxel_size = 0.5
    cfg.priors.mode = "always"
    odo = priors.Odometry(cfg)
    monkeypatch.setattr(odo, "_is_gap", lambda dt: False)  # no time gap excuses the last scan
    real = odo._free_space_conflict
    first = {}

    def conflict(source, last_pose):  # as measured, except that the last scan's first registration contradicts it
        measured = real(source, last_pose)
        if measured is None or odo.health.scans < 7:
            return measured
        return lambda pose: 0.9 if pose is first.get("pose") else measured(pose)

    monkeypatch.setattr(odo, "_free_space_conflict", conflict)
    times = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 15.0]
    truth = np.stack([priors.pose(3.0 * t) for t in times])
    est = []
    for k, (t, T) in enumerate(zip(times, truth)):
        if k == len(times) - 1:
            register = odo._register_from_priors

            def marked(*args):
                prior, pose = register(*args)
                first["pose"] = pose
                return prior, pose
            monkeypatch.setattr(odo, "_register_from_priors", marked)
        est.append(odo.register(priors.scan(world, T, max_range=30.0), time=t))
    records = odo.health.records
    assert [r.scan for r in records] == [7] and "free-space conflict" in records[0].why, records
    assert records[0].recovered, records
    step = np.linalg.inv(est[-2]) @ est[-1]
    assert abs(step[0, 3] - 27.0) < 0.5
