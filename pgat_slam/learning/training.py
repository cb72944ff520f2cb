"""Training P-GAT on keynode sequences: pair sampling, weighted BCE, validation, checkpoints, DDP.

Pairs come from different runs (multi-session) and from revisits within a run (the SLAM case: the two
subgraphs share no keynode and are ``same_run_gap_m`` of travel apart). The loss is the paper's BCE
weighted by w_ij (1 for positives < pos_radius and negatives >= neg_radius, 0 otherwise and on padding),
divided by the number of weighted entries rather than the padded size.

Validation holds out keynodes by time (the last ``val_fraction`` of each run's travel) or whole runs;
training and validation subgraphs never share a keynode, and windows crossing the boundary are dropped.

Model selection (``selection="ar1"``): the untrained model and the model every ``select_every`` epochs
are scored by AR@1 on the held-out keynodes (the mean of single-session and, with two or more held-out
runs of one world, multi-session AR@1; shortlist of ``select_windows`` subgraphs), and the checkpoint
keeps the best, the untrained one on ties. With the residual score head the base descriptor is a
candidate too: the model with its correction weight g set to 0 ranks exactly as the base does, and it is
what the checkpoint holds when no measured model beats the base on validation, so a run never ships a
model below its base there. The checkpoint's ``selection`` records the base's, the starting model's and
every measured epoch's validation AR@1. ``correction_grid`` adds, at every measurement, the same model with
its correction weight g set to each grid value, so the selection also picks how much of P-GAT's similarity to
add to the base (``chosen_correction``); ``view_grid`` does the same for the views weight u of a multi-view
model (``chosen_view_weight``), which a short run moves little from its start at 0, and ``context_grid`` for
the aligned-context weights (all set to one value; ``chosen_context_weights``), alone and with every u.

Multi-GPU: launch with ``torchrun --nproc_per_node K``; with WORLD_SIZE > 1 each rank trains on its own
equal share of every epoch's pairs under DistributedDataParallel and only rank 0 writes files. Rank r takes
every world-th pair from the r-th, so with ``batch_size`` per rank a step of all ranks covers the pairs one
process would take with ``world x batch_size``, and the loss is weighed so that it is that process's loss
(tests/test_ddp.py checks the two agree).
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pgat_slam.learning.device import resolve_device
from pgat_slam.learning.keynode_data import KeynodeSequence, check_descriptor_dims
from pgat_slam.learning.settings import TrainConfig
from pgat_slam.learning.subgraphs import PairSampler, SubgraphIndex, collate, pair_labels
from pgat_slam.place.model import CHECKPOINT_FORMAT, PGAT, PGATConfig, base_similarity, load_checkpoint
from pgat_slam.io.progress import PlainProgress

HEAD_PARAMETERS = ("log_base_scale", "correction", "logit_bias", "context_weights", "view_weight")  # the residual score head
# With these at 0 the residual head ranks exactly as the base descriptor: no correction, context or views' max.
BASE_RANKING_ZEROS = ("correction", "context_weights", "view_weight")
GRID_PARAMETERS = {"correction_grid": "correction", "view_grid": "view_weight", "context_grid": "context_weights"}
# The base-term grids also tried together (a place met from another lane gains from both the best view and its
# aligned neighbours; one at a time, the other weight would stay near its start at 0).
JOINT_GRIDS = ("view_grid", "context_grid")
SELECTION_METRIC = "validation AR@1 [%], mean of protocols"


@dataclass
class HeadWeights:
    """The residual-head weights of a chosen state: the correction weight g (None without the residual head),
    the views weight u and the aligned-context weights (None where the model has no such parameter)."""

    correction: float | None
    view_weight: float | None = None
    context_weights: list[float] | None = None

    @classmethod
    def of(cls, state: dict) -> HeadWeights:
        return cls(
            correction=float(state["correction"]) if "correction" in state else None,
            view_weight=float(state["view_weight"]) if "view_weight" in state else None,
            context_weights=[round(float(w), 4) for w in state["context_weights"]] if "context_weights" in state else None,
        )

    def as_dict(self) -> dict:
        """``chosen_correction``, and ``chosen_view_weight`` / ``chosen_context_weights`` where the model has them."""
        out = {"chosen_correction": self.correction}
        if self.view_weight is not None:
            out["chosen_view_weight"] = self.view_weight
        if self.context_weights is not None:
            out["chosen_context_weights"] = list(self.context_weights)
        return out


@dataclass(frozen=True)
class Choice:
    """One measurement's winner: its epoch, validation AR@1 and the model's state (grid values set)."""

    epoch: int
    score: float
    state: dict


@dataclass
class Selection:
    """The AR@1 model selection's record: the base's score, every measured (epoch, grid setting)'s scores
    (``epochs``: {"epoch", the setting's parameters, the validation_ar1 scores}), and what was chosen
    (``chosen_epoch``: an epoch or "base"; ``chosen``: its AR@1; ``head``: its residual-head weights)."""

    base: float
    chosen_epoch: int | str
    chosen: float = -1.0
    epochs: list[dict] = field(default_factory=list)
    note: str | None = None  # why the selection may be blind to a protocol
    head: HeadWeights | None = None
    metric: str = SELECTION_METRIC

    def record(self, epoch: int, scores: list[tuple[dict | None, dict]]) -> None:
        """Add one measurement's scores (every grid setting) to ``epochs``."""
        self.epochs += [{"epoch": epoch, **(setting or {}), **score} for setting, score in scores]

    def choose(self, epoch: int | str, score: float, state: dict) -> None:
        self.chosen_epoch, self.chosen, self.head = epoch, score, HeadWeights.of(state)

    def as_dict(self) -> dict:
        """The record as the checkpoint and the training JSON hold it."""
        out = {"metric": self.metric, "base": self.base, "epochs": list(self.epochs), "chosen_epoch": self.chosen_epoch,
               "chosen": self.chosen}
        if self.note is not None:
            out["note"] = self.note
        return out | (self.head.as_dict() if self.head is not None else {})


@dataclass
class TrainingHistory:
    """Per epoch: its number, mean train loss, validation loss (None without validation) and seconds; the
    AR@1 selection's record once training is done (None with ``selection="last"``)."""

    epoch: list[int] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float | None] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    selection: Selection | None = None

    @classmethod
    def from_dict(cls, d: dict) -> TrainingHistory:
        """The history a checkpoint holds (its ``history``: the per-epoch lists)."""
        return cls(list(d["epoch"]), list(d["train_loss"]), list(d["val_loss"]), list(d["seconds"]))

    def as_dict(self) -> dict:
        """epoch, train_loss, val_loss, seconds, and ``selection`` where there is one."""
        out = {"epoch": list(self.epoch), "train_loss": list(self.train_loss), "val_loss": list(self.val_loss),
               "seconds": list(self.seconds)}
        if self.selection is not None:
            out["selection"] = self.selection.as_dict()
        return out


def weighted_bce(prob: torch.Tensor, y: torch.Tensor, w: torch.Tensor, balanced: bool = False) -> torch.Tensor:
    """sum(w * BCE(prob, y)) / number of weighted entries; all (B,N,M).

    ``balanced``: the mean over weighted positives plus the mean over weighted negatives, halved, so the
    few positives of a batch (about one per query node) weigh as much as its many negatives.
    """
    prob = torch.where(w > 0, prob, 0.5)  # padded entries hold 0: keep the log finite
    if not balanced:
        return F.binary_cross_entropy(prob, y, weight=w, reduction="sum") / w.sum().clamp_min(1.0)
    bce = F.binary_cross_entropy(prob, y, reduction="none") * w
    pos, neg = w * y, w * (1 - y)
    return 0.5 * ((bce * y).sum() / pos.sum().clamp_min(1.0) + (bce * (1 - y)).sum() / neg.sum().clamp_min(1.0))


# val_split "auto" holds out whole runs from this many runs on (several runs then remain to pair), each run's tail below
AUTO_RUN_SPLIT_MIN_RUNS = 5


def split_windows(index: SubgraphIndex, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(W,) bool masks of training and validation windows (no shared keynodes)."""
    num_runs = int(index.run.max()) + 1
    if cfg.val_fraction == 0:
        val_node = np.zeros(len(index.run), bool)
    elif cfg.val_split == "run" or (cfg.val_split == "auto" and num_runs >= AUTO_RUN_SPLIT_MIN_RUNS):
        if num_runs < 2:
            raise ValueError("val_split='run' needs at least 2 runs; use val_split='time'")
        num_val = min(num_runs - 1, max(1, round(cfg.val_fraction * num_runs)))
        val_node = index.run >= num_runs - num_val
    else:
        total = np.array([index.travel[index.run == r].max() for r in range(num_runs)])
        val_node = index.travel >= (1 - cfg.val_fraction) * total[index.run]
    first, last = val_node[index.starts], val_node[index.ends - 1]
    return ~first & ~last, first & last


def validation_sequences(index: SubgraphIndex, val_win: np.ndarray, names: list[str]) -> list[KeynodeSequence]:
    """The keynodes of the validation windows, one sequence per run (in travel order), named as their run."""
    covered = np.zeros(len(index.run), bool)
    for w in np.flatnonzero(val_win):
        covered[index.starts[w] : index.ends[w]] = True
    out = []
    for r in np.unique(index.run[covered]):
        rows = np.flatnonzero(covered & (index.run == r))
        out.append(KeynodeSequence(names[r], index.positions[rows], index.descriptors[rows], run_id=names[r]))
    return out


@torch.no_grad()
def validation_ar1(model: PGAT, sequences: list[KeynodeSequence], cfg: TrainConfig, device) -> dict:
    """AR@1 (%) of base and model on held-out sequences: per protocol and their mean ("model", "base")."""
    from pgat_slam.learning.evaluation import evaluate_sequences, world_groups
    from pgat_slam.learning.settings import EvalConfig

    ecfg = EvalConfig(max_travel=cfg.max_travel, max_nodes=cfg.max_nodes, shortlist_windows=cfg.select_windows,
                      device=str(device))
    model.eval()
    multi = cfg.select_protocols == "all" and any(len(g) >= 2 for g in world_groups(sequences))
    protocols = ["single-session"] + (["multi-session"] if multi else [])
    out: dict = {}
    for protocol in protocols:
        rep = evaluate_sequences(model, sequences, protocol, ecfg)
        if rep.base.num_queries:
            out[protocol] = {"base": round(100 * rep.base.ar1, 2), "model": round(100 * rep.pgat.ar1, 2),
                             "queries": rep.base.num_queries}
    if not out:
        raise ValueError("validation keynodes hold no query with a true match: cannot select by AR@1 "
                         "(use a larger val_fraction, val_split='run', or selection='last')")
    for who in ("base", "model"):
        out[who] = round(float(np.mean([out[p][who] for p in protocols if p in out])), 2)
    return out


def _pair_loss(model, index, wa, wb, cfg: TrainConfig, rng, device) -> tuple[torch.Tensor, float]:
    """Weighted BCE of window pairs (wa, wb) and the number of weighted entries."""
    yaw = rng.uniform(0, 2 * np.pi, (2, len(wa))) if cfg.yaw_augmentation else (None, None)
    a, b = collate(index, wa, yaw[0]), collate(index, wb, yaw[1])
    y, w = pair_labels(index, a.ids, b.ids, cfg.pos_radius, cfg.neg_radius)
    a, b = a.to(device), b.to(device)
    out = model(a.pos, a.desc, a.mask, b.pos, b.desc, b.mask)
    y, w = y.to(device), w.to(device)
    loss = weighted_bce(out["prob"], y, w, cfg.balanced_loss)
    net = getattr(model, "module", model)  # DDP wraps the model
    if net.cfg.score_head == "residual" and cfg.feature_loss > 0:
        # The head's logit a cos(d) + g cos(f) + b passes g times the gradient into the network, and g starts
        # at 0: alone it leaves the features untrained (measured: all cos(f) = 1). The paper's loss on P-GAT's
        # own score trains the network as the cosine head does; the head learns how much of it to use.
        eps = net.cfg.prob_eps
        own = (0.5 * out["sim"] + 0.5).clamp(eps, 1 - eps)
        loss = loss + cfg.feature_loss * weighted_bce(own, y, w, cfg.balanced_loss)
    return loss, float(w.sum())


def fit_logistic(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> tuple[float, float] | None:
    """Weighted logistic regression of labels y on one feature x, all (K,): (a, b) with P(y) = sigmoid(a x + b).

    Newton's method on the standardised feature (convex); a small ridge on the slope keeps it finite when the
    labels separate perfectly (without it the slope grows with every step). None when there is nothing to fit
    (fewer than 2 samples, a constant feature, or one class only) or the slope is not positive.
    """
    x, y, w = x.double(), y.double(), w.double()
    if len(x) < 2 or float(x.std()) == 0.0 or not (0 < float(y.mean()) < 1):
        return None
    mu, sigma = float(x.mean()), float(x.std())
    design = torch.stack([(x - mu) / sigma, torch.ones_like(x)], 1)  # (K, 2)
    w = w / w.sum()
    ridge = torch.diag(torch.tensor([1e-3, 0.0], dtype=torch.float64))
    theta = torch.zeros(2, dtype=torch.float64)  # slope and intercept on the standardised feature
    for _ in range(25):
        p = torch.sigmoid(design @ theta)
        grad = design.T @ (w * (p - y)) + ridge @ theta
        hess = (design * (w * p * (1 - p))[:, None]).T @ design + ridge + 1e-9 * torch.eye(2, dtype=torch.float64)
        theta = theta - torch.linalg.solve(hess, grad)
    alpha, beta = float(theta[0]), float(theta[1])
    if not (alpha > 0 and math.isfinite(alpha) and math.isfinite(beta)):
        return None
    return alpha / sigma, beta - alpha * mu / sigma


@torch.no_grad()
def calibrate_head(model: PGAT, index: SubgraphIndex, sampler: PairSampler, cfg: TrainConfig, pairs: int = 512) -> tuple[float, float]:
    """Set the residual head's base weight a and bias b to the logistic regression of training labels on base cosines.

    ``pairs`` window pairs are drawn from ``sampler``; every weighted node pair gives (cos(d_i, d_j), y) (positives
    and negatives weighed equally with ``cfg.balanced_loss``, as the loss does), fitted by :func:`fit_logistic`.
    a > 0 keeps the base ranking (the untrained model still ranks exactly as the base); without a fit (see
    fit_logistic) a and b are left as they are. Returns (a, b).
    """
    wa, wb = sampler.sample(pairs, np.random.default_rng([cfg.seed, 3]))
    a, b = collate(index, wa), collate(index, wb)
    y, w = pair_labels(index, a.ids, b.ids, cfg.pos_radius, cfg.neg_radius)
    keep = w > 0
    x, y, w = base_similarity(a.desc, b.desc)[keep], y[keep], w[keep]
    if cfg.balanced_loss and 0 < int((y > 0.5).sum()) < len(y):
        pos = y > 0.5
        w = torch.where(pos, w / w[pos].sum(), w / w[~pos].sum())
    fit = fit_logistic(x, y, w)
    if fit is None:
        return float(model.log_base_scale.exp()), float(model.logit_bias)
    scale, bias = fit
    model.log_base_scale.fill_(math.log(scale))
    model.logit_bias.fill_(bias)
    return scale, bias


def save_checkpoint(
    path: Path,
    model: PGAT,
    train_cfg: TrainConfig,
    optimizer,
    epoch: int,
    history: dict,
    encoder: str,
    extra: dict | None = None,
    state_dict: dict | None = None,
) -> None:
    """Write model + training state and the metadata ``pgat_slam.place.model.load_checkpoint`` checks."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "model_config": model.cfg.model_dump(mode="json"),
        "train_config": train_cfg.model_dump(mode="json"),
        "state_dict": model.state_dict() if state_dict is None else state_dict,
        "optimizer": optimizer.state_dict(),
        "epoch": epoch,
        "history": history,
        "descriptor_dim": model.cfg.descriptor_dim,
        "encoder": encoder,
        **(extra or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)


def plot_history(history: TrainingHistory, path: Path) -> None:
    """Loss curves (train and validation) per epoch as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(history.epoch, history.train_loss, label="train")
    if any(v is not None for v in history.val_loss):
        ax.plot(history.epoch, [np.nan if v is None else v for v in history.val_loss], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("weighted BCE")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    from pgat_slam.io.plots import save_figure

    save_figure(fig, path, dpi=100)
    plt.close(fig)


def train(
    sequences: list[KeynodeSequence],
    model_cfg: PGATConfig,
    train_cfg: TrainConfig,
    progress: bool = True,
    encoder: str = "unknown",
) -> TrainingHistory:
    """Train P-GAT; writes ``train_cfg.checkpoint`` (and ``<checkpoint>.png``, the loss curve) every epoch.

    Returns the history: epoch, train_loss, val_loss (None without validation), seconds (per epoch) and, with
    ``selection="ar1"``, the selection's record.
    """
    dim = check_descriptor_dims(sequences)
    if dim != model_cfg.descriptor_dim:
        raise ValueError(f"sequences have {dim}-d descriptors, model_cfg.descriptor_dim is {model_cfg.descriptor_dim}")
    if train_cfg.neg_radius < train_cfg.pos_radius:
        raise ValueError(f"neg_radius {train_cfg.neg_radius} must be >= pos_radius {train_cfg.pos_radius}")
    world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(train_cfg.device, local_rank)
    if world > 1:
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        return _train(sequences, model_cfg, train_cfg, progress and rank == 0, encoder, device, world, rank)
    finally:
        if world > 1:
            torch.distributed.destroy_process_group()


def _train(sequences, model_cfg, cfg: TrainConfig, progress, encoder, device, world, rank) -> TrainingHistory:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    index = SubgraphIndex.build(sequences, cfg.max_travel, cfg.max_nodes)
    train_win, val_win = split_windows(index, cfg)
    args = (cfg.pos_radius, cfg.positive_rate, cfg.same_run_gap_m)
    kw = {"cross_run": cfg.cross_run, "same_run": cfg.same_run, "hard_negative_rate": cfg.hard_negative_rate,
          "neg_radius": cfg.neg_radius}
    sampler = PairSampler(index, *args, allowed=train_win, **kw)
    val = None
    if cfg.val_fraction > 0:
        val_sampler = PairSampler(index, *args, allowed=val_win, **kw)
        val = val_sampler.sample(cfg.val_pairs, np.random.default_rng([cfg.seed, 1]))
    selecting = cfg.selection == "ar1"
    if selecting and cfg.val_fraction == 0:
        raise ValueError("selection='ar1' needs validation data (val_fraction > 0), or use selection='last'")
    val_seqs = validation_sequences(index, val_win, [s.name for s in sequences]) if selecting else []

    torch.manual_seed(cfg.seed)
    model = PGAT(model_cfg).to(device)
    if cfg.init_from is not None:
        warm_start(model, cfg.init_from, encoder, other_frame=cfg.init_other_frame)
    if cfg.calibrate_head and cfg.resume is None and model_cfg.score_head == "residual":
        calibrate_head(model, index, sampler, cfg)
    head = set(HEAD_PARAMETERS)
    groups = [{"params": [p for n, p in model.named_parameters() if n not in head]}]
    if model_cfg.score_head == "residual":
        groups.append({"params": [p for n, p in model.named_parameters() if n in head], "lr": cfg.lr * cfg.head_lr_scale})
    optimizer = torch.optim.Adam(groups, lr=cfg.lr)
    history = TrainingHistory()
    start = 0
    if cfg.resume is not None:
        old, meta = load_checkpoint(cfg.resume, device, descriptor_dim=model_cfg.descriptor_dim, encoder=encoder)
        if old.cfg != model_cfg:
            raise ValueError(f"{cfg.resume}: model config differs from the one given, cannot resume")
        model.load_state_dict(old.state_dict())
        optimizer.load_state_dict(meta["optimizer"])
        start, history = meta["epoch"], TrainingHistory.from_dict(meta["history"])
    selection = None
    if selecting:
        # the starting weights (untrained, warm-started or resumed from) compete first
        scores = _scores_over_grids(model, val_seqs, cfg, device)
        first = scores[0][1]
        earlier = meta["selection"]["epochs"] if cfg.resume is not None and "selection" in meta else []
        selection = Selection(base=first["base"], epochs=[*earlier], chosen_epoch=start)
        if "single-session" not in first:  # e.g. run tails (val_split time) too short to hold a revisit
            selection.note = ("the validation keynodes hold no single-session query: the selection sees "
                              "multi-session only (val_split 'run' holds out whole runs)")
            if rank == 0:
                print(f"warning: {selection.note}", file=sys.stderr, flush=True)
        best_state = _measure(selection, scores, start, model, None)
    net = model
    if world > 1:
        ids = [device.index] if device.type == "cuda" else None
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)

    share = cfg.pairs_per_epoch // world
    steps = math.ceil(share / cfg.batch_size)
    bar = Progress(
        TextColumn("[bold]P-GAT[/] epoch {task.fields[epoch]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.4f} val {task.fields[val]}"),
        TimeRemainingColumn(),
        disable=not (progress and sys.stderr.isatty()),
    )
    plain = PlainProgress("P-GAT", (cfg.epochs - start) * steps, unit="steps") if progress and not sys.stderr.isatty() else None
    with bar:
        task = bar.add_task("train", total=(cfg.epochs - start) * steps, epoch=start + 1, loss=float("nan"), val="-")
        for epoch in range(start, cfg.epochs):
            t0 = time.perf_counter()
            rng = np.random.default_rng([cfg.seed, 0, epoch])
            wa, wb = sampler.sample(share * world, rng)
            wa, wb = wa[rank::world], wb[rank::world]  # interleaved: step s of all ranks = step s of one process
            aug = np.random.default_rng([cfg.seed, 2, epoch, rank])
            net.train()
            total = 0.0
            for s in range(steps):
                sl = slice(s * cfg.batch_size, (s + 1) * cfg.batch_size)
                loss, weight = _pair_loss(net, index, wa[sl], wb[sl], cfg, aug, device)
                if world > 1:  # each rank's mean, weighed by its share of the weighted entries: DDP's gradient
                    # average is then that of the mean over every rank's entries, as one process would take it
                    # (exactly for the plain BCE; for balanced_loss, whose two means have their own counts, nearly)
                    weights = torch.tensor([weight], dtype=torch.float64, device=device)
                    torch.distributed.all_reduce(weights)
                    loss = loss * float(weight * world / max(weights.item(), 1.0))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                step = loss.detach()
                if world > 1:  # the loss over every rank's pairs (the same on every rank)
                    torch.distributed.all_reduce(step)
                    step = step / world
                total += step.item()
                bar.update(task, advance=1, epoch=epoch + 1, loss=total / (s + 1))
                if plain is not None:
                    plain.update((epoch - start) * steps + s + 1, f"epoch {epoch + 1}/{cfg.epochs}, loss {total / (s + 1):.4f}")
            val_loss = None
            if val is not None:
                val_loss = _validate(model, index, val, cfg, device)
                bar.update(task, val=f"{val_loss:.4f}")
            history.epoch.append(epoch + 1)
            history.train_loss.append(total / steps)
            history.val_loss.append(val_loss)
            if selecting and ((epoch + 1) % cfg.select_every == 0 or epoch + 1 == cfg.epochs):
                scores = _scores_over_grids(model, val_seqs, cfg, device)
                best_state = _measure(selection, scores, epoch + 1, model, best_state)
                bar.update(task, val=f"{val_loss:.4f} AR@1 {scores[0][1]['model']:.1f} (base {scores[0][1]['base']:.1f})"
                           if val_loss is not None else "-")
                if plain is not None:
                    print(f"P-GAT epoch {epoch + 1}: validation AR@1 {scores[0][1]['model']:.1f} (base "
                          f"{scores[0][1]['base']:.1f}{_best_setting(scores)})", file=sys.stderr, flush=True)
            history.seconds.append(time.perf_counter() - t0)
            if rank == 0:
                save_checkpoint(cfg.checkpoint, model, cfg, optimizer, epoch + 1, history.as_dict(), encoder,
                                {"selection": selection.as_dict()} if selecting else None)
                plot_history(history, cfg.checkpoint.with_suffix(".png"))
    if selecting and model_cfg.score_head == "residual" and selection.chosen <= selection.base:
        best_state = {k: torch.zeros_like(v) if k in BASE_RANKING_ZEROS else v for k, v in best_state.items()}
        selection.choose("base", selection.base, best_state)
    if selecting and rank == 0:  # the shipped weights: the best on validation (the earlier one on ties)
        save_checkpoint(cfg.checkpoint, model, cfg, optimizer, cfg.epochs, history.as_dict(), encoder,
                        {"selection": selection.as_dict()}, state_dict=best_state)
    if selecting:
        history.selection = selection
    return history


def _measure(selection: Selection, scores: list[tuple[dict | None, dict]], epoch: int, model: PGAT,
             best_state: dict | None) -> dict | None:
    """Record one measurement in ``selection`` and choose its winner where it beats the chosen model so far;
    the state the checkpoint is to ship (the winner's, else ``best_state``)."""
    selection.record(epoch, scores)
    choice = _select(scores, epoch, model, selection.chosen)
    if choice is None:
        return best_state
    selection.choose(choice.epoch, choice.score, choice.state)
    return choice.state


def _select(scores: list[tuple[dict | None, dict]], epoch: int, model: PGAT, chosen: float) -> Choice | None:
    """The best setting of one measurement (the earlier one on ties) if it beats AR@1 ``chosen``: its score and
    the model's state with the setting's head weights set; else None."""
    best = None
    for setting, score in scores:
        if score["model"] > (chosen if best is None else best[1]["model"]):
            best = setting, score
    if best is None:
        return None
    setting, score = best
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    for name, value in (setting or {}).items():
        state[name] = torch.full_like(state[name], value)
    return Choice(epoch, score["model"], state)


def _best_setting(scores: list[tuple[dict | None, dict]]) -> str:
    """'; with <setting>: <AR@1>' for the best grid setting of one measurement where it beats the model as
    trained (the progress line then shows what the selection sees), else ''."""
    setting, best = max(scores, key=lambda s: s[1]["model"])
    if setting is None or best["model"] <= scores[0][1]["model"]:
        return ""
    names = {"correction": "g", "view_weight": "u", "context_weights": "context w"}
    return "; with " + ", ".join(f"{names.get(k, k)} = {v:.3g}" for k, v in setting.items()) + f": {best['model']:.1f}"


def _grid_value(model: PGAT, name: str, value: float) -> float:
    """A grid value -> the parameter value it stands for (context grid: t -> t / (2L + 1) per neighbour)."""
    return float(value) / (2 * model.cfg.context + 1) if name == "context_weights" else float(value)


@torch.no_grad()
def _scores_over_grids(model: PGAT, val_seqs, cfg: TrainConfig, device) -> list[tuple[dict | None, dict]]:
    """Validation AR@1 of the model as trained (setting None) and, for the residual head, with one head weight
    set to each value of its grid (``cfg.correction_grid``: the correction weight g; ``cfg.view_grid``: the
    views weight u of a multi-view model; ``cfg.context_grid``: every aligned-context weight, as t / (2L + 1)),
    and with u and the context weights set together for each pair of their grids' values:
    [({parameter: value, ...} or None, validation_ar1 dict)]. The model is left as it was. A grid lets the
    selection find how much of a term to use when a short run has not moved its weight far from 0 (the base
    cosine's weight starts at 10, g, u and the context weights at 0)."""
    out = [(None, validation_ar1(model, val_seqs, cfg, device))]
    if model.cfg.score_head != "residual":
        return out
    params = dict(model.named_parameters())
    grids = {name: [_grid_value(model, name, v) for v in getattr(cfg, grid_name)]
             for grid_name, name in GRID_PARAMETERS.items() if getattr(cfg, grid_name) and name in params}
    settings = [{name: v} for name, values in grids.items() for v in values]
    joint = [GRID_PARAMETERS[g] for g in JOINT_GRIDS if GRID_PARAMETERS[g] in grids]
    if len(joint) == 2:
        settings += [{joint[0]: a, joint[1]: b} for a in grids[joint[0]] for b in grids[joint[1]]]
    learned = {name: params[name].detach().clone() for name in grids}
    try:
        for setting in settings:
            for name, value in setting.items():
                params[name].fill_(value)
            out.append((setting, validation_ar1(model, val_seqs, cfg, device)))
            for name in setting:
                params[name].copy_(learned[name])
    finally:
        for name, value in learned.items():
            params[name].copy_(value)
    return out


@torch.no_grad()
def warm_start(model: PGAT, path: Path, encoder: str, other_frame: bool = False) -> None:
    """Copy every weight of checkpoint ``path`` that ``model`` has with the same shape (not the score head).

    ``other_frame``: accept a checkpoint of another position frame (same feature count, other features)."""
    old, meta = load_checkpoint(path, descriptor_dim=model.cfg.descriptor_dim, encoder=encoder)
    if not other_frame and (old.cfg.frame, old.cfg.yaw_invariant) != (model.cfg.frame, model.cfg.yaw_invariant):
        raise ValueError(f"{path}: trained with position frame {old.cfg.frame!r}, the model uses {model.cfg.frame!r}")
    own = model.state_dict()
    body = {k: v for k, v in old.state_dict().items() if k in own and own[k].shape == v.shape
            and k not in HEAD_PARAMETERS}
    if len(body) < len([k for k in own if k not in HEAD_PARAMETERS]):
        raise ValueError(f"{path}: its weights do not fit the model's layers (another preset or width?)")
    model.load_state_dict(body, strict=False)


@torch.no_grad()
def _validate(model, index, pairs, cfg: TrainConfig, device) -> float:
    """Weighted BCE over the fixed validation pairs, without augmentation (entry-weighted mean)."""
    model.eval()
    num = den = 0.0
    no_aug = cfg.model_copy(update={"yaw_augmentation": False})
    for s in range(0, len(pairs[0]), cfg.batch_size):
        wa, wb = pairs[0][s : s + cfg.batch_size], pairs[1][s : s + cfg.batch_size]
        loss, weight = _pair_loss(model, index, wa, wb, no_aug, None, device)
        num += loss.item() * weight
        den += weight
    return num / max(den, 1.0)
