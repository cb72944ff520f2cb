"""Place-recognition recall: AR@N (N = 1..25) and AR@1%.

A query counts only if the database holds at least one true match (a keynode within ``radius`` metres,
25 m in the paper). AR@N is the fraction of those queries whose top-N retrieved keynodes contain a true
match. AR@1% uses N = max(1, ceil(len(database) / 100)) by default: the smallest N that covers at least 1%
of the database. PointNetVLAD-style code uses ``max(1, round(n / 100))`` with Python's round-half-to-even
(250 -> 2, 350 -> 4); ``rounding="round"`` reproduces it for comparisons with published numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree


def one_percent_n(database_size: int, rounding: Literal["ceil", "round"] = "ceil") -> int:
    """Number of candidates N for AR@1% of a database of ``database_size`` keynodes."""
    if database_size < 1:
        raise ValueError(f"database must hold at least one keynode, got {database_size}")
    if rounding == "ceil":
        return max(1, math.ceil(database_size / 100))
    if rounding == "round":
        return max(1, round(database_size / 100))
    raise ValueError(f"rounding must be 'ceil' or 'round', got {rounding!r}")


@dataclass
class RecallResult:
    """Recall of one retrieval method over the queries that have a true match."""

    recall_at_n: np.ndarray  # (n_max,) AR@1..AR@n_max, fractions in [0, 1]
    ar1: float  # AR@1
    ar1_percent: float  # AR@1%
    one_percent_n: int  # the N used for AR@1% (the median over queries when databases differ)
    num_queries: int  # queries with at least one true match (the denominator)

    def summary(self) -> str:
        return (
            f"AR@1 {100 * self.ar1:.1f}%  AR@1% (top {self.one_percent_n}) {100 * self.ar1_percent:.1f}%  "
            f"over {self.num_queries} queries"
        )


def true_matches(
    query_positions: np.ndarray, database_positions: np.ndarray, radius: float
) -> list[np.ndarray]:
    """Database rows within ``radius`` metres of each query: a list (Q) of int arrays."""
    if len(database_positions) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(query_positions))]
    found = cKDTree(database_positions).query_ball_point(query_positions, radius)
    return [np.asarray(sorted(f), np.int64) for f in found]


def recall_from_ranking(
    ranked: np.ndarray,
    matches: list[np.ndarray],
    database_size: int | np.ndarray,
    n_max: int = 25,
    rounding: Literal["ceil", "round"] = "ceil",
) -> RecallResult:
    """Recall from ranked candidates.

    ranked (Q,K) database ids best first, -1 = no candidate; matches: list (Q) of true database ids;
    database_size: one size or (Q,) per query (databases that grow, as in SLAM), which sets N for AR@1%.
    K must be at least min(size, max(n_max, AR@1% N)) so that no needed rank is missing. Queries without
    a true match are left out; with none left, every recall is 0.
    """
    ranked = np.asarray(ranked, dtype=np.int64)
    if ranked.ndim != 2 or len(ranked) != len(matches):
        raise ValueError(f"ranked must be (Q, K) with Q = {len(matches)} queries, got {ranked.shape}")
    sizes = np.broadcast_to(np.asarray(database_size, dtype=np.int64), (len(matches),))
    has = np.array([len(m) > 0 for m in matches], dtype=bool)
    n1 = np.array([one_percent_n(int(n), rounding) for n in sizes[has]], dtype=np.int64)
    if has.any():
        need = int(np.minimum(sizes[has], np.maximum(n_max, n1)).max())
        if ranked.shape[1] < need:
            raise ValueError(f"ranked has {ranked.shape[1]} candidates per query, need {need}")
    hits = np.zeros((int(has.sum()), ranked.shape[1]), dtype=bool)  # (Q',K) candidate is a true match
    for row, i in enumerate(np.flatnonzero(has)):
        hits[row] = np.isin(ranked[i], matches[i]) & (ranked[i] >= 0)
    first = np.where(hits.any(1), hits.argmax(1), np.iinfo(np.int64).max)  # rank of the first true match
    q = max(1, len(hits))
    curve = np.array([(first < n).sum() / q for n in range(1, n_max + 1)])
    return RecallResult(
        recall_at_n=curve,
        ar1=float(curve[0]),
        ar1_percent=float((first < n1).sum() / q),
        one_percent_n=int(np.median(n1)) if len(n1) else 1,
        num_queries=int(has.sum()),
    )
