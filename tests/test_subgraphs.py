"""Subgraph windows, batching, labels, pair sampling and the sparse average scheme."""

import numpy as np
import pytest
import torch

from pgat_slam.learning.keynode_data import KeynodeSequence
from pgat_slam.learning.subgraphs import (
    PairSampler,
    ScoreAccumulator,
    SubgraphIndex,
    collate,
    pair_labels,
    travel_windows,
)


def line_run(name: str, n: int, spacing: float = 10.0, y: float = 0.0, dim: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    pos = np.stack([np.arange(n) * spacing, np.full(n, y), np.zeros(n)], 1)
    return KeynodeSequence(name, pos, rng.normal(size=(n, dim)))


def test_travel_windows_forward_and_backward_by_hand():
    travel = np.array([0.0, 5.0, 10.0, 20.0, 40.0])
    s, e = travel_windows(travel, 10.0)
    assert s.tolist() == [0, 1, 2, 3, 4] and e.tolist() == [3, 3, 4, 4, 5]  # travel <= 10 m from the start
    s, e = travel_windows(travel, 10.0, direction="backward")
    assert s.tolist() == [0, 0, 0, 2, 4] and e.tolist() == [1, 2, 3, 4, 5]
    s, e = travel_windows(travel, 100.0, max_nodes=2)
    assert (e - s).max() == 2
    with pytest.raises(ValueError, match="direction"):
        travel_windows(travel, 10.0, direction="sideways")


def test_index_windows_stay_in_their_run_and_lookup_matches_brute_force():
    index = SubgraphIndex.build([line_run("a", 30), line_run("b", 25, spacing=7.0)], max_travel=50.0)
    assert index.num_windows == 55
    assert (index.run[index.starts] == index.run[index.ends - 1]).all()
    assert (index.ends - index.starts).max() == 8  # 50 m at 7 m spacing: 8 nodes
    for node in range(55):
        brute = np.flatnonzero((index.starts <= node) & (node < index.ends))
        assert index.windows_containing(node).tolist() == brute.tolist()


def test_separated_windows():
    index = SubgraphIndex.build([line_run("a", 40), line_run("b", 10)], max_travel=30.0)
    w = lambda *x: np.array(x)
    assert index.separated(w(0), w(40), 0.0)[0]  # other run
    assert not index.separated(w(0), w(3), 0.0)[0]  # window 0 = nodes 0..3 overlaps window 3
    assert index.separated(w(0), w(4), 0.0)[0] and not index.separated(w(0), w(4), 50.0)[0]
    assert index.separated(w(10), w(0), 60.0)[0]  # 10 m * (10 - 3) = 70 m apart, order does not matter


def test_collate_pads_masks_and_keeps_precision():
    seq = line_run("a", 12)
    seq.positions[:, :2] += 5e6  # UTM-like coordinates
    index = SubgraphIndex.build([seq], max_travel=40.0)
    batch = collate(index, np.array([0, 10, 11]))
    assert batch.pos.shape == (3, 5, 3) and batch.pos.dtype == torch.float32
    assert batch.mask.sum(1).tolist() == [5, 2, 1]
    assert batch.ids[1].tolist() == [10, 11, -1, -1, -1]
    assert (batch.desc[~batch.mask] == 0).all()
    torch.testing.assert_close(batch.pos[0, :, 0], torch.arange(5.0) * 10)  # relative to the first node
    rot = collate(index, np.array([0]), yaw=np.array([0.7]))
    torch.testing.assert_close(rot.pos[0].norm(dim=-1), batch.pos[0].norm(dim=-1))


def test_pair_labels_by_hand():
    a = line_run("a", 1)
    b = KeynodeSequence("b", np.array([[5.0, 0, 0], [30.0, 0, 0], [60.0, 0, 0]]), np.ones((3, 4)))
    index = SubgraphIndex.build([a, b], max_travel=100.0)
    ids_a, ids_b = torch.tensor([[0, -1]]), torch.tensor([[1, 2, 3, -1]])
    y, w = pair_labels(index, ids_a, ids_b, pos_radius=10.0, neg_radius=50.0)
    assert y[0, 0].tolist() == [1, 0, 0, 0]
    assert w[0, 0].tolist() == [1, 0, 1, 0]  # 5 m positive, 30 m ignored, 60 m negative, padding
    assert (w[0, 1] == 0).all()


def revisit_world():
    """Two runs over the same 1 km line and a third elsewhere; random pairs rarely overlap."""
    return SubgraphIndex.build(
        [line_run("a", 100), line_run("b", 100, y=3.0), line_run("c", 100, y=5000.0)], max_travel=50.0
    )


def test_pair_sampler_positive_rate_and_separation():
    index = revisit_world()
    rng = np.random.default_rng(0)
    sampler = PairSampler(index, pos_radius=10.0, positive_rate=0.3, same_run_gap_m=100.0)
    wa, wb = sampler.sample(2000, rng)
    assert index.separated(wa, wb, 100.0).all()
    y, _ = pair_labels(index, collate(index, wa).ids, collate(index, wb).ids, 10.0, 50.0)
    rate = float((y.sum((1, 2)) > 0).float().mean())
    assert 0.3 <= rate < 0.4  # forced 30% plus rare chance overlaps
    none = PairSampler(index, 10.0, 0.0, 100.0).sample(500, rng)
    y0, _ = pair_labels(index, collate(index, none[0]).ids, collate(index, none[1]).ids, 10.0, 50.0)
    assert float((y0.sum((1, 2)) > 0).float().mean()) < 0.1


def test_pair_sampler_respects_allowed_and_run_filters():
    index = revisit_world()
    allowed = index.window_run < 2
    rng = np.random.default_rng(1)
    wa, wb = PairSampler(index, 10.0, 0.5, 100.0, allowed=allowed).sample(300, rng)
    assert allowed[wa].all() and allowed[wb].all()
    wa, wb = PairSampler(index, 10.0, 0.0, 100.0, cross_run=False).sample(300, rng)
    assert (index.window_run[wa] == index.window_run[wb]).all()
    with pytest.raises(ValueError, match="nothing positive"):
        PairSampler(index, 10.0, 0.3, 100.0, cross_run=False)  # straight lines: no revisit within a run


def test_same_run_pairs_are_found_among_many_runs():
    """cross_run=False with 40 runs: a random pair's partner is drawn from its own run, so sampling never
    runs out of tries (independent draws share a run 1 time in 40)."""
    index = SubgraphIndex.build([line_run(f"r{k}", 60, y=100.0 * k) for k in range(40)], max_travel=50.0)
    wa, wb = PairSampler(index, 10.0, 0.0, 100.0, cross_run=False).sample(2000, np.random.default_rng(0))
    assert (index.window_run[wa] == index.window_run[wb]).all() and index.separated(wa, wb, 100.0).all()
    assert len(np.unique(index.window_run[wa])) == 40


def test_score_accumulator_matches_dense_brute_force():
    rng = np.random.default_rng(0)
    nq, nd, k = 30, 50, 6
    dense_sum, dense_cnt = np.zeros((nq, nd)), np.zeros((nq, nd))
    acc = ScoreAccumulator(compact_every=500)  # forces several compactions
    for _ in range(40):
        q = rng.integers(0, nq, 80)
        d = rng.integers(0, nd, 80)
        s = np.round(rng.random(80), 2)  # rounded: ties occur
        acc.add(q, d, s)
        np.add.at(dense_sum, (q, d), s)
        np.add.at(dense_cnt, (q, d), 1)
    mean = np.where(dense_cnt > 0, dense_sum / np.maximum(dense_cnt, 1), -np.inf)
    queries = rng.permutation(nq + 3)  # unsorted, and 3 ids never seen
    ids, scores = acc.topk(queries, k)
    for row, qi in enumerate(queries):
        if qi >= nq:
            assert (ids[row] == -1).all()
            continue
        order = np.argsort(-mean[qi], kind="stable")[:k]
        order = order[np.isfinite(mean[qi, order])]
        assert ids[row, : len(order)].tolist() == order.tolist()
        np.testing.assert_allclose(scores[row, : len(order)], mean[qi, order])
    qq, dd, _, cc = acc.means()
    assert len(qq) == int((dense_cnt > 0).sum())
    np.testing.assert_allclose(cc, dense_cnt[qq, dd])


def test_score_accumulator_edge_cases():
    acc = ScoreAccumulator()
    ids, scores = acc.topk(np.array([1, 2]), 3)
    assert (ids == -1).all() and np.isneginf(scores).all()
    acc.add(np.array([5, 5, 5]), np.array([9, 2, 9]), np.array([0.2, 0.5, 0.6]))
    ids, scores = acc.topk(np.array([5]), 3)
    assert ids.tolist() == [[2, 9, -1]] and np.allclose(scores[0, :2], [0.5, 0.4])
    with pytest.raises(ValueError, match="node ids"):
        acc.add(np.array([-1]), np.array([0]), np.array([0.1]))


def test_hard_negatives_are_the_most_similar_far_nodes():
    runs = [line_run("a", 100, seed=1), line_run("b", 100, y=3.0, seed=2), line_run("c", 100, y=5000.0, seed=3)]
    index = SubgraphIndex.build(runs, max_travel=50.0)
    sampler = PairSampler(index, 10.0, 0.3, 100.0, hard_negative_rate=0.5, neg_radius=50.0, hard_negative_k=3)
    desc = index.descriptors / np.linalg.norm(index.descriptors, axis=1, keepdims=True)
    for g in (0, 7, len(index.positions) - 1):
        far = np.flatnonzero(np.linalg.norm(index.positions - index.positions[g], axis=1) >= 50.0)
        expected = far[np.argsort(-(desc[far] @ desc[g]))[:3]]
        assert sorted(sampler.hard_negatives[g]) == sorted(expected)
    wa, wb = sampler.sample(400, np.random.default_rng(2))
    assert index.separated(wa, wb, 100.0).all()
    with pytest.raises(ValueError, match="hard_negative_rate"):
        PairSampler(index, 10.0, 0.6, 100.0, hard_negative_rate=0.5)
