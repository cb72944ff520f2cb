"""Pairwise consistency of loop closures with each other and with the odometry (PCM), live: one mechanism for
closures within a session and between a session and a prior map.

A closure (query q, match m, measured T_m_q) is checked before it may enter the pose graph. Its query is a
keynode of the live session (a position in its odometry chain); its match is a keynode of the same chain
(within a session) or of another, fixed chain (``add_chain``: a prior map's keynode poses, between sessions).

- Against the odometry alone (unary test, within a session): the correction ``inv(O_m_q) @ T_m_q`` between
  the odometry's relative pose O_m_q and the measured one must be explained by odometry drift over the
  travel between m and q plus the registration noise. Between sessions nothing relates the two frames
  before a closure is committed, so there is no unary test; the committed closures are the frame.
- Against every other closure of its group (pairwise test, Mangelson et al., ICRA 2018): closures a and b,
  with the session's odometry between their queries and the match chain's relative pose between their
  matches, form a cycle ``T_ma_qa @ O_qa_qb @ inv(T_mb_qb) @ R_mb_ma`` that composes to the identity when both
  are right. Within a session R is the odometry; between sessions it is the map's relative pose, so two
  inter-session closures are consistent exactly when they imply the same map-to-session transform within
  the covariance. The error, in GTSAM's tangent order [rx ry rz tx ty tz], is weighted by a diagonal
  covariance: twice the registration noise plus the drift of the two legs (sigmas that grow linearly with
  the session's travel between the queries and with the match chain's travel between the matches; a
  loop-closed map's error grows with the straight-line distance, which its chain reports as travel); the
  squared Mahalanobis distance must stay under the chi-square bound with 6 degrees of freedom. Closures of
  different groups (within the session, to one map) share no cycle and do not test each other.

Decision, live: the closures already handed to the graph ("committed") always form a consistent set per
group. A new closure that passes the unary test and agrees with every committed closure of its group is kept
"pending"; the largest set of such pending closures that are pairwise consistent (a maximum clique, exact:
these graphs hold tens of closures) is committed as soon as the group's committed set plus it holds
``min_support`` closures, counted by distinct query and distinct match keynodes (``distinct_support``): two
closures to the same match keynode agree whenever that keynode's cloud aliases, and the cycle they form tests
the odometry on the query side only. So a first, lone closure waits until a second closure agrees with it; a
false closure, which is alone in its disagreement, is never committed. A group of false closures that agree
with each other but not with the odometry fails the unary test. A closure that never finds support stays out.

Between sessions the committed set is the session's frame in the map, decided on the evidence so far. A
closure that contradicts it is kept as a rival; when the largest consistent set holding it outweighs the
committed set (more support), the frame is re-decided: that set is committed and the committed closures it
contradicts are retracted (``retracted``, which the caller takes out of its graph). Within a session every
committed closure also passed the unary test against the same odometry, so a contradicting closure is dropped.

The odometry relative poses come from the keynode poses as the caller hands them in: the pose of a
new keynode, relative to the previous keynode's pose at that moment, is its odometry step; the steps
are chained here, so later graph corrections do not enter the test.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pgat_slam.lazy import LazyModule

gtsam = LazyModule("gtsam")  # imported when the first closure is checked


class ConsistencyConfig(BaseModel):
    """PCM: the consistency of loop closures with each other and with the odometry."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="check closures for consistency before they enter the graph")
    min_support: int = Field(
        2, ge=1, description="closures a consistent set must hold before it enters the graph (1: no waiting)")
    distinct_support: bool = Field(
        True, description="the min_support closures must reach as many distinct query and distinct match keynodes: "
        "closures to one match keynode agree whenever that keynode's cloud aliases, and their cycle tests only the "
        "odometry on the query side")
    probability: float = Field(0.99, gt=0, lt=1, description="chi-square probability of the consistency bound (6 dof)")
    loop_trans_sigma: float = Field(0.2, gt=0, description="m, registration noise of one closure, per axis")
    loop_rot_sigma_deg: float = Field(0.5, gt=0, description="deg, registration noise of one closure, per axis")
    drift_trans_per_m: float = Field(
        0.02, gt=0, description="m of odometry translation drift per axis per metre of travel (1 sigma)")
    drift_rot_deg_per_m: float = Field(
        0.1, gt=0, description="deg of odometry rotation drift per axis per metre of travel (1 sigma)")
    max_pending: int = Field(200, ge=1, description="pending closures kept (the oldest are dropped first)")


@lru_cache(maxsize=8)
def _chi2_bound(probability: float, dof: int = 6) -> float:
    """The chi-square quantile, 2 P^-1(dof / 2, probability) with scipy.special's inverse regularised gamma
    function (scipy.stats.chi2.ppf is the same number, but importing scipy.stats would lengthen every run's start-up:
    docs/results/startup.md, "Notes carried from the code")."""
    from scipy.special import gammaincinv

    return float(2.0 * gammaincinv(dof / 2.0, probability))


def tangent(T: np.ndarray) -> np.ndarray:
    """(6,) tangent vector [rx ry rz tx ty tz] of a 4x4 pose (GTSAM's Pose3 logmap)."""
    return gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(T, dtype=np.float64)))


@dataclass(eq=False)  # identity: a closure is itself, whatever its numbers
class Closure:
    """What the consistency test needs of one closure; ``key`` identifies it to the caller."""

    key: object
    query: int  # keynode position (insertion order) in the session's odometry chain
    match: int  # keynode position in the match chain
    T_match_query: np.ndarray  # (4, 4) measured
    chain: str | None = None  # the match chain: None for the session's own, else a name given to ``add_chain``


@dataclass
class FixedChain:
    """Another session's keynodes (a prior map), fixed: relative poses from its poses, and as travel between two
    keynodes the straight-line distance (a loop-closed map's error grows with that, not with its path)."""

    poses: np.ndarray  # (K, 4, 4)

    def relative(self, a: int, b: int) -> np.ndarray:
        return np.linalg.inv(self.poses[a]) @ self.poses[b]

    def distance(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.poses[a][:3, 3] - self.poses[b][:3, 3]))


PAIR_CACHE = 500_000  # cached pair distances (the chains are fixed, so a pair's distance never changes)


@dataclass
class ConsistencyChecker:
    """Keeps the odometry chain of the keynodes, the fixed chains of prior maps and the committed / pending
    closures of every group (a group: the closures to one match chain)."""

    config: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    odometry: list[np.ndarray] = field(default_factory=list)  # (4, 4) per keynode, chained odometry frame
    travel: list[float] = field(default_factory=list)  # m, odometry path length per keynode
    committed: list[Closure] = field(default_factory=list)
    pending: list[Closure] = field(default_factory=list)
    chains: dict[str, FixedChain] = field(default_factory=dict)
    retracted: list[Closure] = field(default_factory=list)  # committed closures the last ``add`` took back
    _pairs: dict = field(default_factory=dict, repr=False)

    def add_keynode(self, step: np.ndarray) -> None:
        """Append a keynode by its odometry step (T_prev_new; ignored for the first keynode)."""
        step = np.asarray(step, dtype=np.float64)
        if not self.odometry:
            self.odometry.append(np.eye(4))
            self.travel.append(0.0)
            return
        self.odometry.append(self.odometry[-1] @ step)
        self.travel.append(self.travel[-1] + float(np.linalg.norm(step[:3, 3])))

    def add_chain(self, name: str, poses: np.ndarray) -> None:
        """A fixed chain closures may match into (a prior map's keynode poses, (K, 4, 4), in its own frame)."""
        self.chains[name] = FixedChain(np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4))

    def relative(self, a: int, b: int) -> np.ndarray:
        """(4, 4) odometry T_a_b between keynode positions a and b."""
        return np.linalg.inv(self.odometry[a]) @ self.odometry[b]

    def group(self, chain: str | None, closures: list[Closure] | None = None) -> list[Closure]:
        """The closures (default: committed) to match chain ``chain``."""
        return [c for c in (self.committed if closures is None else closures) if c.chain == chain]

    # -- persistence ----------------------------------------------------------------------------------
    def to_arrays(self, key_of: Callable[[object], int] = int) -> dict[str, np.ndarray]:
        """The odometry chain and the committed / pending closures of the session's own group (``key_of`` turns keys
        into ints); closures to other chains belong to the run that holds the chains and are not saved."""
        rows = [(key_of(c.key), c.query, c.match, state, *np.asarray(c.T_match_query).ravel())
                for state, group in ((1, self.committed), (0, self.pending)) for c in group if c.chain is None]
        return {"consistency_odometry": np.asarray(self.odometry, dtype=np.float64).reshape(-1, 4, 4),
                "consistency_travel": np.asarray(self.travel, dtype=np.float64),
                "consistency_closures": np.asarray(rows, dtype=np.float64).reshape(-1, 20)}

    @classmethod
    def from_arrays(cls, config: ConsistencyConfig, a: dict[str, np.ndarray],
                    make_key: Callable[[int, np.ndarray], object] = lambda key, T: key) -> "ConsistencyChecker":
        """Inverse of to_arrays; ``make_key(int key, T_match_query)`` rebuilds a closure's key."""
        c = cls(config, list(a["consistency_odometry"]), [float(t) for t in a["consistency_travel"]])
        for key, query, match, state, *T in a["consistency_closures"]:
            T = np.asarray(T).reshape(4, 4)
            closure = Closure(make_key(int(key), T), int(query), int(match), T)
            (c.committed if state else c.pending).append(closure)
        return c

    # -- the tests ------------------------------------------------------------------------------------
    @property
    def bound(self) -> float:
        return _chi2_bound(self.config.probability)

    def _sigmas2(self, travel: float, loops: int) -> np.ndarray:
        """(6,) variances [rx ry rz tx ty tz] of ``loops`` registrations plus ``travel`` m of odometry."""
        c = self.config
        rot = loops * np.radians(c.loop_rot_sigma_deg) ** 2 + (np.radians(c.drift_rot_deg_per_m) * travel) ** 2
        trans = loops * c.loop_trans_sigma**2 + (c.drift_trans_per_m * travel) ** 2
        return np.array([rot] * 3 + [trans] * 3)

    def unary_distance(self, c: Closure) -> float:
        """Squared Mahalanobis distance of the closure's correction to the odometry (0 for a closure to another
        chain: nothing relates the two frames but the closures themselves)."""
        if c.chain is not None:
            return 0.0
        e = tangent(np.linalg.inv(self.relative(c.match, c.query)) @ c.T_match_query)
        travel = abs(self.travel[c.query] - self.travel[c.match])
        return float(np.sum(e**2 / self._sigmas2(travel, 1)))

    def unary_reach(self, query: int, match: int) -> float:
        """The largest distance (m) a registration's translation may differ from the odometry's relative pose between
        keynode positions ``match`` and ``query`` of the session and still pass the unary test (rotation error 0):
        the tangent's translation part is at least as long as the translation error, so a larger one fails."""
        travel = abs(self.travel[query] - self.travel[match])
        return float(np.sqrt(self.bound * self._sigmas2(travel, 1)[3]))

    def pair_distance(self, a: Closure, b: Closure) -> float:
        """Squared Mahalanobis distance of the cycle a -> odometry -> b^-1 -> match chain from the identity (0 for
        closures of different groups: they share no cycle)."""
        if a.chain != b.chain:
            return 0.0
        key = (a, b)
        if key in self._pairs:
            return self._pairs[key]
        if a.chain is None:
            R_mb_ma = self.relative(b.match, a.match)
            match_travel = abs(self.travel[a.match] - self.travel[b.match])
        else:
            chain = self.chains[a.chain]
            R_mb_ma, match_travel = chain.relative(b.match, a.match), chain.distance(a.match, b.match)
        cycle = a.T_match_query @ self.relative(a.query, b.query) @ np.linalg.inv(b.T_match_query) @ R_mb_ma
        travel = abs(self.travel[a.query] - self.travel[b.query]) + match_travel
        d = float(np.sum(tangent(cycle) ** 2 / self._sigmas2(travel, 2)))  # cycle maps match_a into itself
        if len(self._pairs) >= PAIR_CACHE:
            self._pairs.clear()
        self._pairs[key] = self._pairs[(b, a)] = d
        return d

    def consistent(self, a: Closure, b: Closure) -> bool:
        return self.pair_distance(a, b) <= self.bound

    # -- the decision ---------------------------------------------------------------------------------
    def add(self, closure: Closure) -> tuple[str, list[Closure]]:
        """Offer a verified closure; returns (its status, the closures committed now, oldest first).

        Status: "inconsistent with odometry" (dropped), "inconsistent with committed closures" (dropped within
        a session; a rival kept pending between sessions), "re-decided" (between sessions: the closure's
        consistent set outweighed the committed one, which it replaces; the closures taken back are in
        ``retracted``), "committed" or "pending".
        """
        self.retracted = []
        if not self.config.enabled:
            self.committed.append(closure)
            return "committed", [closure]
        if self.unary_distance(closure) > self.bound:
            return "inconsistent with odometry", []
        committed = self.group(closure.chain)
        if not all(self.consistent(closure, c) for c in committed):
            if closure.chain is None:
                return "inconsistent with committed closures", []
            self._keep(closure)
            return self._redecide(closure, committed)
        self._keep(closure)
        candidates = [p for p in self.group(closure.chain, self.pending)
                      if all(self.consistent(p, c) for c in committed)]
        clique = self._max_clique(candidates)
        if closure in clique and self._support(committed + clique) >= self.config.min_support:
            self.committed += clique
            # within a session a pending closure that contradicts the commit is dropped; between sessions it stays
            # a rival of the frame
            self.pending = [p for p in self.pending if p not in clique
                            and (p.chain is not None or all(self.consistent(p, c) for c in clique))]
            return "committed", clique
        return "pending", []

    def _keep(self, closure: Closure) -> None:
        self.pending.append(closure)
        if len(self.pending) > self.config.max_pending:
            self.pending.pop(0)

    def _redecide(self, closure: Closure, committed: list[Closure]) -> tuple[str, list[Closure]]:
        """A closure that contradicts its group's committed set (between sessions): the largest consistent set
        holding it replaces the committed set when it has more support; else the closure waits as a rival."""
        group = committed + self.group(closure.chain, self.pending)
        near = [c for c in group if c is closure or self.consistent(closure, c)]
        if self._support(near) <= self._support(committed):  # no set holding it can outweigh the committed one
            return "inconsistent with committed closures", []
        best = self._max_clique(near)
        if closure not in best or self._support(best) <= self._support(committed):
            return "inconsistent with committed closures", []
        self.retracted = [c for c in committed if c not in best]
        new = [c for c in best if c not in committed]
        self.committed = [c for c in self.committed if c not in self.retracted] + new
        self.pending = [p for p in self.pending if p not in new] + self.retracted
        return "re-decided", new

    def _support(self, closures: list[Closure]) -> int:
        """How many closures a set counts as support: all of them, or (distinct_support) the smaller of its numbers
        of distinct query keynodes and distinct match keynodes."""
        if not self.config.distinct_support:
            return len(closures)
        return min(len({c.query for c in closures}), len({c.match for c in closures}))

    def _max_clique(self, nodes: list[Closure]) -> list[Closure]:
        """The largest pairwise-consistent subset of ``nodes`` (Bron-Kerbosch with pivoting), in order.

        Ties go to the clique with the newest closure (the one just added is last in ``nodes``).
        """
        n = len(nodes)
        adj = [set() for _ in range(n)]
        for i in range(n):
            for j in range(i + 1, n):
                if self.consistent(nodes[i], nodes[j]):
                    adj[i].add(j)
                    adj[j].add(i)
        best: list[int] = []

        def expand(r: list[int], p: set[int], x: set[int]) -> None:
            nonlocal best
            if not p and not x:
                if len(r) > len(best) or (len(r) == len(best) and max(r) > max(best)):
                    best = list(r)
                return
            if len(r) + len(p) < len(best):
                return
            pivot = max(p | x, key=lambda u: len(adj[u] & p))
            for v in sorted(p - adj[pivot]):
                expand(r + [v], p & adj[v], x & adj[v])
                p = p - {v}
                x = x | {v}

        if n:
            expand([], set(range(n)), set())
        return [nodes[i] for i in sorted(best)]
