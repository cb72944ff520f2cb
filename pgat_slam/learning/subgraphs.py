"""Subgraphs of consecutive keynodes by travelled distance, batching, labels, pair sampling, score averaging.

A subgraph (window) starts at keynode i and extends while the travel from i stays <= ``max_travel``
(the paper: 200 m, 8-10 keynodes on average in its Table V), stride one keynode, so every keynode is in several
subgraphs. Runs are concatenated into one ``SubgraphIndex``; a node's global id is its row there.

Labels of a keynode pair at true distance d (metres): y = 1 if d < pos_radius;
weight 0 (ignored) if pos_radius <= d < neg_radius; y = 0 beyond (the paper gives no distances). Padding has weight 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree

from pgat_slam.learning.keynode_data import KeynodeSequence, check_descriptor_dims


def travel_windows(
    travel: np.ndarray,
    max_travel: float,
    max_nodes: int | None = None,
    direction: Literal["forward", "backward"] = "forward",
) -> tuple[np.ndarray, np.ndarray]:
    """Index ranges [start, end) of one window per keynode of a run.

    travel (n,) cumulative travel in metres (non-decreasing). "forward": the window starts at node i and
    extends while travel - travel[i] <= max_travel (the paper); "backward": it ends at node i (the online
    SLAM case, no future keynodes). ``max_nodes`` caps the window size. Returns starts (n,), ends (n,).
    """
    if max_travel < 0:
        raise ValueError(f"max_travel must be >= 0, got {max_travel}")
    if max_nodes is not None and max_nodes < 1:
        raise ValueError(f"max_nodes must be >= 1, got {max_nodes}")
    travel = np.asarray(travel, dtype=np.float64)
    i = np.arange(len(travel))
    cap = max_nodes or len(travel)
    if direction == "forward":
        ends = np.minimum(np.searchsorted(travel, travel + max_travel, side="right"), i + cap)
        return i, np.maximum(ends, i + 1)
    if direction == "backward":
        starts = np.maximum(np.searchsorted(travel, travel - max_travel, side="left"), i + 1 - cap)
        return np.minimum(starts, i), i + 1
    raise ValueError(f"direction must be 'forward' or 'backward', got {direction!r}")


@dataclass
class SubgraphIndex:
    """All keynodes of several runs (rows = global node ids) and the travel windows over them."""

    positions: np.ndarray  # (n,3) float64 metres
    descriptors: np.ndarray  # (n,E) float32
    run: np.ndarray  # (n,) int, index of the node's sequence
    travel: np.ndarray  # (n,) float64, cumulative travel within its run
    starts: np.ndarray  # (W,) int64 global id of each window's first node
    ends: np.ndarray  # (W,) int64 global id one past each window's last node

    @classmethod
    def build(
        cls,
        sequences: Sequence[KeynodeSequence],
        max_travel: float = 200.0,
        max_nodes: int | None = None,
        direction: Literal["forward", "backward"] = "forward",
    ) -> SubgraphIndex:
        check_descriptor_dims(sequences)
        offsets = np.cumsum([0] + [len(s) for s in sequences])
        starts, ends, travel = [], [], []
        for off, seq in zip(offsets, sequences):
            t = seq.travel()
            s, e = travel_windows(t, max_travel, max_nodes, direction)
            starts.append(s + off)
            ends.append(e + off)
            travel.append(t)
        return cls(
            positions=np.concatenate([s.positions for s in sequences]),
            descriptors=np.concatenate([s.descriptors for s in sequences]),
            run=np.concatenate([np.full(len(s), i) for i, s in enumerate(sequences)]),
            travel=np.concatenate(travel),
            starts=np.concatenate(starts).astype(np.int64),
            ends=np.concatenate(ends).astype(np.int64),
        )

    @property
    def num_windows(self) -> int:
        return len(self.starts)

    @property
    def window_run(self) -> np.ndarray:  # (W,)
        return self.run[self.starts]

    def windows_containing(self, node: int) -> np.ndarray:
        """Ids of the windows that contain global node ``node`` (starts and ends are non-decreasing)."""
        lo = np.searchsorted(self.ends, node, side="right")
        hi = np.searchsorted(self.starts, node, side="right")
        return np.arange(lo, hi)

    def separated(self, wa: np.ndarray, wb: np.ndarray, gap_m: float) -> np.ndarray:
        """(P,) bool: window pairs from different runs, or from one run with >= gap_m travel between them.

        Same-run windows must not overlap in node indices; gap_m is the travel from the last node of the
        earlier window to the first node of the later one.
        """
        first = np.where(self.starts[wa] <= self.starts[wb], wa, wb)
        second = np.where(self.starts[wa] <= self.starts[wb], wb, wa)
        apart = self.ends[first] <= self.starts[second]
        gap = self.travel[self.starts[second]] - self.travel[self.ends[first] - 1]
        return (self.window_run[wa] != self.window_run[wb]) | (apart & (gap >= gap_m))


@dataclass
class SubgraphBatch:
    """Padded subgraphs: B windows of up to N nodes."""

    pos: torch.Tensor  # (B,N,3) float32, metres relative to each window's first node
    desc: torch.Tensor  # (B,N,E) float32
    mask: torch.Tensor  # (B,N) bool, True = valid
    ids: torch.Tensor  # (B,N) int64 global node ids, -1 = padding

    def to(self, device: torch.device | str) -> SubgraphBatch:
        return SubgraphBatch(*(t.to(device) for t in (self.pos, self.desc, self.mask, self.ids)))


def collate(index: SubgraphIndex, windows: np.ndarray, yaw: np.ndarray | None = None) -> SubgraphBatch:
    """Batch windows (B,) with padding; ``yaw`` (B,) rad rotates each window about z (augmentation).

    Positions are made relative to the window's first node in float64 before the cast to float32, so
    large world coordinates (UTM) keep their precision.
    """
    windows = np.asarray(windows, dtype=np.int64)
    sizes = index.ends[windows] - index.starts[windows]  # (B,)
    n = int(sizes.max())
    ids = index.starts[windows, None] + np.arange(n)  # (B,N)
    mask = np.arange(n) < sizes[:, None]
    ids = np.where(mask, ids, -1)
    safe = np.where(mask, ids, index.starts[windows, None])
    pos = index.positions[safe] - index.positions[index.starts[windows]][:, None]  # (B,N,3) float64
    if yaw is not None:
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        pos = np.stack([c * pos[..., 0] - s * pos[..., 1], s * pos[..., 0] + c * pos[..., 1], pos[..., 2]], -1)
    desc = np.where(mask[..., None], index.descriptors[safe], 0.0)
    return SubgraphBatch(
        torch.from_numpy(pos.astype(np.float32)),
        torch.from_numpy(desc.astype(np.float32)),
        torch.from_numpy(mask),
        torch.from_numpy(ids),
    )


def pair_labels(
    index: SubgraphIndex, ids_a: torch.Tensor, ids_b: torch.Tensor, pos_radius: float, neg_radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels y and weights w (B,N,M) float32 for node ids (B,N), (B,M) (-1 = padding), by true distance."""
    if not 0 < pos_radius <= neg_radius:
        raise ValueError(f"need 0 < pos_radius <= neg_radius, got {pos_radius} and {neg_radius}")
    a, b = ids_a.cpu().numpy(), ids_b.cpu().numpy()
    pa, pb = index.positions[np.maximum(a, 0)], index.positions[np.maximum(b, 0)]
    dist = np.linalg.norm(pa[:, :, None] - pb[:, None, :], axis=-1)  # (B,N,M)
    valid = (a >= 0)[:, :, None] & (b >= 0)[:, None, :]
    y = valid & (dist < pos_radius)
    w = valid & (y | (dist >= neg_radius))
    return torch.from_numpy(y.astype(np.float32)), torch.from_numpy(w.astype(np.float32))


class PairSampler:
    """Random subgraph pairs for training, a ``positive_rate`` share of them forced to share a positive.

    A forced-positive pair is drawn by picking a keynode pair closer than ``pos_radius`` and one window
    containing each node; other pairs are uniform over windows (and may contain positives by chance).
    Pairs are always ``separated`` (other run, or same run with no shared nodes and >= ``same_run_gap_m``
    of travel between them, so revisits within a run count, trivial neighbours along the track do not).
    ``allowed`` (W,) bool restricts the windows (e.g. to a train split).

    A ``hard_negative_rate`` share of pairs are hard negatives: a random node and one of its
    ``hard_negative_k`` most similar descriptors among nodes at least ``neg_radius`` away, one window
    containing each. Uniform pairs are mostly easy (the descriptors already differ); retrieval fails on
    the look-alike places, which a model must see to learn to reject them (not in the paper).
    """

    def __init__(
        self,
        index: SubgraphIndex,
        pos_radius: float,
        positive_rate: float,
        same_run_gap_m: float,
        allowed: np.ndarray | None = None,
        cross_run: bool = True,
        same_run: bool = True,
        hard_negative_rate: float = 0.0,
        neg_radius: float = 50.0,
        hard_negative_k: int = 10,
    ):
        if not 0.0 <= positive_rate <= 1.0:
            raise ValueError(f"positive_rate must be in [0, 1], got {positive_rate}")
        if not 0.0 <= hard_negative_rate <= 1.0 - positive_rate:
            raise ValueError(f"hard_negative_rate must be in [0, 1 - positive_rate], got {hard_negative_rate}")
        self.hard_negative_rate = hard_negative_rate
        if not (cross_run or same_run):
            raise ValueError("at least one of cross_run, same_run must be enabled")
        self.index, self.positive_rate, self.gap = index, positive_rate, same_run_gap_m
        self.cross_run, self.same_run = cross_run, same_run
        self.allowed = np.ones(index.num_windows, bool) if allowed is None else np.asarray(allowed, bool)
        self.windows = np.flatnonzero(self.allowed)
        if len(self.windows) < 2:
            raise ValueError(f"need at least 2 subgraphs to sample pairs, got {len(self.windows)}")
        runs = index.window_run[self.windows]
        self._by_run = {int(r): self.windows[runs == r] for r in np.unique(runs)}  # run -> its allowed windows
        in_split = np.zeros(len(index.positions), bool)
        for w in self.windows:
            in_split[index.starts[w] : index.ends[w]] = True
        nodes = np.flatnonzero(in_split)
        pairs = cKDTree(index.positions[nodes]).query_pairs(pos_radius, output_type="ndarray")
        pairs = nodes[pairs]  # (P,2) global ids of close node pairs
        same = index.run[pairs[:, 0]] == index.run[pairs[:, 1]]
        tgap = np.abs(index.travel[pairs[:, 0]] - index.travel[pairs[:, 1]])
        keep = (~same & cross_run) | (same & same_run & (tgap > same_run_gap_m))
        self.positive_pairs = pairs[keep]
        if positive_rate > 0 and len(self.positive_pairs) == 0:
            raise ValueError(
                f"no keynode pair closer than pos_radius={pos_radius} m in different runs or revisits "
                "within a run: nothing positive to train on"
            )
        self.hard_negatives = self._hard_negatives(nodes, neg_radius, hard_negative_k) if hard_negative_rate > 0 else None

    def _hard_negatives(self, nodes: np.ndarray, neg_radius: float, k: int) -> np.ndarray:
        """(n, k) global ids: per node of the split, its most similar descriptors >= neg_radius away (-1 = none)."""
        desc = self.index.descriptors[nodes].astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True).clip(1e-12)
        pos = self.index.positions[nodes]
        out = np.full((len(self.index.positions), k), -1, np.int64)
        for lo in range(0, len(nodes), 1024):  # blocks of 1024 query rows keep memory small
            sim = desc[lo : lo + 1024] @ desc.T  # (b, n)
            far = np.linalg.norm(pos[lo : lo + 1024, None] - pos[None], axis=-1) >= neg_radius
            sim = np.where(far, sim, -np.inf)
            top = np.argsort(-sim, axis=1)[:, :k]
            ok = np.take_along_axis(np.isfinite(sim), top, 1)
            out[nodes[lo : lo + 1024]] = np.where(ok, nodes[top], -1)
        return out

    def _hard_negative_pair(self, rng: np.random.Generator, tries: int = 20) -> tuple[int, int] | None:
        for _ in range(tries):
            g = int(rng.choice(self.windows))
            g = int(rng.integers(self.index.starts[g], self.index.ends[g]))
            h = int(self.hard_negatives[g, rng.integers(self.hard_negatives.shape[1])])
            if h < 0:
                continue
            pair = self._windows_holding(int(g), int(h), rng)
            if pair is not None:
                return pair
        return None

    def _ok(self, wa: np.ndarray, wb: np.ndarray) -> np.ndarray:
        ok = self.index.separated(wa, wb, self.gap)
        same = self.index.window_run[wa] == self.index.window_run[wb]
        if not self.cross_run:
            ok &= same
        if not self.same_run:
            ok &= ~same
        return ok

    def _windows_holding(self, g: int, h: int, rng: np.random.Generator) -> tuple[int, int] | None:
        """A random allowed window containing node g and one containing node h, if they are separated."""
        cand = []
        for node in (g, h):
            ws = self.index.windows_containing(node)
            ws = ws[self.allowed[ws]]
            cand.append(int(rng.choice(ws)) if len(ws) else -1)
        if min(cand) >= 0 and self._ok(np.array(cand[:1]), np.array(cand[1:]))[0]:
            return cand[0], cand[1]
        return None

    def _random_pair(self, rng: np.random.Generator, tries: int = 100) -> tuple[int, int] | None:
        wa, wb = rng.choice(self.windows, (2, tries))
        if not self.cross_run:  # the partner from wa's own run: with many runs, independent draws rarely share one
            wb = np.array([rng.choice(self._by_run[r]) for r in self.index.window_run[wa]])
        ok = np.flatnonzero(self._ok(wa, wb))
        return (int(wa[ok[0]]), int(wb[ok[0]])) if len(ok) else None

    def _positive_pair(self, rng: np.random.Generator, tries: int = 20) -> tuple[int, int] | None:
        for _ in range(tries):
            g, h = self.positive_pairs[rng.integers(len(self.positive_pairs))]
            if rng.random() < 0.5:
                g, h = h, g
            pair = self._windows_holding(int(g), int(h), rng)
            if pair is not None:
                return pair
        return None

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n window pairs: (n,), (n,) window ids."""
        out = []
        while len(out) < n:
            u = rng.random()
            if u < self.positive_rate:
                pair = self._positive_pair(rng)
            elif u < self.positive_rate + self.hard_negative_rate:
                pair = self._hard_negative_pair(rng)
            else:
                pair = None
            pair = pair or self._random_pair(rng)
            if pair is None:
                raise ValueError("could not sample separated subgraph pairs: too few runs or revisits")
            out.append(pair)
        a, b = np.array(out, dtype=np.int64).T
        return a, b


class ScoreAccumulator:
    """The paper's average scheme (Alg. 1) without dense N x N matrices.

    ``add`` takes flat (query node, database node, score) triples from every evaluated subgraph pair;
    scores of a repeated node pair are summed and counted in a sparse table (sorted int64 keys), compacted
    whenever more than ``compact_every`` raw triples are buffered. ``topk`` ranks database nodes per
    query node by mean score.
    """

    def __init__(self, compact_every: int = 4_000_000):
        self.compact_every = compact_every
        self._keys: list[np.ndarray] = []  # int64 (query << 32) | database
        self._sums: list[np.ndarray] = []
        self._counts: list[np.ndarray] = []
        self._buffered = 0
        self._compacted = True

    def add(self, query: np.ndarray, database: np.ndarray, score: np.ndarray) -> None:
        query, database = np.asarray(query, np.int64).ravel(), np.asarray(database, np.int64).ravel()
        score = np.asarray(score, np.float64).ravel()
        if not len(query) == len(database) == len(score):
            raise ValueError(f"add: {len(query)} queries, {len(database)} database ids, {len(score)} scores")
        if len(query) and (min(query.min(), database.min()) < 0 or max(query.max(), database.max()) >= 2**31):
            raise ValueError("add: node ids must be in [0, 2**31)")
        self._keys.append((query << 32) | database)
        self._sums.append(score)
        self._counts.append(np.ones(len(score)))
        self._buffered += len(score)
        self._compacted = False
        if self._buffered > self.compact_every:
            self._compact()

    def _compact(self) -> None:
        if self._compacted:
            return
        keys, inv = np.unique(np.concatenate(self._keys), return_inverse=True)
        self._keys = [keys]
        self._sums = [np.bincount(inv, np.concatenate(self._sums), len(keys))]
        self._counts = [np.bincount(inv, np.concatenate(self._counts), len(keys))]
        self._buffered = len(keys)
        self._compacted = True

    def means(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(query ids, database ids, mean score, count) of every seen node pair, sorted by (query, db)."""
        self._compact()
        if not self._keys:
            empty = np.zeros(0, np.int64)
            return empty, empty, np.zeros(0), np.zeros(0)
        keys, sums, counts = self._keys[0], self._sums[0], self._counts[0]
        return keys >> 32, keys & 0xFFFFFFFF, sums / counts, counts

    def topk(self, query_ids: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k database nodes per query by mean score: ids (Q,k) (-1 = fewer seen), scores (Q,k) (-inf).

        Rows follow ``query_ids``; ties are broken by the smaller database id.
        """
        query_ids = np.asarray(query_ids, np.int64).ravel()
        ids = np.full((len(query_ids), k), -1, np.int64)
        scores = np.full((len(query_ids), k), -np.inf)
        q, d, mean, _ = self.means()
        if len(q) == 0 or len(query_ids) == 0:
            return ids, scores
        order = np.lexsort((-mean, q))  # by query, then mean descending (stable: db id ascending)
        q, d, mean = q[order], d[order], mean[order]
        _, first, group = np.unique(q, return_index=True, return_counts=True)
        rank = np.arange(len(q)) - np.repeat(first, group)
        sorter = np.argsort(query_ids)
        row = sorter[np.minimum(np.searchsorted(query_ids, q, sorter=sorter), len(query_ids) - 1)]
        keep = (rank < k) & (query_ids[row] == q)
        ids[row[keep], rank[keep]] = d[keep]
        scores[row[keep], rank[keep]] = mean[keep]
        return ids, scores
