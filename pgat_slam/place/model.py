"""P-GAT: the pose-graph attentional graph network (Ramezani et al., 2023), in one file.

The modules follow the paper's figure: position normalisation -> positional MLP added to the descriptor ->
L layers of (intra-subgraph self-attention, inter-subgraph cross-attention), each an update
``x <- x + MLP([x || m])`` -> final projection -> cosine similarity ``s_ij`` -> ``p_ij = 0.5 s_ij + 0.5``.

Differences from the reference code, on purpose:
- the normalisation inside the update MLP uses only valid (non-padding) nodes, so padding never changes a
  valid output;
- the inter block updates both subgraphs from the same state (LightGlue-style), so swapping the two inputs
  transposes the score matrix;
- centroid, spread and attention are masked and guarded: one-node or coincident subgraphs give no NaN;
- yaw invariance (``yaw_invariant``), by one of two position features (``frame``):
  "relative" (default): per node, its along-track coordinate (cumulative distance between consecutive
  valid nodes, centred on the subgraph's mean), its horizontal distance to the centroid and its height,
  all divided by the spread. These are invariant to any rotation about z and continuous in the input:
  no frame is chosen, so nothing flips for 1-3 nodes, straight lines or squares. Nodes must be in travel
  order (as subgraphs are built). "principal_axis" (checkpoints written before ``frame`` existed): the
  centred xy positions rotated into their principal-axis frame, the sign of the major axis chosen so the
  third moment along it is positive. That frame is ill-defined for near-isotropic spreads and the sign for
  near point-symmetric layouts: there a small change of input flips it by 90 or 180 degrees;
- the score head (``score_head``): "residual" (default) scores a node pair with
  ``logit_ij = a cos(d_i, d_j) + g cos(f_i, f_j) + b`` (d: the input descriptors, f: P-GAT's final
  features; a > 0, g and b learned; g starts at ``correction_init``, 0 by default), ``p_ij = sigmoid``:
  an untrained model ranks every pair exactly as the base descriptor does, and training learns how far to
  move away from it. "cosine" (the paper, and checkpoints written before ``score_head`` existed):
  ``p_ij = 0.5 cos(f_i, f_j) + 0.5``;
- ``context`` L > 0 (residual head only; 0 by default): the base term compares the two subgraphs along
  their travel order as well, ``cos(d_i, d_j)`` replaced by :func:`aligned_context`, the pair's cosine moved
  towards those of its aligned neighbours (i +- k with j +- k, or with j -+ k for a place driven the other
  way), by learned weights w_1..w_L that start at 0, so the untrained model is still exactly the base. The
  paper leaves it to attention to find that the neighbours of a matching pair match too; this gives the
  model that comparison directly (on KITTI the mean cosine of a few aligned neighbours alone lifts the
  bev-polar base's recall: docs/results/kitti_bev.md).
- ``views`` V > 1 (residual head only): the descriptors concatenate V equal views of each place (the
  ``"bev-fourier-views"`` encoder: the scene seen from the sensor and from a few metres to either side, each
  view's vector scaled to norm 1 / sqrt(V)), so their cosine is the mean of the views' cosines. The base
  term is then ``cos + u (max_v - cos)`` with a weight u that starts at 0 (the untrained model is still
  exactly the base): how far to trust the best-agreeing view, which is how a road driven the other way a
  lane or two across is recognised. Short trainings move u little; the selection can set it from a grid
  (``train.view_grid``; README, "Lateral views").
Positions are world-frame metres with z up; pass float64 for large (e.g. UTM) coordinates: normalisation
runs in the positions' dtype before the cast to the feature dtype.
"""

from __future__ import annotations

import itertools
import math
import pickle
from pathlib import Path

from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from torch import nn


CHECKPOINT_FORMAT = "pgat-slam-checkpoint/1"  # written by pgat_slam.learning.training.save_checkpoint


class PGATConfig(BaseModel):
    """Architecture of the P-GAT model."""

    model_config = ConfigDict(extra="forbid")

    descriptor_dim: int = Field(256, ge=1, description="E, dimension of the input global descriptors")
    hidden_dim: int | None = Field(
        None, ge=1, description="width of the attention layers; None = descriptor_dim (no input projection)"
    )
    output_dim: int | None = Field(None, ge=1, description="width of the final projection; None = hidden width")
    num_layers: int = Field(9, ge=0, description="L, number of (intra, inter) layers")
    num_heads: int = Field(4, ge=1, description="attention heads; must divide the hidden width")
    pos_dim: int = Field(3, ge=1, le=3, description="position coordinates used (2 = xy only, 3 = xyz)")
    pos_mlp_hidden: list[int] = Field([32, 64, 128], description="hidden widths of the positional MLP")
    ffn_hidden: int | None = Field(None, ge=1, description="hidden width of the update MLP; None = 2 x hidden")
    use_positional_encoding: bool = Field(True, description="add the positional MLP output to the descriptors")
    use_intra: bool = Field(True, description="intra-subgraph (self) attention blocks")
    use_inter: bool = Field(True, description="inter-subgraph (cross) attention blocks")
    yaw_invariant: bool = Field(True, description="make the position features invariant to yaw (see frame)")
    frame: Literal["relative", "principal_axis"] = Field(
        "relative", description="yaw-invariant position features: rotation-free relative features, or the "
        "principal-axis frame (older checkpoints; flips for small or symmetric subgraphs)"
    )
    score_head: Literal["residual", "cosine"] = Field(
        "residual", description="residual: base cosine + learned correction (starts as the base); cosine: the paper's"
    )
    correction_init: float = Field(0.0, description="residual head: initial weight g of P-GAT's correction")
    base_scale_init: float = Field(10.0, gt=0, description="residual head: initial weight a of the base cosine")
    context: int = Field(0, ge=0, le=16, description="residual head: aligned neighbours +-1..L compared along the "
                         "subgraphs' travel order (aligned_context); 0 = the pair's own cosine only")
    views: int = Field(1, ge=1, description="residual head: equal views the descriptors concatenate (multi-view "
                       "encoders); V > 1 lets the base term move from the views' mean cosine towards their max")
    identity_init: bool = Field(
        False, description="start as the base descriptor: untrained, p_ij = 0.5 cos(d_i, d_j) + 0.5 (see PGAT)"
    )
    min_spread: float = Field(1e-3, gt=0, description="metres; floor of the spread sigma (one-node subgraphs)")
    norm_eps: float = Field(1e-5, gt=0, description="epsilon of the masked normalisation")
    prob_eps: float = Field(1e-6, gt=0, lt=0.5, description="probabilities are clamped to (eps, 1 - eps)")

    @property
    def width(self) -> int:
        return self.hidden_dim or self.descriptor_dim

    @classmethod
    def paper(cls, **overrides) -> PGATConfig:
        """The paper's configuration: E = 256, 9 layers, 4 heads (about 12 M parameters)."""
        return cls(**overrides)

    @classmethod
    def small(cls, **overrides) -> PGATConfig:
        """A CPU-sized model: 256-d input projected to width 128, 4 layers (about 1.4 M parameters)."""
        return cls(**{"hidden_dim": 128, "num_layers": 4, **overrides})


# Checkpoints written before these model_config keys existed were trained with these values.
LEGACY_MODEL_CONFIG = {"frame": "principal_axis", "score_head": "cosine"}


def normalise_positions(
    pos: torch.Tensor,
    mask: torch.Tensor,
    yaw_invariant: bool,
    min_spread: float,
    frame: Literal["relative", "principal_axis"] = "principal_axis",
) -> torch.Tensor:
    """Position features per subgraph, over valid nodes only; padded rows are 0.

    pos (B,N,3), mask (B,N) bool -> (B,N,3). With t = pos - c (c the masked centroid) and sigma the RMS
    of |t| (floored at min_spread): without yaw invariance t / sigma; "principal_axis": R t / sigma, R the
    yaw canonicalisation of the module docstring; "relative": (s, r, z) / sigma with s the centred
    along-track coordinate, r = |t_xy| and z = t_z (valid nodes must come first, in travel order).
    """
    m = mask[..., None].to(pos.dtype)  # (B,N,1)
    count = m.sum(1, keepdim=True).clamp_min(1.0)  # (B,1,1)
    t = (pos - (pos * m).sum(1, keepdim=True) / count) * m  # (B,N,3) centred, padding zeroed
    sigma = ((t**2).sum((1, 2), keepdim=True) / count).sqrt().clamp_min(min_spread)  # (B,1,1)
    if yaw_invariant and frame == "relative":
        step = (pos[:, 1:] - pos[:, :-1]).norm(dim=-1) * (mask[:, 1:] & mask[:, :-1]).to(pos.dtype)  # (B,N-1)
        s = torch.cat([pos.new_zeros(len(pos), 1), step.cumsum(1)], 1)  # (B,N) travel from the first node
        s = (s - (s * m[..., 0]).sum(1, keepdim=True) / count[:, 0]) * m[..., 0]  # centred, padding zeroed
        r = t[..., :2].square().sum(-1).add(1e-30).sqrt() * m[..., 0]  # (B,N); the 1e-30 keeps the gradient finite
        return torch.stack([s, r, t[..., 2]], dim=-1) / sigma
    if yaw_invariant:
        x, y = t[..., 0], t[..., 1]  # (B,N)
        n = count[:, 0]  # (B,1)
        cxx, cyy, cxy = ((u * w).sum(1, keepdim=True) / n for u, w in ((x, x), (y, y), (x, y)))
        theta = 0.5 * torch.atan2(2 * cxy, cxx - cyy)  # (B,1) angle of the major axis
        c, s = torch.cos(theta), torch.sin(theta)
        u, v = c * x + s * y, -s * x + c * y
        flip = torch.where((u**3).sum(1, keepdim=True) < 0, -1.0, 1.0).to(pos.dtype)  # proper rotation by pi
        t = torch.stack([flip * u, flip * v, t[..., 2]], dim=-1)
    return t / sigma


class MLP(nn.Sequential):
    """Linear layers with ReLU in between (none after the last)."""

    def __init__(self, widths: list[int]):
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            layers.append(nn.Linear(a, b))
            if i < len(widths) - 2:
                layers.append(nn.ReLU())
        super().__init__(*layers)


class MaskedNorm(nn.Module):
    """Normalise each subgraph's features by one mean and std over its valid nodes and all channels.

    The paper's customised layer norm, with padding excluded from both statistics (the reference included
    padded entries in the mean), followed by a per-channel affine.
    """

    def __init__(self, channels: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:  # x (B,N,C), mask (B,N)
        m = mask[..., None].to(x.dtype)
        count = m.sum(1, keepdim=True).clamp_min(1.0) * x.shape[-1]  # (B,1,1) valid entries
        mean = (x * m).sum((1, 2), keepdim=True) / count
        var = (((x - mean) * m) ** 2).sum((1, 2), keepdim=True) / count
        return (x - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias


class Attention(nn.Module):
    """Multi-head scaled dot-product attention of receiver nodes over sender nodes (paper Eq. 3-4)."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"hidden width {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(
        self, x: torch.Tensor, s: torch.Tensor, mask_s: torch.Tensor, return_weights: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """x (B,N,D) receivers, s (B,M,D) senders, mask_s (B,M) -> messages (B,N,D), weights (B,H,N,M)."""
        B, N, D = x.shape
        M, H = s.shape[1], self.num_heads
        q = self.q(x).view(B, N, H, D // H).transpose(1, 2)  # (B,H,N,d)
        k, v = self.kv(s).view(B, M, 2, H, D // H).permute(2, 0, 3, 1, 4)  # 2 x (B,H,M,d)
        keep = mask_s[:, None, None, :]  # (B,1,1,M), True = attend
        weights = None
        if return_weights:
            logits = (q @ k.transpose(-1, -2)) / math.sqrt(D // H)
            weights = logits.masked_fill(~keep, float("-inf")).softmax(-1)  # (B,H,N,M)
            m = weights @ v
        else:
            m = F.scaled_dot_product_attention(q, k, v, attn_mask=keep)
        return self.out(m.transpose(1, 2).reshape(B, N, D)), weights


class AttentionalBlock(nn.Module):
    """One message-passing step: x <- x + MLP([x || m]) with m = Attention(x, senders)."""

    def __init__(self, dim: int, num_heads: int, ffn_hidden: int, eps: float):
        super().__init__()
        self.attn = Attention(dim, num_heads)
        self.fc1 = nn.Linear(2 * dim, ffn_hidden)
        self.norm = MaskedNorm(ffn_hidden, eps)
        self.fc2 = nn.Linear(ffn_hidden, dim)

    def forward(self, x, s, mask_x, mask_s, return_weights=False):  # x (B,N,D), s (B,M,D)
        m, w = self.attn(x, s, mask_s, return_weights)
        h = torch.relu(self.norm(self.fc1(torch.cat([x, m], -1)), mask_x))
        return x + self.fc2(h), w


class PGATLayer(nn.Module):
    """Intra block (self-attention within each subgraph), then inter block (cross-attention).

    Both blocks are shared by the two subgraphs, and the inter block computes both sides' messages from the
    same state before updating either, so the layer is symmetric in (A, B).
    """

    def __init__(self, cfg: PGATConfig):
        super().__init__()
        args = (cfg.width, cfg.num_heads, cfg.ffn_hidden or 2 * cfg.width, cfg.norm_eps)
        self.intra = AttentionalBlock(*args) if cfg.use_intra else None
        self.inter = AttentionalBlock(*args) if cfg.use_inter else None

    def forward(self, xa, xb, ma, mb, return_weights=False):
        att = {}
        if self.intra is not None:
            xa, att["intra_a"] = self.intra(xa, xa, ma, ma, return_weights)
            xb, att["intra_b"] = self.intra(xb, xb, mb, mb, return_weights)
        if self.inter is not None:
            xa_new, att["inter_ab"] = self.inter(xa, xb, ma, mb, return_weights)
            xb, att["inter_ba"] = self.inter(xb, xa, mb, ma, return_weights)
            xa = xa_new
        return xa, xb, att


class PGAT(nn.Module):
    """Scores every keynode pair of two subgraphs: p_ij = probability that A_i and B_j are the same place."""

    def __init__(self, cfg: PGATConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or PGATConfig.paper()
        w = cfg.width
        self.input_proj = nn.Linear(cfg.descriptor_dim, w) if w != cfg.descriptor_dim else nn.Identity()
        self.pos_mlp = MLP([cfg.pos_dim, *cfg.pos_mlp_hidden, w]) if cfg.use_positional_encoding else None
        self.layers = nn.ModuleList(PGATLayer(cfg) for _ in range(cfg.num_layers))
        self.final_proj = nn.Linear(w, cfg.output_dim or w)
        if cfg.score_head == "residual":  # logit = exp(log_a) cos(d) + g cos(f) + b, see module docstring
            self.log_base_scale = nn.Parameter(torch.tensor(math.log(cfg.base_scale_init)))
            self.correction = nn.Parameter(torch.tensor(float(cfg.correction_init)))
            self.logit_bias = nn.Parameter(torch.tensor(-0.5 * cfg.base_scale_init))
            if cfg.context:
                self.context_weights = nn.Parameter(torch.zeros(cfg.context))  # w_1..w_L, 0 = the base
            if cfg.views > 1:
                if cfg.descriptor_dim % cfg.views:
                    raise ValueError(f"descriptor_dim {cfg.descriptor_dim} is not a multiple of views {cfg.views}")
                self.view_weight = nn.Parameter(torch.zeros(()))  # u, 0 = the views' mean = the base
        elif cfg.context or cfg.views > 1:
            raise ValueError("context and views need the residual score head")
        if cfg.identity_init:
            self._init_as_identity()

    @classmethod
    def from_checkpoint(cls, path: str | Path, map_location: str | torch.device = "cpu") -> PGAT:
        """The model of a checkpoint, in eval mode (``load_checkpoint`` also returns its metadata)."""
        return load_checkpoint(path, map_location)[0]

    @torch.no_grad()
    def _init_as_identity(self) -> None:
        """Make the untrained network score pairs as its base descriptor does.

        The last layer of every update MLP and of the positional MLP starts at zero (each block then
        passes x through unchanged), the final projection at the identity, and a non-square input projection
        at orthonormal rows. An untrained model's p_ij is 0.5 cos(d_i, d_j) + 0.5 exactly when the widths
        match (a projected version of it otherwise), so training refines the base ranking instead of
        first having to recover it from random weights. The reference code initialises at random, and so
        does the default here: measured on held-out simulated worlds (docs/results/place_recognition.md), starting at
        the base's ranking did not survive training with the paper's unbalanced BCE; the balanced loss
        (``TrainConfig.balanced_loss``) is what helped.
        """
        blocks = [blk for layer in self.layers for blk in (layer.intra, layer.inter) if blk is not None]
        last = [blk.fc2 for blk in blocks] + ([self.pos_mlp[-1]] if self.pos_mlp is not None else [])
        for lin in last:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)
        for lin in (self.input_proj, self.final_proj):
            if isinstance(lin, nn.Linear):
                nn.init.orthogonal_(lin.weight) if lin.weight.shape[0] != lin.weight.shape[1] else nn.init.eye_(lin.weight)
                nn.init.zeros_(lin.bias)

    def base_terms(self, desc_a: torch.Tensor, desc_b: torch.Tensor) -> torch.Tensor:
        """What the residual head's base term is made of: the descriptors' cosine (B,N,M), or with ``views``
        V > 1 the views' cosines and then the descriptors' cosine (B,N,M,V+1). desc_* (B,N,E) / (B,M,E)."""
        base = base_similarity(desc_a, desc_b)
        if self.cfg.views == 1:
            return base
        return torch.cat([view_similarities(desc_a, desc_b, self.cfg.views), base[..., None]], -1)

    def logit(self, base: torch.Tensor, sim: torch.Tensor, mask_a: torch.Tensor, mask_b: torch.Tensor) -> torch.Tensor:
        """Residual head: a C_ij + g sim_ij + b; C = base (``base_terms``; with views, cos + u (max_v - cos)), or
        its aligned context. (B,N,M) or (B,N,M,V+1), (B,N,M), (B,N), (B,M) -> (B,N,M)."""
        if self.cfg.views > 1:
            cos = base[..., -1]
            base = cos + self.view_weight * (base[..., :-1].amax(-1) - cos)
        if self.cfg.context:
            base = aligned_context(base, mask_a, mask_b, self.context_weights)
        return self.log_base_scale.exp() * base + self.correction * sim + self.logit_bias

    def encode(self, pos: torch.Tensor, desc: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Positional-aware descriptors X = proj(D) + MLP(p): (B,N,3), (B,N,E), (B,N) -> (B,N,W)."""
        desc = torch.where(mask[..., None], desc, 0.0)  # padding may hold anything, even NaN
        x = self.input_proj(desc)
        if self.pos_mlp is not None:
            pos = torch.where(mask[..., None], pos, 0.0)
            p = normalise_positions(pos, mask, self.cfg.yaw_invariant, self.cfg.min_spread, self.cfg.frame)
            x = x + self.pos_mlp(p[..., : self.cfg.pos_dim].to(x.dtype))
        return x

    def forward(
        self,
        pos_a: torch.Tensor,
        desc_a: torch.Tensor,
        mask_a: torch.Tensor,
        pos_b: torch.Tensor,
        desc_b: torch.Tensor,
        mask_b: torch.Tensor,
        return_attention: bool = False,
        all_layers: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Score subgraph pairs.

        pos_* (B,N,3) / (B,M,3) metres, desc_* (B,N,E) / (B,M,E), mask_* (B,N) / (B,M) bool, True = valid.
        Returns prob (B,N,M) in (eps, 1-eps) and sim (B,N,M) in [-1, 1], both 0 where either node is
        padding, and desc_a (B,N,O), desc_b (B,M,O), the final node features. With return_attention, also
        intra_a (B,H,N,N), intra_b (B,H,M,M), inter_ab (B,H,N,M), inter_ba (B,H,M,N) of the last layer,
        or of every layer stacked on a leading axis (L,B,H,...) when all_layers is set.
        """
        for name, mask in (("mask_a", mask_a), ("mask_b", mask_b)):
            if mask.dtype != torch.bool:
                raise ValueError(f"{name} must be a bool tensor, got {mask.dtype}")
            if not bool(mask.any(1).all()):
                raise ValueError(f"{name} has a subgraph with no valid node")
        xa, xb = self.encode(pos_a, desc_a, mask_a), self.encode(pos_b, desc_b, mask_b)
        per_layer: list[dict[str, torch.Tensor]] = []
        for layer in self.layers:
            xa, xb, att = layer(xa, xb, mask_a, mask_b, return_attention)
            per_layer.append(att)
        fa = F.normalize(self.final_proj(xa), dim=-1)  # (B,N,O)
        fb = F.normalize(self.final_proj(xb), dim=-1)  # (B,M,O)
        valid = mask_a[:, :, None] & mask_b[:, None, :]  # (B,N,M)
        sim = torch.where(valid, fa @ fb.transpose(1, 2), 0.0)
        eps = self.cfg.prob_eps
        if self.cfg.score_head == "residual":
            prob = torch.sigmoid(self.logit(self.base_terms(desc_a, desc_b), sim, mask_a, mask_b))
        else:
            prob = 0.5 * sim + 0.5
        prob = torch.where(valid, prob.clamp(eps, 1 - eps), 0.0)
        out = {"prob": prob, "sim": sim, "desc_a": fa, "desc_b": fb}
        if return_attention and per_layer:
            if all_layers:
                out |= {k: torch.stack([a[k] for a in per_layer]) for k in per_layer[0]}
            else:
                out |= per_layer[-1]
        return out


    # -- the live detector's path: per-subgraph work done once, the pairs' work in fused calls -------------
    @property
    def prepares_first_intra(self) -> bool:
        """Whether ``prepare`` includes the first layer's intra block (not when it is also the last layer,
        whose attention weights ``match`` may have to return)."""
        return len(self.layers) > 1 and self.layers[0].intra is not None

    def prepare(self, pos: torch.Tensor, desc: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """What depends on one subgraph alone: encode, then the first intra block. (B,N,3), (B,N,E), (B,N) -> (B,N,W).

        The result depends only on the subgraph's own nodes (positions, descriptors), so a caller may keep
        it for a subgraph that recurs across queries and pass it to ``match`` with any partner.
        """
        x = self.encode(pos, desc, mask)
        if self.prepares_first_intra:
            x, _ = _block(self.layers[0].intra, x, False, *_masks(mask, x.dtype))
        return x

    def match(self, xa: torch.Tensor, xb: torch.Tensor, mask_a: torch.Tensor, mask_b: torch.Tensor,
              return_attention: bool = False, base: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``forward`` from two prepared states: xa (B,N,W), xb (B,M,W) from ``prepare``; same outputs.

        The residual score head also needs the input descriptors' cosine similarity, which the prepared
        states no longer hold: pass it as ``base``, ``self.base_terms(desc_a, desc_b)`` ((B,N,M), or (B,N,M,V+1)
        with views).

        Both subgraphs go through each block in one call: they are padded to P = max(N, M) nodes and stacked
        on the batch axis, A then B, (2B,P,W). An intra block then attends within each half, an inter block
        from each half to the other (the senders are the stack with its halves swapped). Padding never
        changes a valid output (masked attention and normalisation), so this equals two separate calls.
        Attention weights, when asked for, are those of the last layer only (``forward``'s default).
        """
        if self.cfg.score_head != "cosine" and base is None:
            raise ValueError(f"PGAT.match with the '{self.cfg.score_head}' score head needs base (the input "
                             "descriptors' cosine similarity)")
        B, N, M = xa.shape[0], xa.shape[1], xb.shape[1]
        P = max(N, M)
        x = torch.cat([F.pad(xa, (0, 0, 0, P - N)), F.pad(xb, (0, 0, 0, P - M))])  # (2B,P,W)
        mask = torch.cat([F.pad(mask_a, (0, P - N)), F.pad(mask_b, (0, P - M))])  # (2B,P)
        valid, count, bias = _masks(mask, x.dtype)
        swapped_bias = torch.cat([bias[B:], bias[:B]])  # the other subgraph's senders
        att: dict[str, torch.Tensor] = {}
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            weights = return_attention and i == last
            if layer.intra is not None and not (i == 0 and self.prepares_first_intra):
                x, w = _block(layer.intra, x, False, valid, count, bias)
                if weights:
                    att |= {"intra_a": w[:B, :, :N, :N], "intra_b": w[B:, :, :M, :M]}
            if layer.inter is not None:
                x, w = _block(layer.inter, x, True, valid, count, swapped_bias)
                if weights:
                    att |= {"inter_ab": w[:B, :, :N, :M], "inter_ba": w[B:, :, :M, :N]}
        fa = F.normalize(self.final_proj(x[:B, :N]), dim=-1)  # (B,N,O)
        fb = F.normalize(self.final_proj(x[B:, :M]), dim=-1)  # (B,M,O)
        valid = mask_a[:, :, None] & mask_b[:, None, :]  # (B,N,M)
        sim = torch.where(valid, fa @ fb.transpose(1, 2), 0.0)
        eps = self.cfg.prob_eps
        if self.cfg.score_head == "residual":
            prob = torch.sigmoid(self.logit(base, sim, mask_a, mask_b))
        else:
            prob = 0.5 * sim + 0.5
        prob = torch.where(valid, prob.clamp(eps, 1 - eps), 0.0)
        return {"prob": prob, "sim": sim, "desc_a": fa, "desc_b": fb} | att


def aligned_context(base: torch.Tensor, mask_a: torch.Tensor, mask_b: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The base cosine of each pair moved towards its aligned neighbours': (B,N,M), (B,N), (B,M), (L,) -> (B,N,M).

    Nodes are in travel order. Forward, pair (i, j) is compared with (i + s k, j + s k), s = +-1, k = 1..L
    (both subgraphs driven the same way); backward with (i + s k, j - s k) (the other way). Each direction gives
    C_ij = S_ij + sum_k w_k sum_s [both nodes valid] (S_neighbour - S_ij), so a neighbour outside a subgraph or
    on padding leaves S_ij as it is, and w = 0 gives S exactly; the pair takes the larger of the two directions.
    """
    B, N, M = base.shape
    L = weights.shape[0]
    S = F.pad(base, (L, L, L, L))  # (B, N+2L, M+2L), neighbours beyond the ends are padding
    va = F.pad(mask_a, (L, L))  # (B, N+2L)
    vb = F.pad(mask_b, (L, L))
    out = []
    for direction in (1, -1):
        c = base
        for k in range(1, L + 1):
            for s in (1, -1):
                di, dj = s * k, direction * s * k
                nb = S[:, L + di : L + di + N, L + dj : L + dj + M]
                ok = va[:, L + di : L + di + N, None] & vb[:, None, L + dj : L + dj + M]
                c = c + weights[k - 1] * torch.where(ok, nb - base, 0.0)
        out.append(c)
    return torch.maximum(out[0], out[1])


def base_similarity(desc_a: torch.Tensor, desc_b: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of the input descriptors, (B,N,E), (B,M,E) -> (B,N,M) (padding: anything finite)."""
    da = F.normalize(torch.nan_to_num(desc_a), dim=-1)
    db = F.normalize(torch.nan_to_num(desc_b), dim=-1)
    return da @ db.transpose(1, 2)


def view_similarities(desc_a: torch.Tensor, desc_b: torch.Tensor, views: int) -> torch.Tensor:
    """Cosine similarity view by view of descriptors that concatenate ``views`` equal views:
    (B,N,E), (B,M,E) -> (B,N,M,V). With each view scaled to norm 1 / sqrt(V) their mean is ``base_similarity``."""
    B, N, E = desc_a.shape
    da = F.normalize(torch.nan_to_num(desc_a).reshape(B, N, views, E // views), dim=-1)
    db = F.normalize(torch.nan_to_num(desc_b).reshape(desc_b.shape[0], desc_b.shape[1], views, E // views), dim=-1)
    return torch.einsum("bnve,bmve->bnmv", da, db)


def _masks(mask: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """mask (B,N) bool -> what ``_block`` uses: valid (B,N,1) 0/1, count (B,1,1) valid nodes (at least 1),
    bias (B,1,1,N) additive attention mask, 0 for a valid sender and -inf for padding. Without padding (every
    node valid) valid and count are None: the normalisation then needs no mask."""
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill(~mask, float("-inf"))
    if bool(mask.all()):
        return None, None, bias[:, None, None]
    valid = mask[..., None].to(dtype)
    return valid, valid.sum(1, keepdim=True).clamp_min(1.0), bias[:, None, None]


def _fused_weights(block: AttentionalBlock) -> tuple[torch.Tensor, ...]:
    """The block's linear maps merged and transposed for ``_block``: W_qkv^T (D,3D), b_qkv (3D,), W_1^T (2D,F),
    b_1 (F,), W_2^T (F,D), b_2 (D,).

    q, k and v become one map of the receivers (an inter block's senders are a row permutation of its
    receivers, so their k, v are the same rows permuted), and the attention's output projection is folded
    into the first update layer: fc1([x || out(z)]) = [W1x | W1m Wout] [x || z] + (W1m b_out + b1); the
    weights are stored transposed, which multiplies faster. Kept on the block and rebuilt whenever a
    parameter changes (it is replaced, moves or its version counter moves), so training stays exact.
    """
    a, fc1, fc2 = block.attn, block.fc1, block.fc2
    params = (a.q.weight, a.q.bias, a.kv.weight, a.kv.bias, a.out.weight, a.out.bias, fc1.weight, fc1.bias,
              fc2.weight, fc2.bias)
    key = [(id(p), p.data_ptr(), p._version) for p in params]
    kept = block.__dict__.get("_fused")  # (key, fused) of the last call
    if kept is not None and kept[0] == key:
        return kept[1]
    with torch.no_grad():
        D = a.q.weight.shape[0]
        w1x, w1m = fc1.weight[:, :D], fc1.weight[:, D:]  # (F,D) each
        fused = tuple(t.contiguous() for t in (
            torch.cat([a.q.weight, a.kv.weight]).t(), torch.cat([a.q.bias, a.kv.bias]),
            torch.cat([w1x, w1m @ a.out.weight], 1).t(), fc1.bias + w1m @ a.out.bias, fc2.weight.t(), fc2.bias))
    block.__dict__["_fused"] = (key, fused)  # outside nn.Module's registries: not a parameter, not saved
    return fused


def _block(block: AttentionalBlock, x: torch.Tensor, swap: bool, valid_x: torch.Tensor, count_x: torch.Tensor,
           bias_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``AttentionalBlock.forward`` written out, for ``PGAT.prepare`` and ``PGAT.match`` (inference).

    x (B,N,D) receivers; the senders are x itself (an intra block) or, with ``swap``, x with its two
    batch halves exchanged (``match``'s inter block: each subgraph attends to its partner). valid_x (B,N,1)
    and count_x (B,1,1) from ``_masks`` of the receivers (None: no padding), bias_s (B,1,1,N) that of the
    senders -> (B,N,D),
    weights (B,H,N,N). The same result up to float rounding, in fewer and cheaper calls: q, k, v in one
    matrix product and the output projection folded into the update MLP (``_fused_weights``); and on CPU,
    for subgraphs of a few dozen nodes, torch's softmax kernel (and the fused attention built on it) is slower
    than the exp-and-sum written here (docs/results/pgat_latency.md, "Notes carried from the code"), and the
    masked normalisation reuses the masks.
    """
    w_qkv, b_qkv, w1, b1, w2, b2 = _fused_weights(block)
    B, N, D = x.shape
    H = block.attn.num_heads
    qkv = torch.addmm(b_qkv, x.reshape(B * N, D), w_qkv).view(B, N, 3, H, D // H).permute(2, 0, 3, 1, 4)  # (3,B,H,N,d)
    q, kv = qkv[0].reshape(B * H, N, D // H), qkv[1:]
    if swap:  # the senders' keys and values: the other half's rows
        kv = torch.cat([kv[:, B // 2:], kv[:, : B // 2]], 1)
    k, v = kv.reshape(2, B * H, N, D // H)
    logits = torch.baddbmm(bias_s.expand(B, H, N, N).reshape(B * H, N, N), q, k.transpose(1, 2),
                           alpha=1 / math.sqrt(D // H))  # (BH,N,N)
    e = (logits - logits.amax(-1, keepdim=True)).exp_()  # every row has a valid sender: the max is finite
    w = e.div_(e.sum(-1, keepdim=True))  # (BH,N,N)
    z = (w @ v).view(B, H, N, D // H).transpose(1, 2).reshape(B, N, D)  # messages before the output projection
    h = torch.addmm(b1, torch.cat([x, z], -1).view(B * N, 2 * D), w1).view(B, N, -1)  # (B,N,F)
    norm = block.norm  # MaskedNorm over the valid nodes
    if valid_x is None:  # no padding
        d = h - h.mean((1, 2), keepdim=True)
        var = (d * d).mean((1, 2), keepdim=True)
    else:
        count = count_x * h.shape[-1]
        d = h - (h * valid_x).sum((1, 2), keepdim=True) / count
        var = (d * d * valid_x).sum((1, 2), keepdim=True) / count
    h = torch.relu(torch.addcmul(norm.bias, d * torch.rsqrt(var + norm.eps), norm.weight))
    return x + torch.addmm(b2, h.view(B * N, -1), w2).view(B, N, D), w.view(B, H, N, N)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def load_checkpoint(
    path: str | Path,
    map_location: str | torch.device = "cpu",
    descriptor_dim: int | None = None,
    encoder: str | None = None,
) -> tuple[PGAT, dict]:
    """Load a P-GAT checkpoint -> (model in eval mode, metadata dict without the state_dict).

    The metadata holds ``encoder``, ``descriptor_dim``, ``model_config`` and ``train_config`` (with the
    subgraph length ``max_travel``) as training wrote them.

    ``descriptor_dim`` / ``encoder``, when given, must match what the model was trained with.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, OSError) as e:  # corrupt or foreign files
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a pgat-slam checkpoint (format {CHECKPOINT_FORMAT} expected)")
    try:
        cfg = PGATConfig(**{**LEGACY_MODEL_CONFIG, **ckpt["model_config"]})
    except (ValidationError, TypeError) as e:
        raise ValueError(f"{path}: invalid model_config ({str(e).splitlines()[0]})") from None
    if descriptor_dim is not None and descriptor_dim != ckpt["descriptor_dim"]:
        raise ValueError(
            f"{path}: trained on {ckpt['descriptor_dim']}-d descriptors, got {descriptor_dim}-d"
        )
    if encoder is not None and encoder != ckpt["encoder"]:
        raise ValueError(f"{path}: trained with encoder '{ckpt['encoder']}', not '{encoder}'")
    model = PGAT(cfg)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not fit the model config ({str(e).splitlines()[0]})") from None
    model.to(map_location).eval()
    return model, {k: v for k, v in ckpt.items() if k != "state_dict"}
