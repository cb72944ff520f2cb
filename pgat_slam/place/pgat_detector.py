"""The live P-GAT loop detector: causal subgraphs, a bounded shortlist, the average scheme online.

When keynode q arrives:
1. Query subgraph: the keynodes whose travel lies within ``window_m`` before q (q is its newest node).
2. Shortlist: every query node's nearest base descriptors among the keynodes more than
   ``exclude_recent_m`` of travel old (FAISS), best ``shortlist_k`` database nodes overall; the database
   subgraphs are the travel windows centred on them, clipped to that old prefix (nothing newer than
   the band is ever used).
3. One batched P-GAT forward pass: the query subgraph against each database subgraph. Positions are
   the keynodes' current poses (odometry or optimised), which P-GAT normalises per subgraph.
4. The paper's average scheme, restricted to what was computed: every (query node, database node)
   probability is summed and counted across all the query windows that contained the query node
   (windows ending at q, q-1, ...: all causal). Entries are dropped once their query node leaves the
   query window, so memory stays bounded.
5. Candidates: for each query-window node, its best database node by averaged probability, if at least
   ``min_probability`` and not yet verified; the best ``max_candidates`` of those, highest first.
6. With a ``base`` detector (``detector.pgat.candidates: union``, the default): the base descriptor
   detector's candidates for the query, exactly as ``--detector descriptor`` proposes them and in its
   order, come first (annotated with P-GAT's averaged probability where P-GAT scored the pair), then
   P-GAT's own candidates that the base did not propose, for query-window nodes that have no closure in
   the graph yet (a second closure of a found revisit adds no recall, only the risk of a wrong one; a
   closure that waits for consistent support still gets it from P-GAT's candidates).
   Verification decides. So P-GAT never sends fewer revisits to verification than its base, and adds
   the ones only the subgraph comparison finds.
Cost per keynode is O(window x shortlist), independent of the map size except for the FAISS search.

With ``cache`` (the default) nothing that a query shares with the previous one is recomputed, and the
outputs are the same (within float rounding; tests/test_pgat_detector.py compares both paths):
- travel is kept as a growing numpy array instead of converting the database's list per query;
- the shortlist is incremental: each query-window node keeps its nearest neighbours and how many
  keynodes were indexed then; later queries score only the keynodes indexed since (a new node is searched
  in full once);
- P-GAT's per-subgraph part (``PGAT.prepare``: encoding and the first intra block) runs once for the
  query window instead of once per pair, and is kept for each database window while its members and
  their positions are unchanged (an optimised pose invalidates it); the pairs then go through
  ``PGAT.match``, which runs both subgraphs of every pair through each block in one call.
Both score heads take the cached path (the residual head's base cosine is computed from the descriptors).
``cache=False`` is the plain path (one ``PGAT.forward`` per query, FAISS over the whole window), kept as
the baseline of ``benchmarks/pgat_latency.py --no-cache``.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from pgat_slam.place.descriptors import yaw_search_views
from pgat_slam.place.detectors import DescriptorDetector, DescriptorIndex, KeynodeDatabase, LoopDetector
from pgat_slam.lazy import LazyModule
from pgat_slam.types import LoopCandidate

torch = LazyModule("torch")  # with the model, at the first forward pass (a short run never needs it)

if TYPE_CHECKING:  # annotations only: pgat_slam.config checks detector names against pgat_slam.place.detectors
    from pgat_slam.config import Config
    from pgat_slam.place.model import PGAT

CHECKPOINT_DIR = Path(__file__).parents[1] / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "pgat_sim_small_residual.pt"  # warm-started from pgat_sim_small.pt (its card)


def stack_subgraphs(db: KeynodeDatabase, rows: list[np.ndarray], device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Subgraphs of ``db`` (one array of keynode positions per row) as P-GAT's padded batch:
    positions (B, N, 3), descriptors (B, N, E), mask (B, N), N = the longest row."""
    size = max(len(r) for r in rows)
    pos = np.zeros((len(rows), size, 3))
    desc = np.zeros((len(rows), size, len(db.descriptors[0])), np.float32)
    mask = np.zeros((len(rows), size), bool)
    for b, r in enumerate(rows):
        pos[b, : len(r)] = [db.poses[i][:3, 3] for i in r]
        desc[b, : len(r)] = [db.descriptors[i] for i in r]
        mask[b, : len(r)] = True
    return torch.from_numpy(pos).to(device), torch.from_numpy(desc).to(device), torch.from_numpy(mask).to(device)


def default_checkpoint() -> Path | None:
    """The checkpoint shipped with the package (trained on simulated sessions), if present."""
    return DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None


def _torch_mode(mode: str):
    """``torch.<mode>()`` around a method, entered when it is called (torch is imported on first use)."""
    def decorate(fn):
        @functools.wraps(fn)
        def wrapped(self, *args, **kwargs):
            self.model  # noqa: B018  (loaded outside the mode: weights made in inference mode are inference tensors)
            with getattr(torch, mode)():
                return fn(self, *args, **kwargs)
        return wrapped
    return decorate


def card_fits(config: Config) -> bool:
    """True when the checkpoint's JSON card (beside it) says it was trained for this configuration (encoder,
    descriptor dim, window); the model can then load at the first forward pass. False (no card, or a mismatch):
    load it now, so that a mismatch is refused before the run, with load_detector_model's message."""
    d = config.detector
    path = d.pgat.checkpoint or default_checkpoint()
    card = Path(path).with_suffix(".json") if path is not None else None
    if card is None or not card.is_file():
        return False
    try:
        meta = json.loads(card.read_text())
        trained = float(meta["train_config"]["max_travel"])
        return (meta["encoder"] == config.descriptor.encoder and int(meta["descriptor_dim"]) == config.descriptor.dim
                and math.isclose(trained, d.pgat.window_m, rel_tol=1e-6))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def load_detector_model(config: Config) -> PGAT:
    """The model of ``detector.pgat.checkpoint`` (or the shipped one), refused unless it was trained for this
    configuration: the same encoder and descriptor dim, and subgraphs of ``detector.pgat.window_m`` of travel."""
    d = config.detector
    path = d.pgat.checkpoint or default_checkpoint()
    if path is None:
        raise ValueError("the pgat detector needs a checkpoint: none ships with this install; "
                         "train one with `pgat-slam train` and pass detector.pgat.checkpoint")
    from pgat_slam.place.model import load_checkpoint

    model, meta = load_checkpoint(path, map_location=d.pgat.device, descriptor_dim=config.descriptor.dim,
                                  encoder=config.descriptor.encoder)
    trained = (meta.get("train_config") or {}).get("max_travel")
    if trained is not None and not math.isclose(float(trained), d.pgat.window_m, rel_tol=1e-6):
        raise ValueError(f"{path}: trained on subgraphs of {float(trained):g} m of travel, detector.pgat.window_m is "
                         f"{d.pgat.window_m:g} m (set window_m to {float(trained):g} or train for {d.pgat.window_m:g} m)")
    return model


def union_candidates(base: list[LoopCandidate], keys: list[tuple[int, int]], sums: dict[tuple[int, int], list[float]],
                     name: str) -> list[LoopCandidate]:
    """The base detector's candidates as P-GAT's (``detector.pgat.candidates: union``): renamed ``name``, marked
    ``base_candidate``, each with P-GAT's average probability where ``sums`` holds its pair (``keys``: the pairs'
    (query position, match position))."""
    out = []
    for c, key in zip(base, keys):
        extras = dict(c.extras, base_candidate=1.0)
        if (acc := sums.get(key)) is not None:
            extras["pgat_probability"] = acc[0] / acc[1]
        out.append(LoopCandidate(query_id=c.query_id, match_id=c.match_id, score=c.score, detector=name,
                                 yaw_guess=c.yaw_guess, extras=extras))
    return out


def best_by_average(sums: dict[tuple[int, int], list[float]], done: set[tuple[int, int]], min_probability: float,
                    max_candidates: int, skip_query=None) -> list[tuple[float, int, int]]:
    """The candidates of the average scheme: for each query position i, its database position j of highest mean
    probability (``sums[(i, j)]`` = [sum, count] over the query windows that held both), if at least
    ``min_probability`` and (i, j) not in ``done``; the best ``max_candidates`` as (mean, i, j), highest first
    (ties: newer query first). ``skip_query(i)``: leave query position i out."""
    best: dict[int, tuple[float, int]] = {}
    skipped: dict[int, bool] = {}  # skip_query per query position, asked once
    for (i, j), (total, count) in sums.items():
        mean = total / count
        if mean < min_probability or (i, j) in done:
            continue
        if skip_query is not None:
            skip = skipped.get(i)
            if skip is None:
                skip = skipped[i] = bool(skip_query(i))
            if skip:
                continue
        if mean > best.get(i, (-1.0, -1))[0]:
            best[i] = (mean, j)
    ranked = sorted(((m, i, j) for i, (m, j) in best.items()), key=lambda t: (-t[0], -t[1], t[2]))
    return ranked[:max_candidates]


class PGATDetector(LoopDetector):
    name = "pgat"

    def __init__(self, model: PGAT | None = None, *, loader: Callable[[], PGAT] | None = None, window_m: float = 100.0, exclude_recent_m: float = 60.0, shortlist_k: int = 8,
                 min_probability: float = 0.8, max_candidates: int = 3, device: str = "cpu", keep_attention: bool = True,
                 cache: bool = True, base: DescriptorDetector | None = None):
        if (model is None) == (loader is None):
            raise ValueError("give a model or a loader, not both")
        self._device_name = device
        self._model = None if model is None else model.to(device).eval()
        self._loader = loader
        self.base = base  # the base descriptor detector whose candidates are kept (union), or None
        self.window_m = window_m
        self.exclude_recent_m = exclude_recent_m
        self.shortlist_k = shortlist_k
        self.min_probability = min_probability
        self.max_candidates = max_candidates
        self.keep_attention = keep_attention
        self.cache = cache
        self.reset()

    @property
    def model(self) -> PGAT:
        """The P-GAT model, loaded on first use where the detector was made with a loader."""
        if self._model is None:
            self._model = self._loader().to(self._device_name).eval()
        return self._model

    @model.setter
    def model(self, model: PGAT) -> None:
        self._model = model

    @property
    def device(self):
        return torch.device(self._device_name)

    @classmethod
    def from_config(cls, config: Config, model: PGAT | None = None, keep_attention: bool = True,
                    cache: bool = True) -> PGATDetector:
        """The detector ``config.detector`` describes, around ``model`` or the configured checkpoint's."""
        d = config.detector

        def load() -> PGAT:
            if d.pgat.threads > 0:
                torch.set_num_threads(d.pgat.threads)  # process-wide: small batches run fastest on one thread
            return load_detector_model(config)

        loader = None
        if model is None and card_fits(config):
            loader = load  # at the first forward pass
        elif model is None:
            model = load()  # now: a checkpoint that does not fit is refused before the run
        base = DescriptorDetector.from_config(config) if d.pgat.candidates == "union" else None
        return cls(model, loader=loader, window_m=d.pgat.window_m, exclude_recent_m=d.exclude_recent_m, shortlist_k=d.pgat.shortlist_k,
                   min_probability=d.pgat.min_probability, max_candidates=d.max_candidates, device=d.pgat.device,
                   keep_attention=keep_attention, cache=cache, base=base)

    def reset(self) -> None:
        if self.base is not None:
            self.base.reset()
        self._index = DescriptorIndex(self.exclude_recent_m)
        self._sums: dict[tuple[int, int], list[float]] = {}  # (query pos, db pos) -> [sum, count]
        self._verified: set[tuple[int, int]] = set()
        self._closed: set[int] = set()  # keynode ids with a closure in the graph (union: P-GAT adds none for them)
        self.last: dict | None = None  # what the last forward pass saw, for visualisation
        self.used_positions: list[tuple[int, int]] = []  # (query, newest db position used): causality audit
        self._travel = np.zeros(0)  # (capacity,) m, db.travel copied as it grows; valid up to _travel_n
        self._travel_n = 0
        self._hits: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}  # pos -> (indexed, sims (k,), ids (k,))
        self._prepared: dict[tuple[int, int], tuple[list[int], np.ndarray, torch.Tensor]] = {}  # (lo, hi) -> ids, pos, (M,W)
        self.cache_stats = {"windows": 0, "prepared": 0}  # database windows scored / prepared afresh

    def _travel_array(self, db: KeynodeDatabase) -> np.ndarray:
        """db.travel as a numpy array (len(db),); with the cache, only the keynodes added since are copied."""
        if not self.cache:
            return np.asarray(db.travel)
        n, have = len(db.travel), self._travel_n
        if have > n or (have and self._travel[have - 1] != db.travel[have - 1]):  # rewound or replaced
            have = 0
            self._hits.clear()
            self._prepared.clear()
        if n > len(self._travel):
            grown = np.zeros(max(2 * len(self._travel), n, 256))
            grown[:have] = self._travel[:have]
            self._travel = grown
        self._travel[have:n] = db.travel[have:n]
        self._travel_n = n
        return self._travel[:n]

    # -- windows ---------------------------------------------------------------------------------------
    def _query_window(self, travel: np.ndarray, q: int) -> np.ndarray:
        travel = travel[: q + 1]
        start = int(np.searchsorted(travel, travel[q] - self.window_m, side="left"))
        return np.arange(start, q + 1)

    def _database_window(self, travel: np.ndarray, centre: int, n: int) -> tuple[int, int]:
        lo = int(np.searchsorted(travel[:n], travel[centre] - self.window_m / 2, side="left"))
        hi = int(np.searchsorted(travel[:n], travel[centre] + self.window_m / 2, side="right"))
        return lo, max(hi, centre + 1)

    # -- detection -------------------------------------------------------------------------------------
    def detect(self, db: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        if self.base is None:
            return self._detect_pgat(db, query)
        base = self.base.detect(db, query)  # best first, as the descriptor detector proposes them
        keys = [(query, db.index_of(c.match_id)) for c in base]
        self._verified.update(keys)  # P-GAT does not propose these pairs again
        own = self._detect_pgat(db, query)
        return union_candidates(base, keys, self._sums, self.name) + own

    def closed(self, query_id: int, match_id: int) -> None:
        self._closed.add(int(query_id))

    def _detect_pgat(self, db: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        """P-GAT's own candidates (steps 1-5 of the module docstring)."""
        travel = self._travel_array(db)
        window = self._query_window(travel, query)
        alive = set(window.tolist())
        self._sums = {k: v for k, v in self._sums.items() if k[0] in alive}
        eligible = int(np.searchsorted(travel[: query + 1], travel[query] - self.exclude_recent_m, side="right"))
        n = self._index.sync(db, query, eligible if self.cache else None)
        if n == 0:
            return []

        # Shortlist: nearest old keynodes of every query-window node, best shortlist_k overall.
        k = min(self.shortlist_k, n)
        sims, idx = self._shortlist(db, window, n, k) if self.cache else \
            self._index.search(np.stack([db.descriptors[i] for i in window]), k)
        best: dict[int, float] = {}
        for s, j in zip(sims.ravel(), idx.ravel()):
            if j >= 0 and s > best.get(int(j), -np.inf):
                best[int(j)] = float(s)
        centres = sorted(best, key=lambda j: (-best[j], j))[:k]
        windows = sorted({self._database_window(travel, c, n) for c in centres})
        self.used_positions.append((query, max(hi for _, hi in windows) - 1))

        probs, attention = (self._score_cached if self.cache else self._score)(db, window, windows)
        if self.cache:
            self._accumulate(travel, window, windows, probs)
            self._remember(db, query, window, windows, probs, attention)
            return self._candidates(db, window)
        for (lo, hi), p in zip(windows, probs):
            for a, i in enumerate(window):
                # an older query-window node may sit close to the database: keep only pairs that are
                # themselves more than exclude_recent_m of travel apart
                limit = travel[i] - self.exclude_recent_m
                for b, j in enumerate(range(lo, hi)):
                    if travel[j] >= limit:
                        break
                    acc = self._sums.setdefault((int(i), j), [0.0, 0])
                    acc[0] += float(p[a, b])
                    acc[1] += 1
        self._remember(db, query, window, windows, probs, attention)
        return self._candidates(db, window)

    def _accumulate(self, travel: np.ndarray, window: np.ndarray, windows: list[tuple[int, int]], probs) -> None:
        """The loop of ``detect`` on Python floats: the same sums, in the same order, in a fraction of the time.

        Travel is non-decreasing, so the pairs of query node i that lie outside i's recent band are the
        database window's first ``searchsorted(travel[lo:hi], travel[i] - exclude_recent_m)`` nodes.
        """
        sums = self._sums
        limits = travel[window] - self.exclude_recent_m  # (N,)
        for (lo, hi), p in zip(windows, probs):
            counts = np.searchsorted(travel[lo:hi], limits, side="left").tolist()
            for i, row, c in zip(window.tolist(), p.tolist(), counts):
                for j, v in zip(range(lo, lo + c), row[:c]):
                    acc = sums.get((i, j))
                    if acc is None:
                        sums[(i, j)] = [v, 1]
                    else:
                        acc[0] += v
                        acc[1] += 1

    def _shortlist(self, db: KeynodeDatabase, window: np.ndarray, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Each window node's k nearest of the n indexed keynodes: similarities (Q, k), positions (Q, k).

        A node seen by an earlier query merges its kept neighbours with the keynodes indexed since; a node
        seen first (the query) is searched in full. k only grows while n < shortlist_k, and then the kept
        lists hold every indexed keynode, so the merge is exact.
        """
        self._hits = {i: h for i, h in self._hits.items() if i >= window[0] and h[0] <= n}
        fresh = [i for i in window.tolist() if i not in self._hits]
        if fresh:
            s, j = self._index.search(np.stack([db.descriptors[i] for i in fresh]), k)
            self._hits |= {i: (n, s[r], j[r]) for r, i in enumerate(fresh)}
        sims, idx = np.empty((len(window), k), np.float32), np.empty((len(window), k), np.int64)
        nodes = window.tolist()
        behind: dict[int, list[int]] = {}  # indexed count when last searched -> window nodes that lag behind n
        for i in nodes:
            if self._hits[i][0] < n:
                behind.setdefault(self._hits[i][0], []).append(i)
        for done, group in behind.items():  # score the keynodes indexed since (one product per group), keep the best k
            new = np.stack([db.descriptors[i] for i in group]) @ np.stack(db.descriptors[done:n]).T  # (G, n - done)
            for i, row in zip(group, new):
                _, s, j = self._hits[i]
                s, j = np.concatenate([s, row]), np.concatenate([j, np.arange(done, n)])
                top = np.argsort(-s, kind="stable")[:k]
                self._hits[i] = (n, s[top], j[top])
        for r, i in enumerate(nodes):
            _, s, j = self._hits[i]
            sims[r], idx[r] = s[:k], j[:k]
        return sims, idx

    @_torch_mode("inference_mode")
    def _score_cached(self, db: KeynodeDatabase, window: np.ndarray, windows: list[tuple[int, int]]):
        """``_score`` through ``PGAT.prepare`` (query window once, database windows kept) and ``PGAT.match``."""
        def tensors(rows: list[np.ndarray], positions: list[np.ndarray]):
            size = max(len(r) for r in rows)
            pos = np.zeros((len(rows), size, 3))
            desc = np.zeros((len(rows), size, len(db.descriptors[0])), np.float32)
            mask = np.zeros((len(rows), size), bool)
            for b, (r, p) in enumerate(zip(rows, positions)):
                pos[b, : len(r)] = p
                desc[b, : len(r)] = [db.descriptors[i] for i in r]
                mask[b, : len(r)] = True
            return (torch.from_numpy(pos).to(self.device), torch.from_numpy(desc).to(self.device),
                    torch.from_numpy(mask).to(self.device))

        def positions(lo: int, hi: int) -> np.ndarray:  # (M, 3) current positions of keynodes lo..hi-1
            return np.array([db.poses[i][:3, 3] for i in range(lo, hi)])

        kept, todo = {}, []
        for lo, hi in windows:
            ids, pos = db.ids[lo:hi], positions(lo, hi)
            entry = self._prepared.get((lo, hi))
            if entry is not None and entry[0] == ids and np.array_equal(entry[1], pos):
                kept[(lo, hi)] = entry
            else:
                todo.append((lo, hi, ids, pos))
        # one prepare call for the query window and the new (or moved) database windows: row 0 is the query
        rows = [window] + [np.arange(lo, hi) for lo, hi, _, _ in todo]
        x = self.model.prepare(*tensors(rows, [positions(window[0], window[-1] + 1)] + [p for *_, p in todo]))
        xa = x[:1, : len(window)]  # (1,N,W)
        for b, (lo, hi, ids, pos) in enumerate(todo, start=1):
            kept[(lo, hi)] = (ids, pos, x[b, : hi - lo])
        self._prepared = kept  # only this query's windows: the next query shares most of them
        self.cache_stats["windows"] += len(windows)
        self.cache_stats["prepared"] += len(todo)

        size = max(hi - lo for lo, hi in windows)
        xb = torch.zeros(len(windows), size, xa.shape[-1], dtype=xa.dtype, device=self.device)  # (B,M,W)
        mb = torch.zeros(len(windows), size, dtype=torch.bool, device=self.device)
        for b, (lo, hi) in enumerate(windows):
            xb[b, : hi - lo] = kept[(lo, hi)][2]
            mb[b, : hi - lo] = True
        ma = torch.ones(len(windows), len(window), dtype=torch.bool, device=self.device)
        base = None
        if self.model.cfg.score_head != "cosine":  # the residual head adds the input descriptors' cosine
            da = tensors([window], [np.zeros((len(window), 3))])[1]  # (1,N,E)
            dbd = tensors([np.arange(lo, hi) for lo, hi in windows], [np.zeros((hi - lo, 3)) for lo, hi in windows])[1]
            base = self.model.base_terms(da.expand(len(windows), -1, -1), dbd)  # (B,N,M), (B,N,M,V+1) with views
        out = self.model.match(xa.expand(len(windows), -1, -1), xb, ma, mb, return_attention=self.keep_attention,
                               base=base)
        prob = out["prob"].cpu().numpy()
        probs = [prob[b, : len(window), : hi - lo] for b, (lo, hi) in enumerate(windows)]
        attention = {k: v.cpu().numpy() for k, v in out.items() if k.startswith(("intra", "inter"))}
        return probs, attention

    @_torch_mode("no_grad")
    def _score(self, db: KeynodeDatabase, window: np.ndarray, windows: list[tuple[int, int]]):
        """One batched forward pass: the query window against every database window -> list of (N, M_l)."""
        pa, da, ma = stack_subgraphs(db, [window] * len(windows), self.device)
        pb, dbd, mb = stack_subgraphs(db, [np.arange(lo, hi) for lo, hi in windows], self.device)
        out = self.model(pa, da, ma, pb, dbd, mb, return_attention=self.keep_attention)
        prob = out["prob"].cpu().numpy()
        probs = [prob[b, : len(window), : hi - lo] for b, (lo, hi) in enumerate(windows)]
        attention = {k: v.cpu().numpy() for k, v in out.items() if k.startswith(("intra", "inter"))}
        return probs, attention

    def _candidates(self, db: KeynodeDatabase, window: np.ndarray) -> list[LoopCandidate]:
        closed = self._closed if self.base is not None else set()
        out = []
        for mean, i, j in best_by_average(self._sums, self._verified, self.min_probability, self.max_candidates,
                                          skip_query=lambda i: db.ids[i] in closed):
            self._verified.add((i, j))
            dist, yaw = yaw_search_views(db.query_views(i), db.contexts[j])
            out.append(LoopCandidate(query_id=db.ids[i], match_id=db.ids[j], score=mean, detector=self.name,
                                     yaw_guess=yaw, extras={"pgat_probability": mean, "scan_context_distance": dist,
                                                            "pgat_count": float(self._sums[(i, j)][1])}))
        return out

    def _remember(self, db, query, window, windows, probs, attention) -> None:
        """Keep the best-scoring database window of this pass (positions, similarity, attention)."""
        b = int(np.argmax([p.max() for p in probs]))
        lo, hi = windows[b]
        n, m = len(window), hi - lo  # crop the padding of this batch entry
        crop = {"intra_a": (n, n), "intra_b": (m, m), "inter_ab": (n, m), "inter_ba": (m, n)}
        self.last = {
            "query": query,
            "query_nodes": window.copy(),
            "match_nodes": np.arange(lo, hi),
            "similarity": probs[b],
            "best_probability": float(probs[b].max()),
            "attention": {k: v[b][:, : crop[k][0], : crop[k][1]] for k, v in attention.items()},  # (H, N, M) ...
        }
