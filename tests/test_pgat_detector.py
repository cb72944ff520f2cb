"""The live P-GAT detector: causal, bounded, deterministic; its decisions reach the Rerun recording."""

import numpy as np
import pytest
import torch

from conftest import chunks
from pgat_slam.config import Config
from pgat_slam.place.detectors import KeynodeDatabase
from pgat_slam.learning.training import TrainConfig, save_checkpoint
from pgat_slam.place.model import PGAT, PGATConfig, base_similarity
from pgat_slam.place.pgat_detector import PGATDetector

TINY = PGATConfig(descriptor_dim=256, hidden_dim=32, num_layers=2, num_heads=2, pos_mlp_hidden=[16])


def _database(n: int, seed: int = 0) -> KeynodeDatabase:
    """A loop: keynodes 10 m apart on a circle, descriptors a smooth function of position (+ noise)."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(4, 256))
    db = KeynodeDatabase()
    for k in range(n):
        a = 2 * np.pi * k / 60
        pose = np.eye(4)
        pose[:2, 3] = 95 * np.cos(a), 95 * np.sin(a)
        d = np.cos(a) * basis[0] + np.sin(a) * basis[1] + 0.3 * rng.normal(size=256)
        db.add(k, pose, float(k), d / np.linalg.norm(d), rng.random((20, 60)), np.zeros((1, 3)))
    return db


def _detector(min_probability=0.0) -> PGATDetector:
    torch.manual_seed(0)
    return PGATDetector(PGAT(TINY), window_m=60.0, exclude_recent_m=80.0, shortlist_k=4,
                        min_probability=min_probability, max_candidates=3)


def test_candidates_of_older_query_nodes_respect_the_band_too():
    """Query-window nodes older than q must not be paired with database nodes in *their* recent band."""
    db = _database(150)
    det = _detector()
    det.window_m = 200.0  # a window longer than the band: its oldest nodes are near the database's newest
    for q in range(len(db)):
        for cand in det.detect(db, q):
            assert db.travel[cand.query_id] - db.travel[cand.match_id] > det.exclude_recent_m
    assert all(db.travel[i] - db.travel[j] > det.exclude_recent_m for i, j in det._sums)


def test_only_the_past_outside_the_recent_band_is_used():
    full = _database(100)
    det = _detector()
    db = KeynodeDatabase()
    for q in range(len(full)):  # grow the database one keynode at a time, as in SLAM
        db.add(q, full.poses[q], q, full.descriptors[q], full.contexts[q], full.clouds[q])
        for cand in det.detect(db, q):
            assert cand.match_id < cand.query_id <= q
            assert db.travel[q] - db.travel[cand.match_id] > det.exclude_recent_m
        if det.last is not None and det.last["query"] == q:
            assert det.last["query_nodes"].max() == q
            assert db.travel[q] - db.travel[det.last["match_nodes"].max()] > det.exclude_recent_m
    assert det.used_positions, "the detector never ran a forward pass"
    for q, newest in det.used_positions:
        assert db.travel[q] - db.travel[newest] > det.exclude_recent_m


def test_future_keynodes_do_not_change_past_decisions():
    """Decisions at keynode q are the same whether or not later keynodes exist (nothing looks ahead)."""
    full = _database(80)
    a, b = _detector(), _detector()
    db_a, db_b = KeynodeDatabase(), KeynodeDatabase()
    decisions_a, decisions_b = [], []
    for q in range(80):
        for db in (db_a, db_b):
            db.add(q, full.poses[q], q, full.descriptors[q], full.contexts[q], full.clouds[q])
        decisions_a.append([(c.query_id, c.match_id, round(c.score, 6)) for c in a.detect(db_a, q)])
        if q < 60:
            decisions_b.append([(c.query_id, c.match_id, round(c.score, 6)) for c in b.detect(db_b, q)])
    assert decisions_a[:60] == decisions_b


def test_cost_is_bounded_by_window_and_shortlist():
    db = _database(200)
    det = _detector()
    for q in range(len(db)):
        det.detect(db, q)
    window = len(det._query_window(np.asarray(db.travel), len(db) - 1))
    max_db_window = int(det.window_m / 10) + 2
    assert len(det._sums) <= window * det.shortlist_k * max_db_window  # the accumulator is pruned


@pytest.mark.parametrize("head", ["cosine", "residual"])
def test_cached_path_gives_the_plain_forward_probabilities(head):
    """cache=True (incremental shortlist, kept database windows, PGAT.prepare + match) against cache=False
    (one PGAT.forward per query): the same candidates (pairs, order, yaw), and windows, probabilities,
    attention, running sums and candidate scores within 1e-5, also after poses move (a loop closure re-optimising the map invalidates kept windows); both score heads."""
    db = _database(160)
    torch.manual_seed(0)
    model = PGAT(TINY.model_copy(update={"score_head": head, "correction_init": 1.0})).eval()
    plain, cached = (PGATDetector(model, window_m=60.0, exclude_recent_m=80.0, shortlist_k=4, min_probability=0.0,
                                  max_candidates=3, cache=c) for c in (False, True))
    compared = 0
    for q in range(len(db)):
        if q == 120:  # an optimisation moves every pose
            for i in range(q):
                db.poses[i] = db.poses[i].copy()
                db.poses[i][:2, 3] += 0.05 * i * np.array([1.0, -0.5])
        out_plain, out_cached = plain.detect(db, q), cached.detect(db, q)
        assert [(c.query_id, c.match_id, c.yaw_guess) for c in out_plain] == \
            [(c.query_id, c.match_id, c.yaw_guess) for c in out_cached]  # the same candidates, in the same order
        np.testing.assert_allclose([c.score for c in out_plain], [c.score for c in out_cached], atol=1e-5, rtol=0)
        assert plain._sums.keys() == cached._sums.keys()
        for key, (total, count) in plain._sums.items():
            assert count == cached._sums[key][1]
            assert abs(total / count - cached._sums[key][0] / count) < 1e-5
        if plain.last is not None and plain.last["query"] == q:
            a, b = plain.last, cached.last
            np.testing.assert_array_equal(a["match_nodes"], b["match_nodes"])
            np.testing.assert_allclose(a["similarity"], b["similarity"], atol=1e-5, rtol=0)
            for k in a["attention"]:
                np.testing.assert_allclose(a["attention"][k], b["attention"][k], atol=1e-5, rtol=0)
            compared += 1
    assert compared > 50
    assert 0 < cached.cache_stats["prepared"] < cached.cache_stats["windows"], "no database window was reused"


def test_match_of_the_residual_head_needs_the_base_similarity():
    """PGAT.match cannot recover the input descriptors from prepared states: the residual head refuses without them."""
    torch.manual_seed(0)
    model = PGAT(TINY.model_copy(update={"score_head": "residual"})).eval()
    x = torch.zeros(1, 3, model.cfg.width)
    mask = torch.ones(1, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="needs base"):
        model.match(x, x, mask, mask)


@pytest.mark.parametrize("head", ["cosine", "residual", "context", "views"])
def test_match_equals_forward_with_padding(head):
    """PGAT.prepare + PGAT.match (the detector's fused path) equals PGAT.forward, padding on either side,
    also after the weights change in place (the merged weights ``match`` keeps are rebuilt)."""
    torch.manual_seed(1)
    head, context, views = {"context": ("residual", 2, 1), "views": ("residual", 2, 4)}.get(head, (head, 0, 1))
    model = PGAT(PGATConfig(descriptor_dim=16, hidden_dim=8, num_layers=3, num_heads=2, pos_mlp_hidden=[8],
                            score_head=head, correction_init=1.0, context=context, views=views)).eval()
    pa, pb = torch.rand(3, 5, 3, dtype=torch.float64) * 50, torch.rand(3, 7, 3, dtype=torch.float64) * 50
    da, db = torch.randn(3, 5, 16), torch.randn(3, 7, 16)
    ma, mb = torch.ones(3, 5, dtype=torch.bool), torch.ones(3, 7, dtype=torch.bool)
    ma[1, 3:] = False
    mb[2, 1:] = False
    for step in range(2):
        if step:  # an optimiser step changes every weight in place
            with torch.no_grad():
                for p in model.parameters():
                    p.add_(0.1 * torch.randn_like(p))
        with torch.no_grad():
            ref = model(pa, da, ma, pb, db, mb, return_attention=True)
            base = model.base_terms(da, db) if head == "residual" else None
            out = model.match(model.prepare(pa, da, ma), model.prepare(pb, db, mb), ma, mb, return_attention=True,
                              base=base)
        assert ref.keys() == out.keys()
        for k in ref:
            valid = torch.isfinite(ref[k])
            torch.testing.assert_close(out[k][valid], ref[k][valid], atol=1e-5, rtol=0)


def test_match_equals_forward_without_padding():
    """The unpadded case (every node valid: the normalisation skips its mask) gives forward's outputs too."""
    torch.manual_seed(2)
    model = PGAT(PGATConfig(descriptor_dim=16, hidden_dim=8, num_layers=2, num_heads=2, pos_mlp_hidden=[8],
                            score_head="cosine")).eval()
    pa, pb = torch.rand(2, 6, 3, dtype=torch.float64) * 50, torch.rand(2, 6, 3, dtype=torch.float64) * 50
    da, db = torch.randn(2, 6, 16), torch.randn(2, 6, 16)
    mask = torch.ones(2, 6, dtype=torch.bool)
    with torch.no_grad():
        ref = model(pa, da, mask, pb, db, mask)
        out = model.match(model.prepare(pa, da, mask), model.prepare(pb, db, mask), mask, mask)
    for k in ref:
        torch.testing.assert_close(out[k], ref[k], atol=1e-5, rtol=0)


def test_recording_holds_attention_and_loop_edges(tiny_sequence, tmp_path, rerun_cli):
    """Keynodes of the tiny world (at their reference poses) through the pgat back end, logged as the
    pipeline logs them; the .rrd is then read back with the rerun CLI."""
    from pgat_slam.io.datasets import open_sequence
    from pipelines.rerun_log import PipelineRerunLogger
    from pipelines.slam import BackEnd

    ckpt = tmp_path / "tiny.pt"
    model = PGAT(TINY)
    save_checkpoint(ckpt, model, TrainConfig(max_travel=40.0), torch.optim.Adam(model.parameters()), 0, {}, "scancontext")
    cfg = Config()
    cfg.detector.exclude_recent_m = 40.0
    cfg.detector.pgat.checkpoint = ckpt
    cfg.detector.pgat.window_m = 40.0
    cfg.detector.pgat.min_probability = 0.01  # an untrained model: let every shortlisted pair through
    seq = open_sequence(tiny_sequence)
    backend = BackEnd.create("pgat", cfg)
    logger = PipelineRerunLogger(tmp_path / "rec.rrd", spawn=False, config=cfg)
    for k, i in enumerate(range(0, len(seq), 7)):
        logger.rr.set_frame(i)
        logger.log_closures(backend, backend.add_keynode(k, seq.gt_poses[i], seq[i][0], float(i)))
    logger.close()
    assert backend.closer.decisions, "no candidate was verified"
    found = chunks(rerun_cli("rrd", "print", "-vvv", str(tmp_path / "rec.rrd")))
    for path in ("/world/pgat/attention/intra_a", "/world/pgat/attention/inter", "/pgat/similarity",
                 "/scores/best_prob", "/world/loops/accepted", "/world/loops/rejected"):
        assert path in found, f"{path} missing from the recording"


@pytest.mark.parametrize(
    "change, named",
    [
        (lambda c: setattr(c.detector.pgat, "window_m", 120.0), "window_m is 120 m"),
        (lambda c: setattr(c.descriptor, "dim", 128), "trained on 256-d descriptors, got 128-d"),
        (lambda c: setattr(c.descriptor, "encoder", "bev-polar"), "trained with encoder 'scancontext', not 'bev-polar'"),
    ],
    ids=["subgraph length", "descriptor dim", "encoder"],
)
def test_detector_refuses_a_checkpoint_trained_for_another_config(tmp_path, change, named):
    ckpt = tmp_path / "tiny.pt"
    model = PGAT(TINY)
    save_checkpoint(ckpt, model, TrainConfig(max_travel=100.0), torch.optim.Adam(model.parameters()), 0, {}, "scancontext")
    cfg = Config()
    cfg.detector.pgat.checkpoint = ckpt
    assert PGATDetector.from_config(cfg).window_m == 100.0  # the matching configuration loads
    change(cfg)
    with pytest.raises(ValueError, match=named):
        PGATDetector.from_config(cfg)


def test_union_keeps_every_base_candidate_first_and_in_order():
    """detector.pgat.candidates: union: the base descriptor detector's candidates, exactly as it proposes
    them, lead every keynode's list; P-GAT adds only pairs the base did not propose."""
    from pgat_slam.place.detectors import DescriptorDetector

    def base():
        return DescriptorDetector(80.0, top_k=5, max_candidates=3, max_distance=1.0)

    db = _database(150)
    alone = base()
    union = _detector(min_probability=0.0)
    union.base = base()
    union.reset()
    added = 0
    for q in range(len(db)):
        want = [(c.query_id, c.match_id) for c in alone.detect(db, q)]
        got = union.detect(db, q)
        pairs = [(c.query_id, c.match_id) for c in got]
        assert pairs[: len(want)] == want
        assert all(c.extras["base_candidate"] == 1.0 for c in got[: len(want)])
        assert len(set(pairs)) == len(pairs)  # no pair twice
        added += len(pairs) - len(want)
        for c in got:
            assert db.travel[c.query_id] - db.travel[c.match_id] > union.exclude_recent_m
    assert added > 0, "P-GAT added no candidate of its own"


def test_from_config_builds_the_union_by_default_and_the_paper_detector_on_request(tmp_path):
    model = PGAT(TINY)
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, model, TrainConfig(max_travel=100.0), torch.optim.Adam(model.parameters()), 0, {}, "scancontext")
    cfg = Config()
    cfg.detector.pgat.checkpoint = ckpt
    assert PGATDetector.from_config(cfg).base is not None
    cfg.detector.pgat.candidates = "pgat"
    assert PGATDetector.from_config(cfg).base is None


def test_union_adds_no_candidate_for_a_keynode_with_a_closure_in_the_graph():
    """Once the loop closer reports a committed closure of keynode i, P-GAT's own candidates skip i."""
    from pgat_slam.place.detectors import DescriptorDetector

    db = _database(150)
    union = _detector(min_probability=0.0)
    union.base = DescriptorDetector(80.0, top_k=5, max_candidates=3, max_distance=1.0)
    union.reset()
    closed = set()
    for q in range(len(db)):
        for c in union.detect(db, q):
            if c.extras.get("base_candidate") != 1.0:
                assert c.query_id not in closed
                if c.query_id % 2 == 0:
                    union.closed(c.query_id, c.match_id)
                    closed.add(c.query_id)
    assert closed, "P-GAT proposed nothing of its own"
