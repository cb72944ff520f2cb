"""Keynode data loaders, training (loss, splits, checkpoints, resume) and end-to-end evaluation on toy data."""

import math
import pickle

import numpy as np
import pytest
import torch

from pgat_slam.learning.evaluation import EvalConfig, evaluate_multi_session, evaluate_single_session, plot_recall
from pgat_slam.learning.keynode_data import KeynodeSequence, load_npz, load_reference_pickle, make_synthetic_runs, save_npz
from pgat_slam.learning.subgraphs import SubgraphIndex
from pgat_slam.learning.training import TrainConfig, split_windows, train, warm_start, weighted_bce
from pgat_slam.place.model import PGAT, PGATConfig, load_checkpoint


pytestmark = pytest.mark.usefixtures("one_torch_thread")


DIM = 16


def tiny_model(**kw) -> PGATConfig:
    """Random initial weights by default, so that a working training visibly lowers the loss."""
    return PGATConfig(**{"descriptor_dim": DIM, "hidden_dim": 16, "num_layers": 1, "num_heads": 2,
                         "pos_mlp_hidden": [8, 16], "identity_init": False, **kw})


def tiny_train(tmp_path, **kw) -> TrainConfig:
    args = {"epochs": 3, "pairs_per_epoch": 64, "batch_size": 32, "lr": 3e-3, "val_pairs": 32,
            "checkpoint": tmp_path / "pgat.pt", "device": "cpu", "selection": "last"}
    return TrainConfig(**{**args, **kw})


@pytest.fixture(scope="module")
def runs():
    return make_synthetic_runs(num_runs=3, length_m=800.0, descriptor_dim=DIM, seed=0)


# -- keynode data -------------------------------------------------------------------------------------


def test_sequence_validation():
    pos2 = np.zeros((3, 2))
    seq = KeynodeSequence("a", pos2, np.ones((3, 4)))
    assert seq.positions.shape == (3, 3) and np.allclose(np.linalg.norm(seq.descriptors, axis=1), 1)
    with pytest.raises(ValueError, match="3 positions but 2 descriptors"):
        KeynodeSequence("a", pos2, np.ones((2, 4)))
    with pytest.raises(ValueError, match="positions must be"):
        KeynodeSequence("a", np.zeros((3, 4)), np.ones((3, 4)))
    bad = np.ones((3, 4))
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        KeynodeSequence("a", pos2, bad)
    with pytest.raises(ValueError, match="all zeros"):
        KeynodeSequence("a", pos2, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="timestamps"):
        KeynodeSequence("a", pos2, np.ones((3, 4)), timestamps=np.zeros(2))


def test_npz_round_trip_multi_run_and_per_run(tmp_path, runs):
    save_npz(tmp_path / "all.npz", runs)
    back = load_npz(tmp_path / "all.npz")
    assert [s.name for s in back] == [s.name for s in runs]
    for a, b in zip(back, runs):
        np.testing.assert_allclose(a.positions, b.positions)
        np.testing.assert_allclose(a.descriptors, b.descriptors, rtol=1e-6)
        np.testing.assert_allclose(a.timestamps, b.timestamps)
    np.savez(tmp_path / "one.npz", positions=runs[0].positions[:, :2], descriptors=runs[0].descriptors)
    (one,) = load_npz([tmp_path / "one.npz"])
    assert one.name == "one" and one.positions.shape[1] == 3 and (one.positions[:, 2] == 0).all()
    np.savez(tmp_path / "bad.npz", positions=runs[0].positions)
    with pytest.raises(ValueError, match="missing array 'descriptors'"):
        load_npz(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError):
        load_npz(tmp_path / "nope.npz")


def test_reference_pickle(tmp_path):
    rng = np.random.default_rng(0)
    data = [[rng.normal(size=(5, 8)), rng.normal(size=(5, 2))], [rng.normal(size=(4, 8)), rng.normal(size=(4, 2))]]
    with open(tmp_path / "ref.pickle", "wb") as f:
        pickle.dump(data, f)
    seqs = load_reference_pickle(tmp_path / "ref.pickle")
    assert [len(s) for s in seqs] == [5, 4] and seqs[1].positions.shape == (4, 3)
    with open(tmp_path / "bad.pickle", "wb") as f:
        pickle.dump([[1, 2, 3]], f)
    with pytest.raises(ValueError, match="run 0"):
        load_reference_pickle(tmp_path / "bad.pickle")


# -- loss and splits ----------------------------------------------------------------------------------


def test_balanced_bce_weighs_positives_like_negatives():
    prob = torch.tensor([[[0.8, 0.1, 0.2, 0.3, 0.9]]])
    y = torch.tensor([[[1.0, 0.0, 0.0, 0.0, 0.0]]])
    w = torch.tensor([[[1.0, 1.0, 1.0, 1.0, 0.0]]])  # the last pair is ignored
    expected = 0.5 * (-math.log(0.8) + (-math.log(0.9) - math.log(0.8) - math.log(0.7)) / 3)
    assert float(weighted_bce(prob, y, w, balanced=True)) == pytest.approx(expected, rel=1e-6)
    assert float(weighted_bce(prob, y, w)) == pytest.approx((-math.log(0.8) * 2 - math.log(0.9) - math.log(0.7)) / 4, rel=1e-6)


def test_weighted_bce_is_normalised_by_weighted_entries():
    prob = torch.tensor([[[0.9, 0.2, 0.5]]])
    y = torch.tensor([[[1.0, 0.0, 1.0]]])
    w = torch.tensor([[[1.0, 1.0, 0.0]]])
    expected = -(np.log(0.9) + np.log(0.8)) / 2
    assert float(weighted_bce(prob, y, w)) == pytest.approx(expected, rel=1e-6)
    padded = weighted_bce(torch.cat([prob, torch.zeros(1, 1, 5)], -1), torch.cat([y, torch.zeros(1, 1, 5)], -1),
                          torch.cat([w, torch.zeros(1, 1, 5)], -1))
    assert float(padded) == pytest.approx(expected, rel=1e-6)  # padding does not dilute the loss


@pytest.mark.parametrize("split", ["time", "run"])
def test_splits_share_no_keynode(runs, split):
    index = SubgraphIndex.build(runs, 200.0)
    tr, va = split_windows(index, TrainConfig(val_split=split, val_fraction=0.3))
    assert tr.any() and va.any() and not (tr & va).any()
    cover = lambda m: {n for w in np.flatnonzero(m) for n in range(index.starts[w], index.ends[w])}
    assert not cover(tr) & cover(va)
    if split == "run":
        assert set(index.window_run[va]) == {2}


def test_auto_split_holds_out_whole_runs_once_there_are_enough(runs):
    """Run tails rarely hold a revisit, so with many runs whole ones are held out (the single-session case is validated)."""
    from pgat_slam.learning.training import AUTO_RUN_SPLIT_MIN_RUNS

    few = SubgraphIndex.build(runs, 200.0)  # 3 runs: each run's tail
    assert all((a == b).all() for a, b in zip(split_windows(few, TrainConfig(val_split="auto")),
                                             split_windows(few, TrainConfig(val_split="time"))))
    many = SubgraphIndex.build(make_synthetic_runs(num_runs=AUTO_RUN_SPLIT_MIN_RUNS, length_m=400.0, descriptor_dim=DIM,
                                                   seed=1), 200.0)
    auto, run = split_windows(many, TrainConfig(val_split="auto")), split_windows(many, TrainConfig(val_split="run"))
    assert all((a == b).all() for a, b in zip(auto, run)) and set(many.window_run[auto[1]]) == {AUTO_RUN_SPLIT_MIN_RUNS - 1}


# -- training, checkpoints, resume ----------------------------------------------------------------------


def test_tiny_training_lowers_the_loss_and_writes_checkpoint(tmp_path, runs):
    hist = train(runs, tiny_model(score_head="cosine"), tiny_train(tmp_path, epochs=5), progress=False, encoder="toy")
    assert hist.epoch == [1, 2, 3, 4, 5]
    assert hist.train_loss[-1] < 0.8 * hist.train_loss[0]
    assert all(v is not None and np.isfinite(v) for v in hist.val_loss)
    start_as_base = train(runs, tiny_model(identity_init=True, score_head="cosine"), tiny_train(tmp_path / "id", epochs=3),
                          progress=False)
    assert start_as_base.train_loss[-1] < start_as_base.train_loss[0]
    assert (tmp_path / "pgat.pt").is_file() and (tmp_path / "pgat.png").stat().st_size > 1000
    model, meta = load_checkpoint(tmp_path / "pgat.pt", descriptor_dim=DIM, encoder="toy")
    assert isinstance(model, PGAT) and not model.training
    assert meta["epoch"] == 5 and meta["encoder"] == "toy" and meta["history"] == hist.as_dict()
    assert meta["train_config"]["epochs"] == 5 and meta["model_config"] == tiny_model(score_head="cosine").model_dump(mode="json")
    same = PGAT.from_checkpoint(tmp_path / "pgat.pt")  # the model alone, as the live detector loads it
    assert all(torch.equal(x, y) for x, y in zip(model.state_dict().values(), same.state_dict().values()))


def test_checkpoint_validation_errors(tmp_path, runs):
    train(runs, tiny_model(), tiny_train(tmp_path, epochs=1, val_fraction=0.0), progress=False, encoder="toy")
    path = tmp_path / "pgat.pt"
    with pytest.raises(ValueError, match="16-d descriptors, got 32-d"):
        load_checkpoint(path, descriptor_dim=32)
    with pytest.raises(ValueError, match="encoder 'toy', not 'sc'"):
        load_checkpoint(path, encoder="sc")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a pgat-slam checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="descriptors, model_cfg.descriptor_dim"):
        train(runs, tiny_model().model_copy(update={"descriptor_dim": 8}), tiny_train(tmp_path), progress=False)


def test_resume_continues_exactly(tmp_path, runs):
    straight = tiny_train(tmp_path / "a", epochs=3)
    train(runs, tiny_model(), straight, progress=False)
    first = tiny_train(tmp_path / "b", epochs=2)
    train(runs, tiny_model(), first, progress=False)
    resumed = tiny_train(tmp_path / "b", epochs=3, resume=first.checkpoint)
    hist = train(runs, tiny_model(), resumed, progress=False)
    assert hist.epoch == [1, 2, 3]
    a, _ = load_checkpoint(straight.checkpoint)
    b, _ = load_checkpoint(resumed.checkpoint)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        torch.testing.assert_close(pa, pb, msg=name)
    other = tiny_model().model_copy(update={"num_layers": 2})
    with pytest.raises(ValueError, match="model config differs"):
        train(runs, other, tiny_train(tmp_path / "c", epochs=3, resume=first.checkpoint), progress=False)


# -- end-to-end evaluation ----------------------------------------------------------------------------


def test_end_to_end_eval_base_vs_pgat(tmp_path, runs):
    train(runs[:2], tiny_model(), tiny_train(tmp_path, epochs=3, val_fraction=0.0), progress=False)
    model, _ = load_checkpoint(tmp_path / "pgat.pt")
    short = evaluate_multi_session(model, runs[1:], EvalConfig(shortlist_windows=8))
    full = evaluate_multi_session(model, runs[1:], EvalConfig(candidates="all"))
    print("\n" + short.summary() + "\n" + full.summary())
    for rep in (short, full):
        for r in (rep.base, rep.pgat):
            assert r.num_queries > 100 and 0 <= r.ar1 <= r.ar1_percent <= 1
            assert (np.diff(r.recall_at_n) >= 0).all()
    np.testing.assert_array_equal(short.base.recall_at_n, full.base.recall_at_n)  # same queries, same base
    assert short.num_pairs < full.num_pairs / 4
    plot_recall(short, tmp_path / "recall.png")
    assert (tmp_path / "recall.png").stat().st_size > 1000
    loop = KeynodeSequence("loop", np.concatenate([r.positions for r in runs[1:]]),
                           np.concatenate([r.descriptors for r in runs[1:]]))
    single = evaluate_single_session(model, loop, EvalConfig())
    print(single.summary())
    assert single.base.num_queries > 50 and single.num_pairs > 0
    with pytest.raises(ValueError, match="at least 2 runs"):
        evaluate_multi_session(model, runs[:1])


def test_ar1_selection_never_ships_below_the_untrained_base_ranking(tmp_path, runs):
    """The untrained residual model retrieves exactly as the base; the checkpoint keeps the best on validation."""
    cfg = tiny_train(tmp_path, epochs=4, selection="ar1", select_every=2, val_fraction=0.3)
    hist = train(runs, tiny_model(), cfg, progress=False, encoder="toy")
    sel = hist.selection.as_dict()
    first = sel["epochs"][0]
    assert first["epoch"] == 0 and first["model"] == first["base"] == sel["base"]  # untrained = base ranking
    # a validation without single-session queries (the SLAM case) says so in the record
    assert ("note" in sel) == ("single-session" not in first), sel
    assert [e["epoch"] for e in sel["epochs"]] == [0, 2, 4]
    assert sel["chosen"] == max(sel["base"], *(e["model"] for e in sel["epochs"]))
    model, meta = load_checkpoint(cfg.checkpoint)
    assert meta["selection"] == sel
    if sel["chosen_epoch"] == "base":  # nothing beat the base: the shipped model ranks as the base does
        assert model.correction.item() == 0.0
    else:
        assert sel["chosen"] > sel["base"]
    with pytest.raises(ValueError, match="needs validation data"):
        train(runs, tiny_model(), tiny_train(tmp_path, selection="ar1", val_fraction=0.0), progress=False)


def test_correction_grid_selects_the_correction_weight_on_validation(tmp_path, runs):
    """With ``correction_grid`` every measurement also scores the model at each grid value of g; the
    checkpoint holds the best (epoch, g) and records it."""
    grid = [0.0, 3.0, 10.0]
    cfg = tiny_train(tmp_path, epochs=2, selection="ar1", select_every=1, val_fraction=0.3, correction_grid=grid)
    hist = train(runs, tiny_model(), cfg, progress=False, encoder="toy")
    sel = hist.selection.as_dict()
    measured = sel["epochs"]  # the starting model too
    assert [(e["epoch"], e.get("correction")) for e in measured] == [(ep, g) for ep in (0, 1, 2) for g in (None, *grid)]
    at_zero = [e["model"] for e in measured if e.get("correction") == 0.0]
    assert all(m == sel["base"] for m in at_zero)  # g = 0 ranks as the base, whatever the network learned
    assert sel["chosen"] == max(sel["base"], *(e["model"] for e in sel["epochs"]))
    model, meta = load_checkpoint(cfg.checkpoint)
    assert model.correction.item() == pytest.approx(sel["chosen_correction"])


def test_view_grid_selects_the_views_weight_and_the_base_fallback_zeroes_every_head_term(tmp_path, runs):
    """A multi-view model (views = 2: the toy descriptors read as two halves) scored at each ``view_grid``
    value of u too; the checkpoint holds the chosen u. When nothing beats the base, the checkpoint ranks as
    the base: correction, context and views weights all 0."""
    from pgat_slam.learning.training import BASE_RANKING_ZEROS

    grid = [0.0, 1.0]
    cfg = tiny_train(tmp_path, epochs=2, selection="ar1", select_every=1, val_fraction=0.3, view_grid=grid,
                     correction_grid=[1.0])
    hist = train(runs, tiny_model(views=2, context=1), cfg, progress=False, encoder="toy")
    sel = hist.selection.as_dict()
    settings = [(e["epoch"], e.get("correction"), e.get("view_weight")) for e in sel["epochs"]]
    assert settings == [(ep, *s) for ep in (0, 1, 2) for s in ((None, None), (1.0, None), (None, 0.0), (None, 1.0))]
    model, _ = load_checkpoint(cfg.checkpoint)
    if sel["chosen_epoch"] == "base":
        assert all(float(getattr(model, k).abs().sum()) == 0 for k in BASE_RANKING_ZEROS)
        assert sel["chosen_view_weight"] == 0.0 and sel["chosen_correction"] == 0.0
    else:
        assert model.view_weight.item() == pytest.approx(sel["chosen_view_weight"])
    # a model that never leaves the base (a vanishing learning rate) ties with it and ships as the base
    cfg = tiny_train(tmp_path / "b", epochs=1, selection="ar1", select_every=1, val_fraction=0.3, lr=1e-12)
    hist = train(runs, tiny_model(views=2, context=1), cfg, progress=False, encoder="toy")
    assert hist.selection.chosen_epoch == "base"


def test_context_grid_is_tried_alone_and_with_every_views_weight(tmp_path, runs):
    """``context_grid`` t sets every aligned-context weight to t / (2L + 1), alone and together with each
    ``view_grid`` value; the checkpoint holds the chosen weights."""
    cfg = tiny_train(tmp_path, epochs=1, selection="ar1", select_every=1, val_fraction=0.3, view_grid=[1.0],
                     context_grid=[0.5, 1.0])
    hist = train(runs, tiny_model(views=2, context=1), cfg, progress=False, encoder="toy")
    sel = hist.selection.as_dict()
    third = pytest.approx(1 / 3)
    got = [(e["epoch"], e.get("view_weight"), e.get("context_weights")) for e in sel["epochs"]]
    want = [(None, None), (1.0, None), (None, 0.5 / 3), (None, third), (1.0, 0.5 / 3), (1.0, third)]
    assert got == [(ep, *w) for ep in (0, 1) for w in want]
    scores = {(e["epoch"], e.get("view_weight"), e.get("context_weights")): e["model"] for e in sel["epochs"]}
    assert len(set(scores.values())) > 1  # the settings rank differently
    model, _ = load_checkpoint(cfg.checkpoint)
    np.testing.assert_allclose(model.context_weights.detach().numpy(), sel["chosen_context_weights"], atol=1e-4)
    assert model.view_weight.item() == pytest.approx(sel["chosen_view_weight"])
    assert sel["chosen"] == max([sel["base"]] + list(scores.values()))


@pytest.mark.parametrize("feature_loss", [0.0, 1.0])
def test_the_residual_head_trains_the_network_only_with_the_feature_loss(runs, feature_loss):
    """At the start (correction g = 0) the residual head's loss passes no gradient into P-GAT's layers;
    the paper's loss on P-GAT's own score (``feature_loss``) does, so the network learns from the first step."""
    from pgat_slam.learning.training import _pair_loss

    torch.manual_seed(0)
    model = PGAT(tiny_model())
    cfg = TrainConfig(feature_loss=feature_loss, device="cpu")
    index = SubgraphIndex.build(runs, cfg.max_travel)
    wa, wb = np.arange(0, 8), np.arange(len(index.starts) - 8, len(index.starts))  # run 0 against the last run
    loss, _ = _pair_loss(model, index, wa, wb, cfg, np.random.default_rng(0), torch.device("cpu"))
    loss.backward()
    body = max(float(p.grad.abs().max()) for n, p in model.named_parameters()
               if n.startswith("layers.") and p.grad is not None)
    assert (body > 1e-6) == (feature_loss > 0), body


def test_warm_start_across_position_frames_only_when_asked(tmp_path, runs):
    train(runs, tiny_model(score_head="cosine", frame="principal_axis"), tiny_train(tmp_path, epochs=1), progress=False,
          encoder="toy")
    body = load_checkpoint(tmp_path / "pgat.pt", descriptor_dim=DIM, encoder="toy")[0].state_dict()
    new = PGAT(tiny_model(score_head="residual", frame="relative"))
    with pytest.raises(ValueError, match="position frame 'principal_axis'"):
        warm_start(new, tmp_path / "pgat.pt", "toy")
    warm_start(new, tmp_path / "pgat.pt", "toy", other_frame=True)
    own = new.state_dict()
    head = {"log_base_scale", "correction", "logit_bias"}
    assert all(torch.equal(own[k], v) for k, v in body.items() if k in own and k not in head)
    assert float(new.correction.detach()) == 0.0  # the head is new: the warm-started model still ranks as its base


def test_calibrate_head_fits_compressed_cosines_and_keeps_the_base_ranking(runs):
    from pgat_slam.learning.subgraphs import PairSampler, collate, pair_labels
    from pgat_slam.learning.training import calibrate_head
    from pgat_slam.place.model import base_similarity

    common = np.ones(DIM) / np.sqrt(DIM)  # descriptors near one direction: cosines in a narrow band near 1
    squeezed = [KeynodeSequence(r.name, r.positions, common * 20 + r.descriptors) for r in runs]
    cfg = TrainConfig(max_travel=100.0, pos_radius=10.0, neg_radius=25.0)
    index = SubgraphIndex.build(squeezed, cfg.max_travel, None)
    sampler = PairSampler(index, cfg.pos_radius, cfg.positive_rate, cfg.same_run_gap_m, neg_radius=cfg.neg_radius)
    wa, wb = sampler.sample(128, np.random.default_rng(7))  # other pairs than the fit's
    a, b = collate(index, wa), collate(index, wb)
    y, w = pair_labels(index, a.ids, b.ids, cfg.pos_radius, cfg.neg_radius)

    def held_out_loss(model):
        with torch.no_grad():
            prob = model(a.pos, a.desc, a.mask, b.pos, b.desc, b.mask)["prob"]
        return float(weighted_bce(prob, y, w, balanced=True)), prob

    torch.manual_seed(0)
    model = PGAT(tiny_model(score_head="residual", correction_init=0.0)).eval()
    before, _ = held_out_loss(model)
    scale, bias = calibrate_head(model, index, sampler, cfg)
    after, p1 = held_out_loss(model)
    cos = base_similarity(a.desc, b.desc)
    assert float(cos[w > 0].std()) < 0.01  # the narrow band
    assert scale > 100 and after < 0.8 * before, (scale, before, after)
    keep = w > 0  # still the base's ranking: the probability rises with the cosine
    order = torch.argsort(cos[keep])
    assert bool((torch.diff(p1[keep][order]) >= -1e-6).all())


def test_training_progress_is_plain_lines_when_stderr_is_not_a_terminal(tmp_path, runs, capsys):
    train(runs, tiny_model(score_head="residual"), tiny_train(tmp_path, epochs=2, selection="ar1", select_every=1),
          progress=True, encoder="toy")
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("P-GAT")]
    assert any("steps (100%)" in line and "epoch 2/2" in line for line in lines), err
    assert sum("validation AR@1" in line for line in lines) == 2


def test_logistic_fit_recovers_a_slope_and_stays_finite_when_the_labels_separate():
    from pgat_slam.learning.training import fit_logistic

    g = torch.Generator().manual_seed(0)
    x = torch.rand(4000, generator=g, dtype=torch.float64) * 0.01 + 0.99  # a narrow band, as bev-fourier's cosines
    y = (torch.rand(4000, generator=g, dtype=torch.float64) < torch.sigmoid(800 * (x - 0.995))).double()
    a, b = fit_logistic(x, y, torch.ones_like(x))
    assert a == pytest.approx(800, rel=0.15) and -b / a == pytest.approx(0.995, abs=5e-4)
    separated = (x > 0.995).double()  # perfectly separable: the slope must stay bounded
    a, b = fit_logistic(x, separated, torch.ones_like(x))
    assert math.isfinite(a) and a * float(x.std()) < 50
    assert fit_logistic(x, torch.zeros_like(x), torch.ones_like(x)) is None  # one class: nothing to fit
    assert fit_logistic(x, 1 - separated, torch.ones_like(x)) is None  # falling with the cosine: not a base ranking


def test_a_selection_blind_to_the_single_session_case_says_so(tmp_path, runs, capsys):
    """Run tails too short for a revisit 100 m behind: validation holds multi-session queries only."""
    cfg = tiny_train(tmp_path, epochs=1, selection="ar1", select_every=1, val_fraction=0.05, val_split="time")
    sel = train(runs, tiny_model(), cfg, progress=False, encoder="toy").selection.as_dict()
    assert "single-session" not in sel["epochs"][0] and "multi-session" in sel["epochs"][0]
    assert "no single-session query" in sel["note"] and "no single-session query" in capsys.readouterr().err


def test_the_progress_line_names_the_best_grid_setting():
    from pgat_slam.learning.training import _best_setting

    trained = (None, {"model": 56.8, "base": 58.0})
    assert _best_setting([trained]) == ""
    assert _best_setting([trained, ({"view_weight": 1.0}, {"model": 50.0, "base": 58.0})]) == ""
    line = _best_setting([trained, ({"view_weight": 1.0, "context_weights": 1 / 11}, {"model": 74.0, "base": 58.0})])
    assert line == "; with u = 1, context w = 0.0909: 74.0"
