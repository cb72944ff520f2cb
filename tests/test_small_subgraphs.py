"""P-GAT on small and symmetric subgraphs: padding and rigid frame changes move no probability.

The principal-axis frame of older checkpoints flips for 2-3 nodes, straight lines and squares; the
default relative position features have no frame to flip. Each case is checked with the correction of
the residual head switched on (``correction_init=1``), so the positional part is what is tested.
"""

import math

import pytest
import torch

from pgat_slam.place.model import PGAT, PGATConfig, base_similarity

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TOL = 1e-4  # the bound on any probability change


def net(seed: int = 0, **kw) -> PGAT:
    torch.manual_seed(seed)
    cfg = PGATConfig(**{"descriptor_dim": 16, "hidden_dim": 16, "num_layers": 2, "num_heads": 2,
                        "pos_mlp_hidden": [16, 32], "correction_init": 1.0, **kw})
    model = PGAT(cfg).eval()
    with torch.no_grad():  # a sharper positional MLP than the default init, so position changes show
        for lin in model.pos_mlp:
            if isinstance(lin, torch.nn.Linear):
                lin.weight.mul_(3.0)
    return model


def layouts() -> dict[str, torch.Tensor]:
    """(n,3) float64 keynode positions in travel order, metres."""
    line = lambda n: torch.tensor([[10.0 * i, 0.0, 0.0] for i in range(n)], dtype=torch.float64)
    return {
        "1 node": line(1),
        "2 nodes": line(2),
        "3 nodes on a line": line(3),
        "4 nodes on a line": line(4),
        "3 nodes, bent": torch.tensor([[0.0, 0, 0], [10, 0, 0], [10, 10, 0.5]], dtype=torch.float64),
        "square": torch.tensor([[0.0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], dtype=torch.float64),
        "square, closed": torch.tensor([[0.0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [0, 0, 0]],
                                       dtype=torch.float64),
        "8-node line": line(8),
    }


def rigid(pos: torch.Tensor, yaw: float, shift: tuple[float, float, float]) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=pos.dtype)
    return pos @ rot.T + torch.tensor(shift, dtype=pos.dtype)


def pad(pos: torch.Tensor, desc: torch.Tensor, extra: int, fill: float = 0.0):
    """(1,n+extra,...) tensors and mask: ``extra`` trailing padding rows holding ``fill``."""
    n = len(pos)
    p = torch.cat([pos, torch.full((extra, 3), fill, dtype=pos.dtype)])[None]
    d = torch.cat([desc, torch.full((extra, desc.shape[1]), fill)])[None]
    m = torch.arange(n + extra)[None] < n
    return p, d, m


def scores(model: PGAT, pa, da, pb, db, pad_a: int = 0, pad_b: int = 0, fill: float = 0.0) -> torch.Tensor:
    a, b = pad(pa, da, pad_a, fill), pad(pb, db, pad_b, fill)
    prob = model(a[0], a[1], a[2], b[0], b[1], b[2])["prob"][0]
    return prob[: len(pa), : len(pb)]


@pytest.fixture(scope="module")
def other() -> tuple[torch.Tensor, torch.Tensor]:
    """The second subgraph of every pair: an irregular 5-node walk and its descriptors."""
    g = torch.Generator().manual_seed(5)
    pos = torch.tensor([[0.0, 0, 0], [9, 3, 0.2], [17, 8, 0.1], [22, 16, 0.4], [30, 19, 0.3]], dtype=torch.float64)
    return pos + 500.0, torch.randn(5, 16, generator=g)


@pytest.mark.parametrize("name", list(layouts()))
@torch.no_grad()
def test_padding_moves_no_probability(name, other):
    pos, (pb, db) = layouts()[name] + 1234.5, other
    da = torch.randn(len(pos), 16, generator=torch.Generator().manual_seed(1))
    model = net()
    ref = scores(model, pos, da, pb, db)
    for extra, fill in ((1, 0.0), (3, 0.0), (7, 1e4), (2, -3.0)):
        worst = float((scores(model, pos, da, pb, db, extra, extra + 1, fill) - ref).abs().max())
        assert worst <= TOL, f"{name}: {extra} padding rows of {fill} move a probability by {worst:.2e}"


@pytest.mark.parametrize("name", list(layouts()))
@torch.no_grad()
def test_rigid_frame_changes_move_no_probability(name, other):
    pos, (pb, db) = layouts()[name], other
    da = torch.randn(len(pos), 16, generator=torch.Generator().manual_seed(2))
    model = net(seed=1)
    ref = scores(model, pos, da, pb, db)
    # yaws include the quarter and half turns that map a square and a line onto themselves
    for yaw in (0.5 * math.pi, math.pi, 1.5 * math.pi, 1e-7, 0.3, 2.0, -1.1):
        for shift in ((0.0, 0.0, 0.0), (1e3, -2e3, 5.0), (0.1, 0.2, 0.0)):
            a = scores(model, rigid(pos, yaw, shift), da, rigid(pb, -0.7 * yaw, shift), db)
            worst = float((a - ref).abs().max())
            assert worst <= TOL, f"{name}: yaw {yaw:.2f} shift {shift} moves a probability by {worst:.2e}"


@torch.no_grad()
def test_the_principal_axis_frame_flips_so_the_tests_can_fail(other):
    """The older frame breaks the same checks on symmetric layouts (so they can fail)."""
    pb, db = other
    model = net(seed=1, frame="principal_axis")
    worst = 0.0
    for name in ("2 nodes", "3 nodes on a line", "square"):
        pos = layouts()[name]
        da = torch.randn(len(pos), 16, generator=torch.Generator().manual_seed(2))
        ref = scores(model, pos, da, pb, db)
        for yaw in (1e-7, 0.5 * math.pi, math.pi):
            worst = max(worst, float((scores(model, rigid(pos, yaw, (0.1, 0.2, 0.0)), da, pb, db) - ref).abs().max()))
    assert worst > 10 * TOL


@torch.no_grad()
def test_relative_features_are_continuous_in_the_input(other):
    """A tiny move of one node (1e-6 m) moves the probabilities by far less than TOL, for every layout."""
    pb, db = other
    model = net(seed=2)
    g = torch.Generator().manual_seed(3)
    for name, pos in layouts().items():
        da = torch.randn(len(pos), 16, generator=g)
        ref = scores(model, pos, da, pb, db)
        moved = pos + 1e-6 * torch.randn(pos.shape, generator=g, dtype=pos.dtype)
        assert float((scores(model, moved, da, pb, db) - ref).abs().max()) <= TOL, name


@torch.no_grad()
def test_untrained_residual_head_ranks_exactly_as_the_base():
    """correction_init = 0: every query node orders the database nodes as the base cosine does."""
    g = torch.Generator().manual_seed(4)
    pa = torch.cumsum(torch.randn(2, 9, 3, generator=g, dtype=torch.float64) * 5, 1)
    pb = torch.cumsum(torch.randn(2, 11, 3, generator=g, dtype=torch.float64) * 5, 1)
    da, db = torch.randn(2, 9, 16, generator=g), torch.randn(2, 11, 16, generator=g)
    ma, mb = torch.ones(2, 9, dtype=torch.bool), torch.ones(2, 11, dtype=torch.bool)
    for identity_init in (False, True):
        torch.manual_seed(0)
        model = PGAT(PGATConfig(descriptor_dim=16, hidden_dim=16, num_layers=2, num_heads=2,
                                identity_init=identity_init)).eval()
        prob = model(pa, da, ma, pb, db, mb)["prob"]
        base = base_similarity(da, db)
        for dim in (-1, -2):  # database order per query node, and query order per database node
            assert torch.equal(torch.argsort(prob, dim=dim, descending=True, stable=True),
                               torch.argsort(base, dim=dim, descending=True, stable=True))
    # once the correction has a weight, P-GAT's features change the order (the check can fail)
    with torch.no_grad():
        model.correction.fill_(30.0)
    moved = model(pa, da, ma, pb, db, mb)["prob"]
    assert not torch.equal(moved.argsort(-1), base.argsort(-1))
