"""ICP verification of loop candidates and the information matrix, on raycast street scans."""

from __future__ import annotations

import time

import gtsam
import numpy as np
import pytest
from test_descriptors import raycast, sensor_pose, street_scene

from pgat_slam.types import Verification
from pgat_slam.verification.verify import (
    VerificationConfig,
    bev_translation,
    information_from_icp,
    verify,
    voxel_overlap,
)


@pytest.fixture(scope="module")
def street():
    return street_scene(0)


@pytest.fixture(scope="module")
def match_cloud(street) -> np.ndarray:
    return raycast(street, 0, 0, 0)


def relative_pose(query: tuple[float, float, float], match: tuple[float, float, float] = (0, 0, 0)) -> np.ndarray:
    return np.linalg.inv(sensor_pose(*match)) @ sensor_pose(*query)


def pose_error(T_true: np.ndarray, T_est: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two poses."""
    E = np.linalg.inv(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("query", [(4.0, 1.0, np.radians(170)), (6.0, -1.0, np.radians(30)), (12.0, 1.0, np.pi)])
def test_accepts_true_pair_and_recovers_pose(street, match_cloud, query):
    v = verify(raycast(street, *query), match_cloud)
    assert isinstance(v, Verification)
    assert v.accepted, v.reason
    assert v.reason == "accepted"
    t_err, r_err = pose_error(relative_pose(query), v.T_match_query)
    assert t_err < 0.2 and r_err < 1.0, (t_err, r_err)
    assert v.fitness >= 0.5 and v.inlier_rmse <= 0.3 and v.overlap >= 0.4
    assert abs(np.angle(np.exp(1j * (v.yaw_init - query[2])))) < np.radians(10)


def test_yaw_guess_is_used(street, match_cloud):
    query = (5.0, 0.5, np.radians(-100))
    v = verify(raycast(street, *query), match_cloud, yaw_guess=np.radians(-97))
    assert v.accepted, v.reason
    assert v.yaw_init == pytest.approx(np.radians(-97))
    assert pose_error(relative_pose(query), v.T_match_query)[0] < 0.2
    # With scancontext_yaw a yaw guess 90 deg off is the only hypothesis, so ICP cannot recover and the
    # pair is rejected; auto also tries the Scan Context shifts and recovers.
    guess_only = VerificationConfig(initial_alignment="scancontext_yaw")
    assert not verify(raycast(street, *query), match_cloud, guess_only, yaw_guess=np.radians(-10)).accepted
    v = verify(raycast(street, *query), match_cloud, yaw_guess=np.radians(-10))
    assert v.accepted and pose_error(relative_pose(query), v.T_match_query)[0] < 0.2


def test_opposite_yaw_hypothesis(street, match_cloud):
    query = (4.0, 1.0, np.radians(170))
    wrong_way = np.radians(-10)  # a guess pointing the other way
    guess_only = VerificationConfig(initial_alignment="scancontext_yaw")
    assert not verify(raycast(street, *query), match_cloud, guess_only, yaw_guess=wrong_way).accepted
    v = verify(raycast(street, *query), match_cloud, guess_only.model_copy(update={"try_opposite_yaw": True}),
               yaw_guess=wrong_way)
    assert v.accepted, v.reason
    assert pose_error(relative_pose(query), v.T_match_query)[0] < 0.2


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_rejects_different_places(match_cloud, seed):
    v = verify(raycast(street_scene(seed), 0, 0, 0.3), match_cloud)
    assert not v.accepted
    assert v.reason.startswith("fitness"), v.reason


def test_reason_names_the_failed_test(street, match_cloud):
    q = raycast(street, 4.0, 1.0, np.radians(170))
    assert verify(q, match_cloud, VerificationConfig(min_fitness=0.99)).reason.startswith("fitness")
    assert verify(q, match_cloud, VerificationConfig(max_inlier_rmse=0.05)).reason.startswith("rmse 0.2")
    assert verify(q, match_cloud, VerificationConfig(min_overlap=0.95)).reason.startswith("overlap")
    assert verify(q, match_cloud, VerificationConfig(max_translation=3.0)).reason.startswith(("translation", "fitness"))
    one_step = VerificationConfig(icp_max_iterations=1, hypothesis_iterations=1, converged_translation=1e-4)
    assert verify(q, match_cloud, one_step).reason.startswith("icp did not converge")


def test_empty_tiny_and_bad_clouds(match_cloud):
    for tiny in (np.zeros((0, 3)), match_cloud[:50]):
        v = verify(tiny, match_cloud)
        assert not v.accepted and v.reason.startswith("too few points")
        np.testing.assert_array_equal(v.T_match_query, np.eye(4))
    assert verify(match_cloud, np.zeros((0, 3))).reason.startswith("too few points")
    with_nan = match_cloud.copy()
    with_nan[10, 1] = np.nan
    with pytest.raises(ValueError, match="query_points has 1 non-finite"):
        verify(with_nan, match_cloud)
    with pytest.raises(ValueError, match=r"match_points must have shape \(N, 3\)"):
        verify(match_cloud, match_cloud[:, :2])


def test_fpfh_ransac_alignment(street, match_cloud):
    query = (5.0, 1.0, np.radians(120))
    cfg = VerificationConfig(initial_alignment="fpfh_ransac", fpfh_max_iterations=50_000)
    v = verify(raycast(street, *query), match_cloud, cfg)
    assert v.accepted, v.reason
    assert pose_error(relative_pose(query), v.T_match_query)[0] < 0.2


@pytest.mark.realdata
def test_real_ouster_keyframes():
    """MulRan Riverside02 keyframes: 7.3 m apart along a road (accepted), and 40+ m apart (rejected)."""
    import open3d as o3d
    from conftest import shared_data

    root = shared_data("real/mulran_riverside02_ouster")
    clouds = {i: np.asarray(o3d.io.read_point_cloud(str(root / f"Scans/{i:06d}.pcd")).points) for i in (76, 78, 150)}
    poses = np.loadtxt(root / "optimized_poses.txt").reshape(-1, 3, 4)
    T_world = {i: np.vstack([poses[i], [0, 0, 0, 1]]) for i in (76, 78)}
    v = verify(clouds[78], clouds[76])
    assert v.accepted, v.reason
    t_err, r_err = pose_error(np.linalg.inv(T_world[76]) @ T_world[78], v.T_match_query)
    assert t_err < 0.2 and r_err < 1.0, (t_err, r_err)  # against the reference (another SLAM system's) poses
    assert not verify(clouds[150], clouds[76]).accepted


def test_config_validation():
    with pytest.raises(ValueError):
        VerificationConfig(icp_distances=[])
    with pytest.raises(ValueError):
        VerificationConfig(icp_distance=[1.0])  # unknown field


def test_bev_translation_finds_shift():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (2000, 2))
    assert bev_translation(xy, xy + [7.0, -3.0], cell=1.0, radius=50, max_shift=30) == pytest.approx([7.0, -3.0])
    assert np.linalg.norm(bev_translation(xy, xy + [25.0, 25.0], cell=1.0, radius=50, max_shift=10)) <= 10


def test_voxel_overlap():
    a = np.array([[0.1, 0.1, 0.1], [1.5, 0.2, 0.2], [-0.5, -0.5, 0.5]])
    assert voxel_overlap(a, a + 0.2, 1.0) == 1.0  # the same voxels
    assert voxel_overlap(a, a + 0.6, 1.0) == pytest.approx(1 / 3)  # only (0, 0, 0) shared
    assert voxel_overlap(a, np.zeros((0, 3)), 1.0) == 0.0


def test_verify_speed(street, match_cloud):
    q = raycast(street, 4.0, 1.0, np.radians(170))
    verify(q, match_cloud)
    start = time.perf_counter()
    verify(q, match_cloud)
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0, f"{elapsed * 1e3:.0f} ms"  # about 60-100 ms on 2 idle cores; loose for shared CI


def corridor(ceiling: bool = False) -> np.ndarray:
    """Ground, two long walls along x (and a ceiling), in the match frame: x is unconstrained.

    Points on a 0.8 m grid, planes over 0.9 m apart: with voxel_size 0.45 every point keeps its own
    voxel in any frame (0.8 > 0.45 * sqrt(3)) and its normal comes from its own plane (radius 0.9).
    """
    g = 0.8
    x, lateral, height = np.arange(-40, 40, g), np.arange(-4.0, 4.0, g), np.arange(-1.0, 3.0, g)
    planes = [np.stack(np.meshgrid(x, lateral, [-2.0]), -1)]  # ground
    planes += [np.stack(np.meshgrid(x, [side], height), -1) for side in (-5.0, 5.0)]  # walls
    if ceiling:
        planes.append(np.stack(np.meshgrid(x[::4], lateral, [4.0]), -1))
    return np.vstack([p.reshape(-1, 3) for p in planes])


def plane_normals(points: np.ndarray) -> np.ndarray:
    """(N, 3) exact normals of corridor() points."""
    on_wall = np.isin(points[:, 1], (-5.0, 5.0))
    return np.where(on_wall[:, None], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])


CORRIDOR_CONFIG = VerificationConfig(voxel_size=0.45)


def test_information_is_spd_and_in_gtsam_order():
    match = corridor()
    T = sensor_pose(1.0, 0.5, np.pi / 2)  # T_match_query: the query frame is turned by 90 deg
    query = (match - T[:3, 3]) @ T[:3, :3]  # the same points in the query frame
    info = information_from_icp(query, match, T, CORRIDOR_CONFIG)
    assert info.shape == (6, 6)
    np.testing.assert_allclose(info, info.T)
    assert np.linalg.eigvalsh(info).min() > 0
    # GTSAM order [rx ry rz tx ty tz], perturbation in the query frame: the corridor axis (match x)
    # is the query's y axis, so ty (index 4) is the unconstrained direction.
    diag = np.diag(info)
    assert diag[4] < 1e-6 * min(diag[3], diag[5])
    assert diag[3] > 0.5 * diag[5]  # the walls constrain query x (match y) about as much as the ground z
    # Rotations: the ground and walls constrain all three (the long walls give the largest lever arms
    # about z and about the query x = match y ... both rz and rx here), none is degenerate.
    assert diag[:3].min() > 10 * diag[4]


def test_information_scale_is_sigma_translation():
    """For a scene constraining x, y, z equally, the translation sigma is sigma_translation."""
    g = np.arange(-10, 10, 0.8) + 0.4
    faces = [np.stack(np.meshgrid(*(g if k != axis else [side] for k in range(3))), -1).reshape(-1, 3)
             for axis in range(3) for side in (-10.0, 10.0)]  # a cube's six faces, equal point counts
    box = np.vstack(faces)
    info = information_from_icp(box, box, np.eye(4), CORRIDOR_CONFIG)
    np.testing.assert_allclose(1 / np.sqrt(np.diag(info)[3:]), 0.1, rtol=0.05)
    half = information_from_icp(box, box, np.eye(4), CORRIDOR_CONFIG.model_copy(update={"sigma_translation": 0.2}))
    np.testing.assert_allclose(half, info / 4, rtol=1e-6)


def test_information_matches_gtsam_perturbation():
    """xi^T info xi predicts the point-to-plane cost of T * Pose3.Expmap(xi), up to one scale."""
    rng = np.random.default_rng(1)
    match = corridor(ceiling=True)
    T = sensor_pose(2.0, -1.0, 0.7)
    T[:3, :3] = T[:3, :3] @ gtsam.Rot3.RzRyRx(0.05, -0.03, 0.0).matrix()
    query = (match - T[:3, 3]) @ T[:3, :3]
    info = information_from_icp(query, match, T, CORRIDOR_CONFIG)
    normals = plane_normals(match)

    def cost(xi: np.ndarray) -> float:
        Tp = T @ gtsam.Pose3.Expmap(xi).matrix()
        return float(np.mean(np.sum(normals * (query @ Tp[:3, :3].T + Tp[:3, 3] - match), axis=1) ** 2))

    ratios = [cost(xi) / (xi @ info @ xi) for xi in rng.normal(0, 1e-3, (10, 6))]
    assert max(ratios) / min(ratios) < 1.02, ratios
    # The same check with the translation-first (g2o) order or the match-frame perturbation fails.
    swapped = info[np.ix_([3, 4, 5, 0, 1, 2], [3, 4, 5, 0, 1, 2])]
    ratios = [cost(xi) / (xi @ swapped @ xi) for xi in rng.normal(0, 1e-3, (10, 6))]
    assert max(ratios) / min(ratios) > 1.5


def _kitti_pairs():
    """(scan_a, scan_b, label, T_a_b) rows of kitti_loop_pairs/pairs.txt, and the scan folder."""
    from conftest import shared_data

    root = shared_data("real/kitti_loop_pairs")
    rows = []
    for line in (root / "pairs.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            a, b, label, *T = line.split()
            rows.append((a, b, label, np.vstack([np.asarray(T, float).reshape(3, 4), [0, 0, 0, 1]])))
    return root / "scans", rows


@pytest.mark.realdata
def test_real_kitti_loop_pairs_from_no_guess():
    """Real HDL-64 scans (KITTI 00 and 08), no pose or yaw guess: both loops (one driven the other way,
    149 deg of yaw) are accepted within 0.3 m / 1 deg of the ground truth; the pair 308 m apart is not."""
    scans, rows = _kitti_pairs()
    assert [r[2] for r in rows] == ["loop", "loop", "no_loop"]

    def load(name: str) -> np.ndarray:
        return np.fromfile(scans / name, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)

    for a, b, label, T_a_b in rows:
        # pairs.txt gives the pose of scan b in scan a's frame: with b as the query and a as the match
        # that is verify's T_match_query.
        v = verify(load(b), load(a), VerificationConfig(), yaw_guess=None)
        if label == "loop":
            assert v.accepted, (a, b, v.reason)
            t_err, r_err = pose_error(T_a_b, v.T_match_query)
            assert t_err <= 0.3 and r_err <= 1.0, (a, b, t_err, r_err)
        else:
            assert not v.accepted, (a, b, v.reason)


def _perturbed(T: np.ndarray, roll_deg: float, pitch_deg: float, shift: float) -> np.ndarray:
    """T followed by a small roll, pitch and sideways shift: what a warped submap registers to."""
    E = gtsam.Pose3(gtsam.Rot3.RzRyRx(np.radians(roll_deg), np.radians(pitch_deg), 0.0), np.array([0.0, shift, 0.0]))
    return T @ E.matrix()


def test_refine_on_scans_corrects_a_submap_pose_off_by_degrees(street, match_cloud):
    """A submap registration a few degrees off (warped submaps) is corrected by the keynodes' own scans."""
    from pgat_slam.verification.verify import refine_on_scans

    query = (5.0, 0.5, np.radians(20))
    T_true = relative_pose(query)
    T_submaps = _perturbed(T_true, 4.0, -3.0, 0.3)
    assert pose_error(T_true, T_submaps)[1] > 4.0
    v = refine_on_scans(raycast(street, *query), match_cloud, T_submaps)
    assert v.accepted, v.reason
    t_err, r_err = pose_error(T_true, v.T_match_query)
    assert t_err < 0.1 and r_err < 0.5, (t_err, r_err)


def test_refine_on_scans_rejects_scans_of_another_place(street, match_cloud):
    """Submaps that matched do not make two scans of different places match."""
    from pgat_slam.verification.verify import refine_on_scans

    v = refine_on_scans(raycast(street_scene(7), 0.0, 0.0, 0.0), match_cloud, np.eye(4))
    assert not v.accepted


def test_prepared_cloud_is_reused_and_checked(street, match_cloud):
    """A PreparedCloud keeps its FPFH features across verifications; one made for other voxel sizes is refused."""
    from pgat_slam.verification.verify import prepare

    cfg = VerificationConfig(initial_alignment="fpfh_ransac")
    query = prepare(raycast(street, 6.0, -1.0, np.radians(30)), cfg)
    match = prepare(match_cloud, cfg)
    first = verify(query, match, cfg)
    features = match.fpfh(cfg)
    second = verify(query, match, cfg)
    assert match.fpfh(cfg) is features
    assert first.accepted and second.accepted
    assert np.allclose(first.T_match_query, second.T_match_query, atol=1e-9)
    assert np.allclose(first.T_match_query, verify(raycast(street, 6.0, -1.0, np.radians(30)), match_cloud, cfg).T_match_query,
                       atol=1e-6)
    with pytest.raises(ValueError, match="voxel sizes"):
        verify(query, match, VerificationConfig(voxel_size=0.3))


def test_an_estimate_carried_over_is_the_only_hypothesis(street, match_cloud):
    """``initial`` (an estimate from a committed closure nearby) is refined by ICP and must pass the same tests:
    near the truth it is accepted without a rival to measure (margin 1); a wrong estimate is rejected, not
    corrected by a global search; another place is rejected whatever the estimate."""
    query = (6.0, -1.0, np.radians(30))
    T_true = relative_pose(query)
    scan = raycast(street, *query)
    v = verify(scan, match_cloud, initial=_perturbed(T_true, 0.5, -0.5, 0.4))
    assert v.accepted, v.reason
    assert v.margin == 1.0
    t_err, r_err = pose_error(T_true, v.T_match_query)
    assert t_err < 0.2 and r_err < 1.0, (t_err, r_err)
    wrong = T_true @ gtsam.Pose3(gtsam.Rot3.Rz(np.radians(90)), np.array([6.0, 0.0, 0.0])).matrix()
    assert not verify(scan, match_cloud, initial=wrong).accepted
    assert not verify(raycast(street_scene(7), 0.0, 0.0, 0.0), match_cloud, initial=np.eye(4)).accepted
    with pytest.raises(ValueError, match="initial"):
        verify(scan, match_cloud, initial=np.eye(3))


def test_rejects_a_registration_that_can_slide_along_a_corridor():
    """A corridor constrains nothing along its axis: ICP from the solution shifted 1 m along that (weakest) direction
    stays there with the same fitness, a rival minimum, so the registration is rejected as ambiguous; every other
    test lets it through (basin_shift_m 0), and with a cross wall at each end the shifted starts come back."""
    from pgat_slam.verification.verify import refine_on_scans, weakest_direction

    config = CORRIDOR_CONFIG.model_copy(update={"min_overlap": 0.1})  # a 0.8 m grid fills few 1 m overlap voxels
    match = corridor()
    T = sensor_pose(0.3, 0.2, 0.05)  # T_match_query
    query = (match - T[:3, 3]) @ T[:3, :3]
    v = verify(query, match, config, initial=T)
    assert not v.accepted
    assert v.reason.startswith("ambiguous along its weakest direction"), v.reason
    assert not refine_on_scans(query, match, T, config).accepted  # the same test on keynode scans
    # the weakest direction is the corridor's axis (match x) seen from the query frame
    axis = T[:3, :3].T @ np.array([1.0, 0.0, 0.0])
    assert abs(weakest_direction(query, match, T, config) @ axis) > 0.99
    assert verify(query, match, config.model_copy(update={"basin_shift_m": 0.0}), initial=T).accepted

    g = 0.8
    lateral, height = np.arange(-4.0, 4.0, g), np.arange(-1.0, 3.0, g)
    ends = [np.stack(np.meshgrid([x], lateral, height), -1).reshape(-1, 3) for x in (-12.0, 12.0)]
    closed = np.vstack([match[np.abs(match[:, 0]) < 12.0], *ends])
    query = (closed - T[:3, 3]) @ T[:3, :3]
    v = verify(query, closed, config, initial=T)
    assert v.accepted, v.reason
    assert pose_error(T, v.T_match_query)[0] < 0.1
