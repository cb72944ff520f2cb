"""Keynode sequences from the simulator: spacing, determinism, drift, cache, world separation."""

import numpy as np
import pytest

from pgat_slam.place.descriptors import make_encoder
from pgat_slam.learning.sim_keynodes import (
    WORLD_OFFSET_M,
    DriftConfig,
    SimKeynodeConfig,
    drift_error,
    keynode_indices,
    simulated_keynodes,
    simulated_sessions,
)
from pgat_slam.simulation import SimulationConfig, route_poses

NO_DRIFT = SimKeynodeConfig(drift=DriftConfig(enabled=False), random_offset=False)


@pytest.fixture(scope="module")
def encoder():
    return make_encoder()


def test_keynode_indices_follow_the_travel_rule():
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, 0, 3] = np.arange(50) * 1.5  # 1.5 m per scan
    idx = keynode_indices(poses, 10.0, offset_m=2.0)
    travel = poses[idx, 0, 3]
    assert travel[0] == 3.0  # first scan at >= 2 m
    assert np.all(np.diff(travel) >= 10.0) and np.all(np.diff(travel) < 11.5)
    with pytest.raises(ValueError, match="spacing_m"):
        keynode_indices(poses, 0.0)


def test_tiny_sequence_is_deterministic_and_on_ground_truth_without_drift(encoder):
    sim = SimulationConfig.tiny()
    a = simulated_keynodes(sim, encoder, NO_DRIFT)
    b = simulated_keynodes(sim, encoder, NO_DRIFT)
    assert 20 <= len(a) <= 35  # ~300 m at 10 m spacing
    assert a.descriptor_dim == 256 and np.allclose(np.linalg.norm(a.descriptors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    gt = route_poses(sim)[:, :3, 3]
    idx = np.rint(a.timestamps * sim.route.rate_hz).astype(int)  # scan index of each keynode
    np.testing.assert_allclose(a.positions, gt[idx])
    assert a.name == a.run_id == "sim-seed0-session0-variant0"


def test_drift_is_smooth_bounded_and_seeded(encoder):
    sim = SimulationConfig.tiny()
    clean = simulated_keynodes(sim, encoder, NO_DRIFT)
    drifted = simulated_keynodes(sim, encoder, SimKeynodeConfig(random_offset=False))
    err = drifted.positions - clean.positions
    assert 0.1 < np.sqrt((err[:, :2] ** 2).mean()) < 3.0  # default RMS 1 m per axis
    np.testing.assert_array_equal(drifted.descriptors, clean.descriptors)  # drift moves positions only
    travel = np.arange(0.0, 3000.0, 10.0)
    e = drift_error(travel, DriftConfig(), np.random.default_rng(0))
    assert np.allclose(e.std(0), [1.0, 1.0, 0.3], rtol=0.05)
    assert np.median(np.linalg.norm(np.diff(e[:, :2], axis=0), axis=1)) < 0.3  # smooth: < 3 % per 10 m step
    np.testing.assert_array_equal(e, drift_error(travel, DriftConfig(), np.random.default_rng(0)))
    assert not drift_error(travel, DriftConfig(enabled=False), np.random.default_rng(0)).any()


def test_sessions_are_cached_offset_by_world_and_start_at_different_spots(encoder, tmp_path):
    base = SimulationConfig.tiny()
    timings: dict = {}
    seqs = simulated_sessions([0, 1], [0, 1], [0], encoder, cache_dir=tmp_path, base=base, progress=False, timings=timings)
    assert [s.name for s in seqs] == [f"sim-seed{w}-session{s}-variant0" for w in (0, 1) for s in (0, 1)]
    assert len(timings) == 4 and len(list(tmp_path.glob("*.npz"))) == 4
    again: dict = {}
    cached = simulated_sessions([0, 1], [0, 1], [0], encoder, cache_dir=tmp_path, base=base, progress=False, timings=again)
    assert again == {}  # all from the cache
    for s, c in zip(seqs, cached):
        np.testing.assert_allclose(s.positions, c.positions)
        np.testing.assert_allclose(s.descriptors, c.descriptors, atol=1e-6)
        assert c.run_id == s.name
    # world 1 lives WORLD_OFFSET_M away along x, so no keynode of world 0 is near one of world 1
    assert np.abs(seqs[2].positions[:, 0].mean() - seqs[0].positions[:, 0].mean() - WORLD_OFFSET_M) < 1e3
    # two sessions of one route: random keynode offsets, so the spots differ
    assert not np.allclose(seqs[0].positions[:5], seqs[1].positions[:5], atol=0.5)
    with pytest.raises(ValueError, match="no \\(seed, session, variant\\)"):
        simulated_sessions([], [0], [0], encoder, progress=False)


def test_sequence_names_give_their_world_back():
    from pgat_slam.learning.evaluation import world_groups
    from pgat_slam.learning.keynode_data import KeynodeSequence
    from pgat_slam.learning.sim_keynodes import sequence_name, world_seed

    sim = SimulationConfig(seed=12, session=2)
    assert world_seed(sequence_name(sim)) == 12 and world_seed("kitti-05") is None
    seq = lambda name: KeynodeSequence(name, np.zeros((2, 3)) + [[0, 0, 0], [1, 0, 0]], np.eye(2, 4))  # noqa: E731
    names = [sequence_name(SimulationConfig(seed=s, session=k)) for s, k in ((3, 0), (4, 0), (3, 1))] + ["kitti-05"]
    groups = world_groups([seq(n) for n in names])
    assert [[s.name for s in g] for g in groups] == [[names[0], names[2]], [names[1]], ["kitti-05"]]
