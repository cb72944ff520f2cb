"""The odometry front end: its configuration is validated, implausible input is refused, failed
registrations are detected and recovered, and ``--deterministic`` reruns give the same bytes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipelines.cli import ODOMETRY_UNTRUSTED_EXIT, app
from pgat_slam.config import Config, ConfigError, dump_config, load_config
from pgat_slam.io.datasets import open_sequence
from pgat_slam.metrics import pose_difference
from pgat_slam.odometry.odometry import Odometry, OdometryConfig, scale_motion

from conftest import write_subsequence

REPO = Path(__file__).resolve().parents[1]


def sim_config() -> Config:
    cfg = Config()
    cfg.odometry.data.deskew = False
    cfg.odometry.data.max_range = 60.0
    cfg.output.plot = False
    return cfg


@pytest.fixture(scope="module")
def short_seq(tiny_sequence, tmp_path_factory) -> Path:
    """The first 40 scans of the tiny simulated sequence, in the simulator's layout."""
    return write_subsequence(tiny_sequence, tmp_path_factory.mktemp("odo") / "seq", 40)


def invoke(*args) -> tuple[int, str]:
    result = CliRunner().invoke(app, ["run", *map(str, args), "--no-progress"])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, " ".join(result.output.split())


# -- configuration ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, key",
    [
        ("mapping:\n    voxel_size: -0.4\n", "odometry.mapping.voxel_size"),
        ("mapping:\n    voxel_size: 0\n", "odometry.mapping.voxel_size"),
        ("mapping:\n    max_points_per_voxel: 0\n", "odometry.mapping.max_points_per_voxel"),
        ("data:\n    max_range: -100\n", "odometry.data.max_range"),
        ("data:\n    min_range: -1\n", "odometry.data.min_range"),
        ("data:\n    min_range: 50\n    max_range: 40\n", "odometry.data"),
        ("adaptive_threshold:\n    initial_threshold: 0\n", "odometry.adaptive_threshold.initial_threshold"),
        ("adaptive_threshold:\n    fixed_threshold: -1\n", "odometry.adaptive_threshold.fixed_threshold"),
        ("adaptive_threshold:\n    min_motion_th: -0.1\n", "odometry.adaptive_threshold.min_motion_th"),
        ("registration:\n    max_num_iterations: 0\n", "odometry.registration.max_num_iterations"),
        ("registration:\n    max_num_threads: -2\n", "odometry.registration.max_num_threads"),
        ("registration:\n    convergence_criterion: 0\n", "odometry.registration.convergence_criterion"),
        ("health:\n    max_speed_mps: 0\n", "odometry.health.max_speed_mps"),
        ("health:\n    yaw_search_deg: [15, 400]\n", "odometry.health"),
        ("health:\n    recovery_fit_margin: 1.5\n", "odometry.health.recovery_fit_margin"),
        ("health:\n    map_fit_drop: 0\n", "odometry.health.map_fit_drop"),
        ("rebase_every_m: -100\n", "odometry.rebase_every_m"),
    ],
)
def test_every_odometry_field_is_validated(tmp_path, text, key):
    path = tmp_path / "c.yaml"
    path.write_text("odometry:\n  " + text)
    with pytest.raises(ConfigError, match=f"bad value for '{key}"):
        load_config(path)


def test_speed_is_the_default_and_determinism_pins_one_thread():
    cfg = OdometryConfig()
    assert cfg.to_kiss().registration.max_num_threads == 0  # kiss-icp's own default: every core
    cfg.deterministic = True
    assert cfg.to_kiss().registration.max_num_threads == 1


# -- implausible input -----------------------------------------------------------------------------------
class Scaled:
    """A view of a sequence with every scan's points multiplied by ``factor`` (e.g. metres -> millimetres)."""

    def __init__(self, base, factor: float):
        self.base, self.factor = base, factor
        self.name, self.times, self.gt_poses = base.name, base.times, base.gt_poses

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        points, stamps = self.base[i]
        return points * self.factor, stamps


def test_millimetre_scans_are_an_error(short_seq, tmp_path):
    from pipelines.run import run_sequence

    with pytest.raises(ValueError, match="look like millimetres"):
        run_sequence(Scaled(open_sequence(short_seq), 1000.0), tmp_path / "out", sim_config(), ["none"],
                     progress=False)
    assert not (tmp_path / "out").exists()


def test_range_limits_that_remove_every_point_are_an_error(short_seq, tmp_path):
    cfg = sim_config()
    cfg.odometry.data.max_range = 0.5  # every simulated point lies farther away
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(cfg))
    code, text = invoke(short_seq, "--out", tmp_path / "out", "--config", path)
    assert code == 2 and "outside odometry.data range limits [0, 0.5] m" in text, text
    assert not (tmp_path / "out").exists()


def test_a_trajectory_that_never_moves_is_reported_untrusted(short_seq, tmp_path, monkeypatch):
    cfg = sim_config()
    cfg.odometry.process = "same"  # the patched registration runs in this process
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(cfg))
    monkeypatch.setattr(Odometry, "register", lambda self, points, stamps=None, time=None: np.eye(4))
    code, text = invoke(short_seq, "--out", tmp_path / "out", "--config", path, "--max-scans", "20")
    assert code == ODOMETRY_UNTRUSTED_EXIT, text
    assert "odometry UNTRUSTED: the trajectory never moved over 20 registered scans" in text
    import json

    health = json.loads((tmp_path / "out" / "metrics.json").read_text())["odometry_health"]
    assert health["trusted"] is False and health["still"] is True


# -- failure detection and recovery ----------------------------------------------------------------------
def _drive(seq, config: OdometryConfig, n: int, kick_at: int, kick: np.ndarray):
    """Register ``n`` scans; before scan ``kick_at`` the constant-velocity guess is replaced by ``kick``."""
    odo = Odometry(config)
    poses = []
    for i in range(n):
        if i == kick_at:
            odo._kiss.last_delta = kick  # a wrong motion prior, as after a time gap or a sudden turn
        points, _ = seq[i]
        poses.append(odo.register(points, None, time=float(seq.times[i])))
    return odo, np.asarray(poses)


def test_a_wrong_motion_prior_is_detected_and_recovered(short_seq):
    seq = open_sequence(short_seq)
    kick = np.eye(4)
    kick[:3, 3] = [12.0, -9.0, 0.0]  # 15 m sideways in 0.1 s
    cfg = sim_config().odometry
    n, k = 30, 15

    _, clean = _drive(seq, cfg, n, n, kick)  # never kicked
    cfg.health.enabled = False
    _, blind = _drive(seq, cfg, n, k, kick)
    cfg.health.enabled = True
    odo, checked = _drive(seq, cfg, n, k, kick)

    assert pose_difference(clean[-1], blind[-1])[0] > 3.0  # without the check the wrong prior ruins the trajectory
    assert pose_difference(clean[-1], checked[-1])[0] < 0.2
    h = odo.health
    assert h.failures == 1 and h.recovered == 1 and h.unrecovered == 0 and h.trusted
    assert h.records[0].scan == k and "beyond" in h.records[0].why


def test_the_health_records_are_plain_dicts_in_the_report_and_survive_pickling():
    """OdometryHealth keeps its records as dataclasses; metrics.json gets them as dicts with the keys in the order
    it always had, and the health crosses to and from the odometry's child process (pickle) unchanged."""
    import pickle

    from pgat_slam.odometry.odometry import DegenerateStretch, FailureRecord, OdometryHealth, StepRecord

    h = OdometryHealth(degenerate_limit_m=5.0)
    assert h.as_dict()["worst_step"] == {} and h.as_dict()["long_degenerate_stretch"] is None
    h.records.append(FailureRecord(scan=3, why="step", prior="identity", recovered=True, step_m=0.5, step_deg=1.0))
    h.worst_step = StepRecord(scan=4, step_m=1.0, step_deg=2.0, dt_s=None, bound_m=4.0, bound_deg=10.0,
                              bound_ratio=0.25)
    h.degenerate_stretches.append(DegenerateStretch(first_scan=5, last_scan=9, travel_m=6.0, min_ratio=0.01))
    d = pickle.loads(pickle.dumps(h)).as_dict()
    assert d == h.as_dict()
    assert list(d) == ["trusted", "scans", "failures", "recovered", "unrecovered", "path_m", "turn_deg", "still",
                       "worst_step", "failure_records", "degenerate_scans", "degenerate_stretches",
                       "long_degenerate_stretch", "degenerate_limit_m"]
    assert list(d["worst_step"]) == ["scan", "step_m", "step_deg", "dt_s", "bound_m", "bound_deg", "bound_ratio"]
    assert list(d["failure_records"][0]) == ["scan", "why", "prior", "recovered", "step_m", "step_deg"]
    assert d["degenerate_stretches"] == [{"first_scan": 5, "last_scan": 9, "travel_m": 6.0, "min_ratio": 0.01}]
    assert d["long_degenerate_stretch"] == d["degenerate_stretches"][0] and d["trusted"] is False


def test_scale_motion_stretches_rotation_and_translation():
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg yaw
    T[:3, 3] = [2.0, 0.0, 0.0]
    half = scale_motion(T, 0.5)
    assert pose_difference(np.eye(4), half)[1] == pytest.approx(45.0)
    assert np.allclose(half[:3, 3], [1.0, 0.0, 0.0])


# -- determinism -----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_deterministic_reruns_give_the_same_bytes(tiny_sequence, tmp_path):
    """The tiny world twice, each in a fresh process with --deterministic and kiss-icp's default threads
    otherwise: identical pose files and loop candidates."""
    cfg = sim_config()
    assert cfg.odometry.registration.max_num_threads == 0
    (tmp_path / "c.yaml").write_text(dump_config(cfg))
    for k in (1, 2):
        cli = subprocess.run(
            [sys.executable, "-m", "pipelines.cli", "run", str(tiny_sequence), "--out", str(tmp_path / f"run{k}"),
             "--config", str(tmp_path / "c.yaml"), "--detector", "descriptor", "--no-progress", "--deterministic"],
            cwd=REPO, capture_output=True, text=True, timeout=600,
        )
        assert cli.returncode in (0, ODOMETRY_UNTRUSTED_EXIT), cli.stderr
    files = sorted(p.name for p in (tmp_path / "run1").iterdir() if p.name.endswith(("_kitti.txt", "_tum.txt")))
    assert len(files) == 4
    for name in [*files, "loop_candidates.json"]:
        assert (tmp_path / "run2" / name).read_bytes() == (tmp_path / "run1" / name).read_bytes(), name


def test_voxel_downsample_keeps_the_first_point_of_each_voxel_in_order():
    from pgat_slam.keynodes import voxel_downsample

    rng = np.random.default_rng(0)
    points = rng.uniform(-20, 20, size=(5000, 3))
    out = voxel_downsample(points, 2.0)
    keys = [tuple(k) for k in np.floor(points / 2.0).astype(int)]
    first: dict[tuple, int] = {}
    for i, k in enumerate(keys):
        first.setdefault(k, i)
    assert np.array_equal(out, points[sorted(first.values())])


def test_health_check_tree_finds_the_default_trees_neighbours():
    """The one-pass KD-tree of the inlier counts (sliding midpoint, uncompacted) answers as scipy's default one."""
    from scipy.spatial import cKDTree

    from pgat_slam.odometry.odometry import _inlier_share, _tree

    rng = np.random.default_rng(0)
    cloud = rng.uniform(-30, 30, (3000, 3))
    cloud[:1000, 2] = 0.0  # a flat ground patch: degenerate splits for the midpoint rule
    query = cloud[::3] + rng.normal(0, 0.4, (1000, 3))
    fast, ref = _tree(cloud), cKDTree(cloud)
    d_fast, i_fast = fast.query(query, k=1, distance_upper_bound=0.5)
    d_ref, i_ref = ref.query(query, k=1, distance_upper_bound=0.5)
    np.testing.assert_array_equal(d_fast, d_ref)
    np.testing.assert_array_equal(i_fast, i_ref)
    assert _inlier_share(fast, query, 0.5) == _inlier_share(ref, query, 0.5)
    assert 0.2 < _inlier_share(fast, query, 0.5) < 0.95


# -- degenerate geometry ---------------------------------------------------------------------------------
def _corridor(pillars: bool) -> np.ndarray:
    """World points (N, 3) of a 10 m wide street between two blank 5 m walls along x, with a ground; with
    ``pillars``, 2 m square pillars every 6 m in front of both walls (surfaces facing along the street)."""
    g = np.arange(-60.0, 60.0, 0.25)
    h = np.arange(0.0, 5.0, 0.25)
    X, Z = np.meshgrid(g, h)
    walls = [np.stack([X.ravel(), np.full(X.size, y), Z.ravel() - 1.7], 1) for y in (-5.0, 5.0)]
    Gx, Gy = np.meshgrid(g[::2], np.arange(-5.0, 5.0, 0.5))
    ground = np.stack([Gx.ravel(), Gy.ravel(), np.full(Gx.size, -1.7)], 1)
    parts = walls + [ground]
    if pillars:
        Y, Zp = np.meshgrid(np.arange(0.0, 2.0, 0.2), h)
        for x0 in np.arange(-57.0, 60.0, 6.0):
            for y0 in (-5.0, 3.0):
                for face_x in (x0, x0 + 2.0):  # the two faces across the street direction
                    parts.append(np.stack([np.full(Y.size, face_x), y0 + Y.ravel(), Zp.ravel() - 1.7], 1))
    return np.concatenate(parts)


def _corridor_drive(pillars: bool) -> Odometry:
    world = _corridor(pillars)
    cfg = OdometryConfig()
    cfg.data.deskew = False
    cfg.data.max_range = 40.0
    odo = Odometry(cfg)
    for i in range(12):
        x = -10.0 + 0.5 * i  # 5 m/s at 10 Hz
        near = world[np.linalg.norm(world[:, :2] - [x, 0.0], axis=1) < 35.0]
        odo.register(near - [x, 0.0, 0.0], None, time=0.1 * i)
    return odo


def test_horizontal_constraint_sees_a_blank_street_and_a_structured_one():
    from pgat_slam.odometry.odometry import horizontal_constraint

    blank, weak = horizontal_constraint(_corridor(False)[::3], 1.2)
    structured, _ = horizontal_constraint(_corridor(True)[::3], 1.2)
    assert blank < 0.05 and abs(weak[0]) > 0.99  # nothing pins the translation along the street (x)
    assert structured > 0.3


def test_a_degenerate_stretch_is_reported():
    """Between blank walls the odometry cannot see its motion along the street: the health report says so (the
    step bounds and the inlier share cannot: every point stays on its wall); with pillars it does not."""
    blank = _corridor_drive(False).health
    assert blank.degenerate_scans >= 10 and blank.trusted
    stretch = blank.as_dict()["degenerate_stretches"][0]
    assert stretch["last_scan"] - stretch["first_scan"] + 1 == blank.degenerate_scans  # one stretch, consecutive
    assert stretch["min_ratio"] < 0.1
    assert _corridor_drive(True).health.degenerate_scans == 0


def _recovery_choice(margin):
    """_recover on a scan like hku1's scan 119 under 0.1 mm noise: every prior that fits the map (0.99) overstates
    the step (the scene let ICP slide), and the only candidate inside the step bounds fits far worse (0.67)
    under a 15 deg wrong yaw."""
    odo = Odometry(OdometryConfig.model_validate({"health": {"recovery_fit_margin": margin,
                                                              "yaw_search_deg": [15.0]}}))
    slid = np.eye(4)
    slid[0, 3] = 0.68  # 0.68 m where at most 0.40 m fits the bounds
    wrong = np.eye(4)
    wrong[:3, :3] = np.array([[np.cos(0.26), -np.sin(0.26), 0], [np.sin(0.26), np.cos(0.26), 0], [0, 0, 1]])
    wrong[0, 3] = 0.35

    def align(source, prior, sigma):
        turned = abs(np.arctan2(prior[1, 0], prior[0, 0])) > 0.1
        return wrong.copy() if turned else slid.copy()

    odo._align = align
    odo._map_score = lambda source, last_pose: (lambda pose: 0.67 if abs(pose[1, 0]) > 0.1 else 0.99)
    pose, name, plausible, _ = odo._recover(np.zeros((10, 3)), slid, np.eye(4), np.eye(4), 1.0, 0.2, (0.4, 22.0))
    return pose, name, plausible


def test_a_recovery_never_trades_the_map_fit_for_a_plausible_step():
    pose, name, plausible = _recovery_choice(0.1)
    assert not plausible and abs(pose[1, 0]) < 1e-9  # the rotation every good fit agrees on is kept
    pose, name, plausible = _recovery_choice(None)  # without the margin: the wrong yaw wins for its step alone
    assert plausible and abs(pose[1, 0]) > 0.1 and "yaw" in name


@pytest.mark.parametrize("drop", [0.1, None])
def test_a_pose_that_fits_the_local_map_worse_than_usual_fails_the_map_fit_check(drop):
    odo = Odometry(OdometryConfig.model_validate({"health": {"map_fit_drop": drop}}))
    kiss_pose, right = np.eye(4), np.eye(4)
    kiss_pose[0, 3], right[0, 3] = 1.1, 0.3
    odo._map_fits = [0.99] * 10
    odo._map_score = lambda source, last_pose: (lambda pose: 0.99 if abs(pose[0, 3] - 0.3) < 1e-9 else 0.8)
    odo._recover = lambda *a: (right, "identity", True, [("velocity", kiss_pose), ("identity", right)])
    points = np.random.default_rng(0).normal(size=(200, 3)) * 5
    pose = odo._check_and_recover(points, kiss_pose, np.eye(4), np.eye(4), 1.0, 0.5)
    if drop is None:  # off: the inlier and step checks pass this pose
        assert pose is kiss_pose and odo.health.failures == 0
    else:
        assert np.allclose(pose, right) and odo.health.failures == 1 and odo.health.recovered == 1
        assert "map fit 0.80 < recent 0.99 - 0.1" in odo.health.records[0].why


def test_rebasing_the_local_map_keeps_the_poses_in_one_frame(short_seq):
    seq = open_sequence(short_seq)
    runs = {}
    for every in (None, 3.0):
        cfg = sim_config().odometry
        cfg.rebase_every_m = every
        odo = Odometry(cfg)
        poses = [odo.register(np.asarray(seq[i][0], dtype=np.float64)) for i in range(30)]
        runs[every] = (odo, np.asarray(poses))
    odo, rebased = runs[3.0]
    plain = runs[None][1]
    travelled = np.linalg.norm(plain[-1, :3, 3] - plain[0, :3, 3])
    assert travelled > 6.0 and np.linalg.norm(odo._base[:3, 3]) > 3.0  # it did re-base, at least twice
    assert np.linalg.norm(odo._kiss.last_pose[:3, 3]) < 3.0 + 1.0
    for a, b in zip(plain, rebased):  # one frame: no jump at a re-basing, the two runs agree within ICP noise
        assert pose_difference(a, b)[0] < 0.3
    assert np.allclose(odo.pose, rebased[-1])
    local = odo.local_map()  # in the odometry frame: around the sensor, not around the local map's origin
    assert np.linalg.norm(np.median(local, axis=0)[:2] - rebased[-1, :2, 3]) < 30.0
