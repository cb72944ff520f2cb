import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pgat_slam.metrics import (
    pose_difference,
    detection_stats,
    reference_revisits,
    relative_pose_error,
    trajectory_metrics,
)


def smooth_path(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) random smooth planar-ish path, ~1 m steps."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.05, n))
    step = rng.uniform(0.5, 1.5, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    poses[:, :3, 3] = np.cumsum(
        np.stack([step * np.cos(yaw), step * np.sin(yaw), rng.normal(0, 0.05, n)], 1), 0
    )
    return poses


def drifted(gt: np.ndarray, seed: int = 1, sigma: float = 0.01) -> np.ndarray:
    """Odometry-like estimate: noisy relative motions, then a rigid offset of the whole trajectory."""
    rng = np.random.default_rng(seed)
    est = [gt[0]]
    for a, b in zip(gt[:-1], gt[1:], strict=True):
        noise = np.eye(4)
        noise[:3, :3] = Rotation.from_rotvec(rng.normal(0, sigma, 3)).as_matrix()
        noise[:3, 3] = rng.normal(0, 3 * sigma, 3)
        est.append(est[-1] @ np.linalg.inv(a) @ b @ noise)
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.2, 1.0]).as_matrix()
    offset[:3, 3] = [5.0, -3.0, 2.0]
    return offset @ np.array(est)


def test_perfect_estimate_up_to_rigid_offset_has_zero_error():
    gt = smooth_path(200)
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("z", 0.7).as_matrix()
    offset[:3, 3] = [10, 3, 1]
    m = trajectory_metrics(gt, offset @ gt)
    assert m["ate_m"] < 1e-4 and m["are_deg"] < 1e-3
    assert m["rpe_trans_m"] < 1e-9 and m["rpe_rot_deg"] < 1e-6
    assert m["rpe_trans_pct"] == pytest.approx(0.0, abs=1e-4)  # 200 m: KITTI segments exist


def test_short_trajectory_has_no_kitti_error_but_short_rpe():
    gt = smooth_path(60)  # ~60 m, below the 100 m KITTI segments
    m = trajectory_metrics(gt, drifted(gt))
    assert m["length_m"] < 100
    assert m["rpe_trans_pct"] is None and m["rpe_rot_deg_per_m"] is None
    assert m["rpe_trans_m"] > 0 and m["rpe_pairs"] > 0
    too_short = relative_pose_error(gt[:5], drifted(gt[:5]), delta_m=10.0)
    assert np.isnan(too_short[0]) and too_short[2] == 0


def test_rpe_scales_with_drift():
    gt = smooth_path(150)
    small = relative_pose_error(gt, drifted(gt, sigma=0.002))[0]
    large = relative_pose_error(gt, drifted(gt, sigma=0.02))[0]
    assert 5 < large / small < 20


def test_bad_input_is_rejected():
    gt = smooth_path(50)
    with pytest.raises(ValueError, match="50 poses but the estimate has 40"):
        trajectory_metrics(gt, gt[:40])
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        trajectory_metrics(gt[:, :3], gt)
    bad = gt.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        trajectory_metrics(gt, bad)


@pytest.mark.parametrize("n", [60, 300])
def test_agrees_with_evo(n):
    evo = pytest.importorskip("evo", reason="evo not installed (pip install evo; it is in the test extra)")
    from evo.core import metrics as em
    from evo.core.trajectory import PosePath3D

    assert evo
    gt = smooth_path(n, seed=n)
    est = drifted(gt, seed=n + 1)
    ours = trajectory_metrics(gt, est, rpe_delta_m=10.0)

    ref, aligned = PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))
    aligned.align(ref, correct_scale=False)
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, aligned))
    assert ours["ate_m"] == pytest.approx(ape.get_statistic(em.StatisticsType.rmse), rel=1e-5)
    ape_rot = em.APE(em.PoseRelation.rotation_angle_deg)
    ape_rot.process_data((ref, aligned))
    assert ours["are_deg"] == pytest.approx(ape_rot.get_statistic(em.StatisticsType.rmse), rel=1e-5)

    for relation, key in [
        (em.PoseRelation.translation_part, "rpe_trans_m"),
        (em.PoseRelation.rotation_angle_deg, "rpe_rot_deg"),
    ]:
        rpe = em.RPE(
            relation, delta=10.0, delta_unit=em.Unit.meters, all_pairs=True, pairs_from_reference=True
        )
        rpe.process_data((PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))))
        assert ours[key] == pytest.approx(rpe.get_statistic(em.StatisticsType.rmse), rel=1e-9)
        assert ours["rpe_pairs"] == len(rpe.E)


def loop_path() -> np.ndarray:
    """(80, 3): out along x for 40 m, back along a line 2 m to the side."""
    out = np.stack([np.arange(40.0), np.zeros(40), np.zeros(40)], 1)
    back = np.stack([np.arange(39.0, -1.0, -1.0), np.full(40, 2.0), np.zeros(40)], 1)
    return np.concatenate([out, back])


def test_reference_revisits():
    pos = loop_path()
    revisits = reference_revisits(pos, radius=5.0, min_gap_m=30.0)
    # the return leg is a revisit once it is 30 m of travel past the matching outbound node
    assert min(revisits) > 40 and max(revisits) == 79
    assert 0 not in revisits and all(k >= 40 for k in revisits)
    assert reference_revisits(pos, radius=5.0, min_gap_m=1000.0) == set()


def test_detection_stats():
    pos = loop_path()
    revisits = reference_revisits(pos, radius=5.0, min_gap_m=30.0)
    stats = detection_stats([(79, 0), (70, 9), (60, 0)], pos, radius=5.0, min_gap_m=30.0)
    assert stats["accepted"] == 3 and stats["true"] == 2 and stats["false"] == 1
    assert stats["precision"] == pytest.approx(2 / 3)
    assert stats["recall"] == pytest.approx(2 / len(revisits))
    empty = detection_stats([], pos)
    assert empty["precision"] is None and empty["recall"] == 0.0
    with pytest.raises(ValueError, match="outside"):
        detection_stats([(0, 99)], pos)


def test_pose_difference_by_hand():
    a = np.eye(4)
    a[:3, 3] = [10.0, 0.0, 0.0]
    b = np.eye(4)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    b[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    b[:3, 3] = [10.0, 4.0, 3.0]
    m, deg = pose_difference(a, b)
    assert m == pytest.approx(5.0) and deg == pytest.approx(30.0)
    assert pose_difference(b, b) == pytest.approx((0.0, 0.0), abs=1e-6)
