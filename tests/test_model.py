"""P-GAT model: shapes, padding and order independence, invariances, degenerate input."""

import math

import numpy as np
import pytest
import torch

from pgat_slam.place.model import (PGAT, MaskedNorm, PGATConfig, aligned_context, base_similarity, count_parameters,
                             normalise_positions, view_similarities)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny(**kw) -> PGATConfig:
    """A small random-weight model (identity_init off: the tests below need a model that can fail them)."""
    return PGATConfig(**{"descriptor_dim": 16, "hidden_dim": 16, "num_layers": 2, "num_heads": 2,
                         "pos_mlp_hidden": [8, 16], "identity_init": False, "correction_init": 1.0, **kw})


def walk(batch: int, n: int, seed: int, step: float = 10.0) -> torch.Tensor:
    """(B,n,3) float64 random-walk positions: irregular, so the principal-axis frame is well defined."""
    g = torch.Generator().manual_seed(seed)
    heading = torch.cumsum(torch.randn(batch, n, generator=g, dtype=torch.float64) * 0.6, 1)
    xy = torch.cumsum(step * torch.stack([heading.cos(), heading.sin()], -1), 1)
    z = torch.randn(batch, n, 1, generator=g, dtype=torch.float64)
    return torch.cat([xy, z], -1) + 1000.0


def inputs(batch=3, n=7, m=5, dim=16, seed=0, pad_a=2, pad_b=1):
    g = torch.Generator().manual_seed(seed + 100)
    pa, pb = walk(batch, n, seed), walk(batch, m, seed + 1)
    da, db = torch.randn(batch, n, dim, generator=g), torch.randn(batch, m, dim, generator=g)
    ma, mb = torch.ones(batch, n, dtype=torch.bool), torch.ones(batch, m, dtype=torch.bool)
    ma[0, n - pad_a :] = False
    mb[1, m - pad_b :] = False
    return pa, da, ma, pb, db, mb


def model(seed=0, **kw) -> PGAT:
    torch.manual_seed(seed)
    return PGAT(tiny(**kw)).eval()


def test_parameter_counts():
    paper = count_parameters(PGAT(PGATConfig.paper()))
    small = count_parameters(PGAT(PGATConfig.small()))
    assert abs(paper - 12e6) / 12e6 < 0.15  # the paper: about 12 M
    assert 1e6 < small < paper / 5


def test_input_projection_only_when_widths_differ():
    assert isinstance(PGAT(tiny()).input_proj, torch.nn.Identity)
    assert isinstance(PGAT(tiny(hidden_dim=8)).input_proj, torch.nn.Linear)
    with pytest.raises(ValueError, match="divisible"):
        PGAT(tiny(hidden_dim=10, num_heads=4))


def test_shapes_range_and_padding():
    pa, da, ma, pb, db, mb = inputs()
    out = model()(pa, da, ma, pb, db, mb)
    prob, sim = out["prob"], out["sim"]
    assert prob.shape == sim.shape == (3, 7, 5)
    valid = ma[:, :, None] & mb[:, None, :]
    assert (prob[valid] > 0).all() and (prob[valid] < 1).all()
    assert (sim.abs() <= 1 + 1e-6).all()
    net = model()
    logit = net.logit(base_similarity(da, db), sim, ma, mb)
    torch.testing.assert_close(prob[valid], torch.sigmoid(logit)[valid])
    cosine = model(score_head="cosine")(pa, da, ma, pb, db, mb)
    torch.testing.assert_close(cosine["prob"][valid], 0.5 * cosine["sim"][valid] + 0.5)
    assert (prob[~valid] == 0).all() and (sim[~valid] == 0).all()


def test_attention_weights_last_and_all_layers():
    pa, da, ma, pb, db, mb = inputs()
    net = model()
    plain = net(pa, da, ma, pb, db, mb)
    last = net(pa, da, ma, pb, db, mb, return_attention=True)
    every = net(pa, da, ma, pb, db, mb, return_attention=True, all_layers=True)
    torch.testing.assert_close(last["prob"], plain["prob"], atol=1e-5, rtol=0)  # explicit path == SDPA path
    assert last["intra_a"].shape == (3, 2, 7, 7) and last["inter_ab"].shape == (3, 2, 7, 5)
    assert last["intra_b"].shape == (3, 2, 5, 5) and last["inter_ba"].shape == (3, 2, 5, 7)
    assert every["inter_ba"].shape == (2, 3, 2, 5, 7)
    torch.testing.assert_close(every["intra_a"][-1], last["intra_a"])
    torch.testing.assert_close(last["inter_ab"].sum(-1), torch.ones(3, 2, 7))
    assert (last["inter_ab"][1, :, :, ~mb[1]] == 0).all()  # padded senders get no attention
    assert (last["intra_a"][0, :, :, ~ma[0]] == 0).all()


def test_masked_norm_uses_valid_nodes_only():
    norm = MaskedNorm(4, 1e-5)
    x = torch.randn(1, 6, 4)
    mask = torch.tensor([[True, True, True, False, False, False]])
    y = norm(x, mask)
    v = x[0, :3]
    expected = (v - v.mean()) / torch.sqrt(v.var(unbiased=False) + 1e-5)
    torch.testing.assert_close(y[0, :3], expected)
    x2 = x.clone()
    x2[0, 3:] = 1e6
    torch.testing.assert_close(norm(x2, mask)[0, :3], y[0, :3])


@pytest.mark.parametrize("context", [0, 2])
def test_padding_never_changes_valid_outputs(context):
    pa, da, ma, pb, db, mb = inputs()
    net = model(context=context)
    if context:
        with torch.no_grad():
            net.context_weights.copy_(torch.tensor([0.4, 0.2]))
    ref = net(pa, da, ma, pb, db, mb)["prob"]
    pa2, da2, pb2, db2 = pa.clone(), da.clone(), pb.clone(), db.clone()
    pa2[~ma] = torch.randn_like(pa2[~ma]) * 1e4
    da2[~ma] = torch.randn_like(da2[~ma]) * 100
    pb2[~mb] = float("nan")
    db2[~mb] = float("inf")
    out = net(pa2, da2, ma, pb2, db2, mb)["prob"]
    valid = ma[:, :, None] & mb[:, None, :]
    torch.testing.assert_close(out[valid], ref[valid], atol=1e-6, rtol=0)
    # and a padded subgraph scores like the same subgraph without padding
    alone = net(pa[:1, :5], da[:1, :5], ma[:1, :5], pb[:1], db[:1], mb[:1])["prob"]
    torch.testing.assert_close(alone[0], ref[0, :5], atol=1e-5, rtol=0)


@pytest.mark.parametrize("context", [0, 2])
def test_swapping_subgraphs_transposes_scores(context):
    pa, da, ma, pb, db, mb = inputs(seed=3)
    net = model(seed=1, context=context)
    if context:
        with torch.no_grad():
            net.context_weights.copy_(torch.tensor([0.5, -0.3]))
    ab = net(pa, da, ma, pb, db, mb, return_attention=True)
    ba = net(pb, db, mb, pa, da, ma, return_attention=True)
    torch.testing.assert_close(ba["prob"], ab["prob"].transpose(1, 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(ba["inter_ab"], ab["inter_ba"], atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    "case", ["one_node", "coincident", "one_valid_of_many", "huge_utm_offset"]
)
def test_degenerate_subgraphs_give_no_nan(case):
    pa, da, ma, pb, db, mb = inputs(batch=2, n=6, m=4, seed=5)
    if case == "one_node":
        pa, da, ma = pa[:, :1], da[:, :1], ma[:, :1] | True
    elif case == "coincident":  # sigma = 0
        pa = pa[:, :1].expand_as(pa).clone()
        pb = torch.zeros_like(pb)
    elif case == "one_valid_of_many":
        ma = torch.zeros_like(ma)
        ma[:, 2] = True
    else:
        pa = pa + 5e6
    da.requires_grad_(True)
    net = model(seed=2)
    net.train()
    out = net(pa, da, ma, pb, db, mb, return_attention=True)
    assert all(torch.isfinite(v).all() for v in out.values())
    (out["prob"].sum() + out["sim"].sum()).backward()
    assert torch.isfinite(da.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_empty_subgraph_and_bad_mask_are_rejected():
    pa, da, ma, pb, db, mb = inputs()
    net = model()
    ma[2] = False
    with pytest.raises(ValueError, match="no valid node"):
        net(pa, da, ma, pb, db, mb)
    with pytest.raises(ValueError, match="bool"):
        net(pa, da, ma.float(), pb, db, mb)


def rotate_yaw(pos: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotate (B,N,3) about the vertical axis through a random pivot, one yaw (B,) per subgraph."""
    c, s = yaw.cos()[:, None], yaw.sin()[:, None]
    x, y = pos[..., 0] - 37.0, pos[..., 1] + 12.0
    return torch.stack([c * x - s * y, s * x + c * y, pos[..., 2]], -1)


@torch.no_grad()
def test_yaw_canonicalisation_makes_scores_yaw_invariant():
    pa, da, ma, pb, db, mb = inputs(batch=4, n=12, m=9, seed=7)
    net = model(seed=3)
    ref = net(pa, da, ma, pb, db, mb)["prob"]
    g = torch.Generator().manual_seed(0)
    worst = 0.0
    for _ in range(5):
        ya, yb = (torch.rand(4, generator=g, dtype=torch.float64) * 2 * math.pi for _ in range(2))
        out = net(rotate_yaw(pa, ya), da, ma, rotate_yaw(pb, yb), db, mb)["prob"]
        worst = max(worst, float((out - ref).abs().max()))
    print(f"yaw invariance: max |delta prob| = {worst:.1e}")
    assert worst < 1e-5
    # the check can fail: without canonicalisation a yaw changes the scores
    plain = model(seed=3, yaw_invariant=False)
    yaw = torch.full((4,), 1.0, dtype=torch.float64)
    diff = plain(rotate_yaw(pa, yaw), da, ma, pb, db, mb)["prob"] - plain(pa, da, ma, pb, db, mb)["prob"]
    assert diff.abs().max() > 1e-4


def test_canonical_frame_is_principal_axes():
    pos = walk(2, 15, seed=11)
    mask = torch.ones(2, 15, dtype=torch.bool)
    p = normalise_positions(pos, mask, yaw_invariant=True, min_spread=1e-3, frame="principal_axis")
    assert torch.allclose(p.mean(1), torch.zeros(2, 3, dtype=p.dtype), atol=1e-9)
    cov = torch.einsum("bni,bnj->bij", p[..., :2], p[..., :2])
    assert cov[:, 0, 1].abs().max() < 1e-9 and (cov[:, 0, 0] >= cov[:, 1, 1]).all()
    assert ((p[..., 0] ** 3).sum(1) >= 0).all()
    assert torch.allclose((p**2).sum((1, 2)) / 15, torch.ones(2, dtype=p.dtype))  # unit RMS spread


def test_permuting_nodes_permutes_scores():
    """With order-free position features; the default relative features read the travel order."""
    pa, da, ma, pb, db, mb = inputs(pad_a=0, pad_b=0, seed=9)
    net = model(seed=4, frame="principal_axis")
    ref = net(pa, da, ma, pb, db, mb)["prob"]
    ia, ib = torch.randperm(7), torch.randperm(5)
    out = net(pa[:, ia], da[:, ia], ma[:, ia], pb[:, ib], db[:, ib], mb[:, ib])["prob"]
    torch.testing.assert_close(out, ref[:, ia][:, :, ib], atol=1e-5, rtol=0)


def test_translation_invariance_and_ablations():
    pa, da, ma, pb, db, mb = inputs(seed=2)
    net = model()
    ref = net(pa, da, ma, pb, db, mb)["prob"]
    torch.testing.assert_close(net(pa + 123.4, da, ma, pb - 55.0, db, mb)["prob"], ref, atol=1e-5, rtol=0)
    full = count_parameters(net)
    for flags in ({"use_intra": False}, {"use_inter": False}, {"use_positional_encoding": False}):
        ablated = model(**flags)
        assert count_parameters(ablated) < full
        assert torch.isfinite(ablated(pa, da, ma, pb, db, mb)["prob"]).all()
    no_pos = model(use_positional_encoding=False)
    torch.testing.assert_close(no_pos(pa * 3, da, ma, pb, db, mb)["prob"], no_pos(pa, da, ma, pb, db, mb)["prob"])


@pytest.mark.parametrize("context", [0, 3])
def test_gradients_reach_every_parameter(context):
    pa, da, ma, pb, db, mb = inputs()
    net = model(context=context)
    net(pa, da, ma, pb, db, mb)["prob"].sum().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing
    assert np.isfinite(sum(float(p.grad.abs().sum()) for p in net.parameters()))


def test_identity_init_scores_pairs_as_the_base_descriptor():
    pa, da, ma, pb, db, mb = inputs(seed=3)
    out = model(identity_init=True, score_head="cosine")(pa, da, ma, pb, db, mb)
    cos = torch.nn.functional.normalize(da, dim=-1) @ torch.nn.functional.normalize(db, dim=-1).transpose(1, 2)
    valid = ma[:, :, None] & mb[:, None, :]
    torch.testing.assert_close(out["prob"][valid], (0.5 * cos + 0.5)[valid], atol=1e-5, rtol=0)
    # a narrower hidden width starts from an orthonormal projection of the descriptors, still trainable
    net = model(identity_init=True, hidden_dim=8)
    assert torch.allclose(net.input_proj.weight @ net.input_proj.weight.T, torch.eye(8), atol=1e-5)
    net(pa, da, ma, pb, db, mb)["prob"].sum().backward()
    assert all(blk.fc2.weight.grad.abs().sum() > 0 for layer in net.layers for blk in (layer.intra, layer.inter))
    assert model(identity_init=False).layers[0].intra.fc2.weight.abs().sum() > 0


def test_aligned_context_by_hand_and_untrained_context_is_the_base():
    S = torch.arange(9.0).reshape(1, 3, 3) ** 1.5  # S_ij, any values
    m = torch.ones(1, 3, dtype=torch.bool)
    torch.testing.assert_close(aligned_context(S, m, m, torch.zeros(2)), S)
    C = aligned_context(S, m, m, torch.tensor([1.0]))[0]
    s = S[0]
    forward = s[1, 1] + (s[2, 2] - s[1, 1]) + (s[0, 0] - s[1, 1])  # (1,1) against (2,2) and (0,0)
    backward = s[1, 1] + (s[2, 0] - s[1, 1]) + (s[0, 2] - s[1, 1])  # driven the other way: (2,0) and (0,2)
    assert float(C[1, 1]) == pytest.approx(float(max(forward, backward)))
    assert float(C[0, 0]) == pytest.approx(float(max(s[1, 1], s[0, 0])))  # only (1,1) exists forward, nothing backward
    short = torch.tensor([[True, True, False]])  # padding is no neighbour
    assert float(aligned_context(S, short, m, torch.tensor([1.0]))[0, 1, 1]) == pytest.approx(
        float(max(s[0, 0], s[1, 1] + s[0, 2] - s[1, 1])))
    # an untrained model with context scores exactly as one without (weights 0)
    pa, da, ma, pb, db, mb = inputs(seed=4)
    plain = model(seed=2, correction_init=0.0)(pa, da, ma, pb, db, mb)["prob"]
    ctx = model(seed=2, correction_init=0.0, context=3)(pa, da, ma, pb, db, mb)["prob"]
    torch.testing.assert_close(ctx, plain, atol=0, rtol=0)
    with pytest.raises(ValueError, match="residual"):
        PGAT(tiny(score_head="cosine", context=2))


def views_descriptors(d: torch.Tensor, views: int) -> torch.Tensor:
    """(B,N,E) -> the same split into ``views`` blocks, each scaled to norm 1 / sqrt(views) (as bev-fourier-views)."""
    B, N, E = d.shape
    return (torch.nn.functional.normalize(d.reshape(B, N, views, E // views), dim=-1) / views ** 0.5).reshape(B, N, E)


def test_views_base_term_starts_at_the_mean_and_learns_towards_the_max():
    pa, da, ma, pb, db, mb = inputs(seed=5)
    da, db = views_descriptors(da, 4), views_descriptors(db, 4)
    per_view = view_similarities(da, db, 4)  # (B,N,M,4)
    assert per_view.shape == (3, 7, 5, 4)
    torch.testing.assert_close(per_view.mean(-1), base_similarity(da, db), atol=1e-6, rtol=0)
    # untrained (u = 0) the model with views scores exactly as the one without: the base is the plain cosine
    plain = model(seed=2, correction_init=0.0)(pa, da, ma, pb, db, mb)["prob"]
    net = model(seed=2, correction_init=0.0, views=4)
    torch.testing.assert_close(net(pa, da, ma, pb, db, mb)["prob"], plain, atol=1e-6, rtol=0)
    with torch.no_grad():
        net.view_weight.fill_(1.0)  # u = 1: the best-agreeing view alone
    sim = torch.zeros(3, 7, 5)
    logit = net.logit(net.base_terms(da, db), sim, ma, mb)
    expected = net.log_base_scale.exp() * per_view.amax(-1) + net.logit_bias
    torch.testing.assert_close(logit, expected, atol=1e-5, rtol=0)
    net(pa, da, ma, pb, db, mb)["prob"].sum().backward()
    assert net.view_weight.grad is not None and float(net.view_weight.grad.abs()) > 0
    with pytest.raises(ValueError, match="multiple of views"):
        PGAT(tiny(views=3))
    with pytest.raises(ValueError, match="residual"):
        PGAT(tiny(score_head="cosine", views=2))
