"""Place-recognition evaluation: base descriptors vs P-GAT, side by side.

Protocols:
- multi-session (the paper's Oxford protocol): each run in turn gives the queries, the keynodes of all
  other runs the database; results are pooled over all queries;
- single-session revisit (the SLAM case): every keynode queries the keynodes of its own run that lie at
  least ``revisit_gap_m`` of travel behind it (its database grows along the run).
A query counts if its database holds a keynode within ``radius`` (25 m); see ``pgat_slam.learning.recall``.

Base retrieval ranks the database by cosine similarity of the raw descriptors. P-GAT retrieval scores
subgraph pairs and averages every node pair's scores over all pairs it appears in (Alg. 1,
``ScoreAccumulator``). Which database subgraphs a query subgraph is compared with:
- "all": every eligible one (exact, quadratic: small sets only);
- "shortlist" (default): the base top-``shortlist_nodes`` database keynodes of each query keynode vote for
  the database subgraphs that align them with the query keynode (``_aligned_votes``), and the
  ``shortlist_windows`` subgraphs with most votes are compared.
  P-GAT can then only retrieve keynodes of shortlisted subgraphs, and a node pair's mean is taken over
  fewer subgraph pairs than with "all". The shortlist scores far fewer subgraph pairs and costs recall,
  more so the weaker the model (a toy-data comparison: docs/results/place_recognition.md, "Notes carried
  from the code"): use "all" for final numbers on small sets, the shortlist to scale.
In single-session, a database subgraph is compared only if all its keynodes lie ``revisit_gap_m``
behind the query subgraph's first keynode, so no subgraph pair shares keynodes or near-in-time context.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pgat_slam.learning.device import resolve_device
from pgat_slam.learning.keynode_data import KeynodeSequence
from pgat_slam.learning.settings import EvalConfig
from pgat_slam.learning.recall import RecallResult, one_percent_n, recall_from_ranking, true_matches
from pgat_slam.learning.subgraphs import ScoreAccumulator, SubgraphIndex, collate
from pgat_slam.place.model import PGAT


@dataclass
class EvalReport:
    """Base-descriptor and P-GAT recall on the same queries."""

    protocol: str
    base: RecallResult
    pgat: RecallResult
    num_pairs: int  # subgraph pairs P-GAT scored
    seconds: float  # wall time of the P-GAT part

    def summary(self) -> str:
        return (
            f"{self.protocol}: base  {self.base.summary()}\n"
            f"{self.protocol}: P-GAT {self.pgat.summary()}  ({self.num_pairs} subgraph pairs, {self.seconds:.1f} s)"
        )


@dataclass
class _Task:
    """One retrieval problem over an index: queries, and which database keynodes/subgraphs each may use."""

    queries: np.ndarray  # (Q,) global node ids
    node_ok: Callable[[np.ndarray, np.ndarray], np.ndarray]  # (q (Q,1), d (1,D)) -> (Q,D) eligible
    query_windows: np.ndarray  # (Wq,) window ids
    window_ok: Callable[[int, np.ndarray], np.ndarray]  # (query window, db windows (K,)) -> (K,) eligible
    db_nodes: np.ndarray  # (D,) every node some query may retrieve
    db_windows: np.ndarray  # (Wd,) every window some query window may be compared with


def _base_ranking(index: SubgraphIndex, task: _Task, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Cosine-NN top-k of every query among its eligible database nodes: ids (Q,k) (-1 pad), sizes (Q,)."""
    db = task.db_nodes
    dd = index.descriptors[db]  # (D,E)
    ranked, sizes = np.full((len(task.queries), k), -1, np.int64), np.zeros(len(task.queries), np.int64)
    for s in range(0, len(task.queries), 1024):
        q = task.queries[s : s + 1024]
        ok = task.node_ok(q[:, None], db[None, :])  # (b,D)
        sim = np.where(ok, index.descriptors[q] @ dd.T, -np.inf)
        kk = min(k, len(db))
        top = np.argpartition(-sim, kk - 1, axis=1)[:, :kk]
        top = np.take_along_axis(top, np.argsort(-np.take_along_axis(sim, top, 1), 1, kind="stable"), 1)
        valid = np.isfinite(np.take_along_axis(sim, top, 1))
        ranked[s : s + len(q), :kk] = np.where(valid, db[top], -1)
        sizes[s : s + len(q)] = ok.sum(1)
    return ranked, sizes


def _aligned_votes(index: SubgraphIndex, wq: int, votes: np.ndarray) -> np.ndarray:
    """Database windows voted for by query window ``wq``'s base matches, most votes first.

    votes (n,k): base top-k database nodes of the n nodes of wq (-1 = none). A match d of the node at
    offset o votes for the window that puts d at offset o (same travel direction) and for the one that
    puts it at the mirrored offset (opposite direction), Hough-style: consistent matches pile up on
    well-aligned windows.
    """
    n = votes.shape[0]
    offset = np.repeat(np.arange(n), votes.shape[1])
    d = votes.ravel()
    offset, d = offset[d >= 0], d[d >= 0]
    run_first = np.searchsorted(index.run, index.run[d], side="left")  # first node of d's run
    target = np.maximum(np.concatenate([d - offset, d - (n - 1 - offset)]), np.tile(run_first, 2))
    w = np.minimum(np.searchsorted(index.starts, target, side="left"), index.num_windows - 1)
    dd = np.tile(d, 2)
    w = w[(index.starts[w] <= dd) & (dd < index.ends[w])]  # the window must contain its voter
    cand, count = np.unique(w, return_counts=True)
    return cand[np.argsort(-count, kind="stable")]


def _window_pairs(index: SubgraphIndex, task: _Task, cfg: EvalConfig, base: np.ndarray) -> np.ndarray:
    """(P,2) (query window, database window) pairs to score."""
    row = np.full(len(index.positions), -1, np.int64)
    row[task.queries] = np.arange(len(task.queries))
    in_db = np.zeros(index.num_windows, bool)
    in_db[task.db_windows] = True
    out = []
    for wq in task.query_windows:
        if cfg.candidates == "all":
            cand = task.db_windows
        else:
            cand = _aligned_votes(index, int(wq), base[row[index.starts[wq] : index.ends[wq]], : cfg.shortlist_nodes])
            cand = cand[in_db[cand]]
        cand = cand[task.window_ok(int(wq), cand)]
        if cfg.candidates == "shortlist":
            cand = cand[: cfg.shortlist_windows]
        out.append(np.stack([np.full(len(cand), wq), cand], 1))
    return np.concatenate(out) if out else np.zeros((0, 2), np.int64)


@torch.inference_mode()
def _pgat_scores(model: PGAT, index: SubgraphIndex, pairs: np.ndarray, cfg: EvalConfig) -> ScoreAccumulator:
    device = resolve_device(cfg.device)
    model = model.to(device).eval()
    acc = ScoreAccumulator()
    for s in range(0, len(pairs), cfg.batch_size):
        a = collate(index, pairs[s : s + cfg.batch_size, 0]).to(device)
        b = collate(index, pairs[s : s + cfg.batch_size, 1]).to(device)
        prob = model(a.pos, a.desc, a.mask, b.pos, b.desc, b.mask)["prob"]  # (B,N,M)
        valid = a.mask[:, :, None] & b.mask[:, None, :]
        q = a.ids[:, :, None].expand_as(prob)[valid]
        d = b.ids[:, None, :].expand_as(prob)[valid]
        acc.add(q.cpu().numpy(), d.cpu().numpy(), prob[valid].float().cpu().numpy())
    return acc


def _run(protocol: str, model: PGAT, index: SubgraphIndex, tasks: list[_Task], cfg: EvalConfig) -> EvalReport:
    base_ranked, pgat_ranked, matches, sizes = [], [], [], []
    num_pairs, seconds = 0, 0.0
    for task in tasks:
        k_base = max(cfg.n_max, cfg.shortlist_nodes, one_percent_n(max(1, len(task.db_nodes)), cfg.rounding))
        base, size = _base_ranking(index, task, k_base)
        near = true_matches(index.positions[task.queries], index.positions[task.db_nodes], cfg.radius)
        for q, m in zip(task.queries, near):
            d = task.db_nodes[m]
            matches.append(d[task.node_ok(np.array([[q]]), d[None, :])[0]])
        t0 = time.perf_counter()
        pairs = _window_pairs(index, task, cfg, base)
        acc = _pgat_scores(model, index, pairs, cfg)
        pgat_ranked.append(acc.topk(task.queries, k_base)[0])
        seconds += time.perf_counter() - t0
        num_pairs += len(pairs)
        base_ranked.append(base)
        sizes.append(np.maximum(size, 1))
    k = max(r.shape[1] for r in base_ranked)
    pad = lambda rs: np.concatenate([np.pad(r, ((0, 0), (0, k - r.shape[1])), constant_values=-1) for r in rs])
    sizes = np.concatenate(sizes)
    return EvalReport(
        protocol=protocol,
        base=recall_from_ranking(pad(base_ranked), matches, sizes, cfg.n_max, cfg.rounding),
        pgat=recall_from_ranking(pad(pgat_ranked), matches, sizes, cfg.n_max, cfg.rounding),
        num_pairs=num_pairs,
        seconds=seconds,
    )


def evaluate_multi_session(model: PGAT, sequences: list[KeynodeSequence], cfg: EvalConfig | None = None) -> EvalReport:
    """Each run's keynodes query the keynodes of all other runs (paper's protocol)."""
    cfg = cfg or EvalConfig()
    if len(sequences) < 2:
        raise ValueError(f"multi-session evaluation needs at least 2 runs, got {len(sequences)}")
    index = SubgraphIndex.build(sequences, cfg.max_travel, cfg.max_nodes)
    wrun = index.window_run
    tasks = []
    for r in range(len(sequences)):
        other = np.flatnonzero(wrun != r)
        tasks.append(
            _Task(
                queries=np.flatnonzero(index.run == r),
                node_ok=lambda q, d: index.run[q] != index.run[d],
                query_windows=np.flatnonzero(wrun == r),
                window_ok=lambda wq, ws: np.ones(len(ws), bool),
                db_nodes=np.flatnonzero(index.run != r),
                db_windows=other,
            )
        )
    return _run("multi-session", model, index, tasks, cfg)


def evaluate_single_session(model: PGAT, sequence: KeynodeSequence, cfg: EvalConfig | None = None) -> EvalReport:
    """Every keynode queries the keynodes at least ``revisit_gap_m`` of travel behind it (SLAM revisits)."""
    cfg = cfg or EvalConfig()
    index = SubgraphIndex.build([sequence], cfg.max_travel, cfg.max_nodes)
    t, gap = index.travel, cfg.revisit_gap_m
    last_travel = t[index.ends - 1]  # (W,) travel of each window's last node
    task = _Task(
        queries=np.arange(len(sequence)),
        node_ok=lambda q, d: t[d] <= t[q] - gap,
        query_windows=np.arange(index.num_windows),
        window_ok=lambda wq, ws: last_travel[ws] <= t[index.starts[wq]] - gap,
        db_nodes=np.arange(len(sequence)),
        db_windows=np.arange(index.num_windows),
    )
    return _run("single-session", model, index, [task], cfg)


def plot_recall(report: EvalReport, path: str | Path) -> None:
    """Recall@N curves of base descriptors and P-GAT as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.arange(1, len(report.base.recall_at_n) + 1)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(n, 100 * report.base.recall_at_n, "o-", ms=3, label=f"base (AR@1 {100 * report.base.ar1:.1f}%)")
    ax.plot(n, 100 * report.pgat.recall_at_n, "o-", ms=3, label=f"P-GAT (AR@1 {100 * report.pgat.ar1:.1f}%)")
    ax.set_xlabel("N (top-N candidates)")
    ax.set_ylabel("recall@N [%]")
    ax.set_title(f"{report.protocol}, {report.base.num_queries} queries")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    from pgat_slam.io.plots import save_figure

    save_figure(fig, path, dpi=100)
    plt.close(fig)


# -- several worlds / runs, pooled; the live detector's threshold ------------------------------------
def pool(results: Sequence[RecallResult]) -> RecallResult:
    """Recall over the union of the queries of several results (query-weighted means)."""
    w = np.array([r.num_queries for r in results], float)
    if w.sum() == 0:
        return results[0]
    mean = lambda xs: float(np.dot(w, xs) / w.sum())
    return RecallResult(
        recall_at_n=np.average(np.stack([r.recall_at_n for r in results]), axis=0, weights=w),
        ar1=mean([r.ar1 for r in results]),
        ar1_percent=mean([r.ar1_percent for r in results]),
        one_percent_n=int(np.median([r.one_percent_n for r in results])),
        num_queries=int(w.sum()),
    )


def world_groups(sequences: Sequence[KeynodeSequence]) -> list[list[KeynodeSequence]]:
    """Group simulated sequences by world seed (``sim_keynodes.world_seed`` of the name); anything else is one group."""
    from pgat_slam.learning.sim_keynodes import world_seed

    groups: dict[int | None, list[KeynodeSequence]] = {}
    for s in sequences:
        groups.setdefault(world_seed(s.name), []).append(s)
    return list(groups.values())


def evaluate_sequences(
    model: PGAT, sequences: Sequence[KeynodeSequence], protocol: str, cfg: EvalConfig
) -> EvalReport:
    """One protocol over several worlds / runs, pooled."""
    if protocol == "multi-session":
        reports = [evaluate_multi_session(model, g, cfg) for g in world_groups(sequences) if len(g) >= 2]
        if not reports:
            raise ValueError("multi-session evaluation needs a world with at least 2 runs")
    elif protocol == "single-session":
        reports = [evaluate_single_session(model, s, cfg) for s in sequences]
    else:
        raise ValueError(f"unknown protocol {protocol!r}; choose 'multi-session' or 'single-session'")
    return EvalReport(
        protocol=protocol,
        base=pool([r.base for r in reports]),
        pgat=pool([r.pgat for r in reports]),
        num_pairs=sum(r.num_pairs for r in reports),
        seconds=sum(r.seconds for r in reports),
    )


def recall_dict(r: RecallResult) -> dict:
    return {
        "ar1": round(100 * r.ar1, 2),
        "ar1_percent": round(100 * r.ar1_percent, 2),
        "one_percent_n": r.one_percent_n,
        "num_queries": r.num_queries,
        "recall_at_n": [round(100 * float(v), 2) for v in r.recall_at_n],
    }


def report_dict(report: EvalReport) -> dict:
    return {
        "protocol": report.protocol,
        "base": recall_dict(report.base),
        "pgat": recall_dict(report.pgat),
        "num_pairs": report.num_pairs,
        "pgat_seconds": round(report.seconds, 2),
    }


def detector_calibration(
    model: PGAT,
    sequences: Sequence[KeynodeSequence],
    window_m: float = 100.0,
    exclude_recent_m: float = 60.0,
    shortlist_k: int = 8,
    max_candidates: int = 3,
    radius: float = 25.0,
    max_false_rate: float = 0.01,
) -> dict:
    """Replay the live P-GAT detector over each sequence; candidate probabilities vs true distances.

    Returns thresholds -> (candidates, false) counts, the suggested min_probability, and the raw arrays.
    Positions fed to the detector are the sequences' own (drifted, for simulated data); the true
    distance uses the same positions (their error is small against ``radius``, see sim_keynodes).
    """
    from pgat_slam.place.detectors import KeynodeDatabase
    from pgat_slam.place.pgat_detector import PGATDetector

    probs, dists = [], []
    for seq in sequences:
        det = PGATDetector(model, window_m=window_m, exclude_recent_m=exclude_recent_m, shortlist_k=shortlist_k,
                           min_probability=0.0, max_candidates=max_candidates, keep_attention=False)
        db = KeynodeDatabase()
        for i in range(len(seq)):
            pose = np.eye(4)
            pose[:3, 3] = seq.positions[i]
            db.add(i, pose, 0.0, seq.descriptors[i], np.zeros((1, 4), np.float32), np.zeros((0, 3), np.float32))
            for c in det.detect(db, i):
                probs.append(c.score)
                dists.append(float(np.linalg.norm(seq.positions[c.query_id] - seq.positions[c.match_id])))
    probs, dists = np.asarray(probs), np.asarray(dists)
    false = dists > radius
    table = []
    for t in np.round(np.arange(0.5, 1.0, 0.02), 2):
        above = probs >= t
        table.append({"min_probability": float(t), "candidates": int(above.sum()), "false": int((above & false).sum()),
                      "true_within_10m": int((above & (dists < 10)).sum())})
    ok = [row["min_probability"] for row in table if row["candidates"] and row["false"] <= max_false_rate * row["candidates"]]
    return {
        "window_m": window_m,
        "candidates": int(len(probs)),
        "false_over_radius": int(false.sum()),
        "suggested_min_probability": ok[0] if ok else None,
        "max_false_rate": max_false_rate,
        "table": table,
    }
