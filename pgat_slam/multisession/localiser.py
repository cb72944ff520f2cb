"""A new session relocalised in a prior map (``multisession.map_file``), and the joint graph of the two.

A new session against a map (``SessionLocaliser``):
- it starts in its own odometry frame ("not yet localised"); every keynode is compared with the whole
  prior map (no recent-travel exclusion: two sessions share no travel) by the base descriptor's
  shortlist (FAISS, then Scan Context's yaw search), re-scored by P-GAT's multi-session comparison
  (the session's query subgraph against the map subgraphs around the shortlist) when the P-GAT
  detector is selected; at most ``max_candidates`` are verified per keynode, so the cost per keynode is
  bounded by the shortlist, not the map;
- every closure between the sessions passes the verification intra-session closures pass
  (``LoopCloser.register``: the keynodes' own clouds, no pose guess, the keynodes' own scans where their clouds
  are submaps, the same acceptance tests) and the same consistency check (``pgat_slam.verification.consistency``, the
  session loop closer's checker, with the map as a fixed chain): two inter-session closures are consistent
  when they imply the same map-to-session transform within their covariances and the session's odometry
  between them; a closure enters the graph only with the support of a consistent set of ``consistency.min_support``
  (distinct keynodes);
- the first committed set is the session's frame in the map: its keynodes move into the map frame; every
  later inter-session closure is checked against the committed set, and when a consistent set that contradicts
  it outweighs it, the frame is re-decided (the contradicted closures leave the graph, the event is logged);
- everything goes into one graph (``JointGraph``) that holds both sessions, the map's poses fixed or loosely
  held (``prior``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import numpy as np

from pgat_slam.config import Config, MultisessionConfig
from pgat_slam.verification.consistency import Closure
from pgat_slam.place.descriptors import yaw_search_views
from pgat_slam.place.detectors import KeynodeDatabase
from pgat_slam.graph import GraphConfig, X, loop_noise, odometry_noise
from pgat_slam.lazy import LazyModule
from pgat_slam.loop_closer import LoopCloser
from pgat_slam.types import LoopCandidate, LoopClosure, LoopDecision

gtsam = LazyModule("gtsam")

from pgat_slam.multisession.map_file import PriorMap

AWAITING = "verified, awaiting an agreeing inter-session closure"
MAP_CHAIN = "map"  # the prior map's chain in the session's consistency check


class MapDetector:
    """Inter-session candidates for a session keynode; only map keynodes are proposed.

    Descriptor path: the base-descriptor shortlist (``multisession.rerank_k``) of the query over the whole map
    (FAISS), re-ranked by Scan Context's yaw search over the query's views (neighbours beyond
    ``detector.max_descriptor_distance`` dropped).

    P-GAT path (with a model): the live detector's scheme, with the prior map as the database (with
    ``detector.pgat.candidates: union``, the default, the descriptor path's candidates first, as live). The query
    subgraph is the session's keynodes within ``detector.pgat.window_m`` of travel before the query; the
    shortlist is every query-window node's ``top_k`` nearest map keynodes (base descriptor), best ``top_k``
    overall; the map subgraphs are the travel windows centred on them; one batched pass scores the query
    subgraph against each. Every (session node, map node) probability is averaged over all the query
    windows that contained the session node (the paper's average scheme, causal), and each query-window
    node's best map node becomes a candidate when its average reaches ``detector.pgat.min_probability``
    and it was not proposed before; the best ``max_candidates``, highest first. A candidate's session
    keynode may therefore be an earlier one than the query. Cost per keynode: window x shortlist.
    """

    def __init__(self, prior: PriorMap, config: Config, model=None):
        import faiss

        self.prior, self.config, self.model = prior, config, model
        self.ms = config.multisession
        self._index = faiss.IndexFlatIP(len(prior.db.descriptors[0]))
        self._index.add(np.stack(prior.db.descriptors).astype(np.float32))
        self._travel = np.asarray(prior.db.travel)
        self._hits: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # session pos -> (sims (k,), map pos (k,))
        self._sums: dict[tuple[int, int], list[float]] = {}  # (session pos, map pos) -> [sum, count]
        self._proposed: set[tuple[int, int]] = set()

    @property
    def name(self) -> str:
        return "pgat" if self.model is not None else "descriptor"

    def detect(self, session: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        if self.model is None:
            return self._detect_descriptor(session, query)
        if self.config.detector.pgat.candidates != "union":
            return self._detect_pgat(session, query)
        # as the live detector (detector.pgat.candidates: union): the base descriptor's candidates first, each
        # with P-GAT's probability where it has one, then P-GAT's own; a pair is proposed once
        base = self._detect_descriptor(session, query)
        keys = [(query, self.prior.db.index_of(c.match_id)) for c in base]
        self._proposed.update(keys)  # P-GAT does not propose these pairs again
        own = self._detect_pgat(session, query)
        from pgat_slam.place.pgat_detector import union_candidates

        return union_candidates(base, keys, self._sums, self.name) + own

    def _nearest(self, session: KeynodeDatabase, pos: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``top_k`` nearest map keynodes of session keynode ``pos``: similarities (k,), map positions (k,);
        kept while ``pos`` is in the query window."""
        if pos not in self._hits:
            k = min(self.ms.top_k, len(self.prior.db))
            sims, idx = self._index.search(session.descriptors[pos][None, :].astype(np.float32), k)
            keep = idx[0] >= 0
            self._hits[pos] = (sims[0][keep], idx[0][keep])
        return self._hits[pos]

    def _detect_descriptor(self, session: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        ranked = []
        views = session.query_views(query)
        # the longer list is for the offset views: without them re-ranking adds only the base's look-alikes
        k = min(self.ms.rerank_k if len(views) > 1 else self.ms.top_k, len(self.prior.db))
        sims, idx = self._index.search(session.descriptors[query][None, :].astype(np.float32), k)
        for sim, j in zip(sims[0], idx[0]):
            if j < 0:
                continue
            dist, yaw = yaw_search_views(views, self.prior.db.contexts[j])
            if dist <= self.config.detector.max_descriptor_distance:
                ranked.append((float(dist), int(j), float(sim), float(yaw)))
        ranked.sort()
        return [LoopCandidate(session.ids[query], self.prior.db.ids[j], 1.0 - dist, self.name, yaw,
                              {"descriptor_similarity": sim, "scan_context_distance": dist, "inter_session": 1.0})
                for dist, j, sim, yaw in ranked[: self.ms.max_candidates]]

    def _detect_pgat(self, session: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        w = self.config.detector.pgat.window_m
        travel = np.asarray(session.travel[: query + 1])
        window = np.arange(int(np.searchsorted(travel, travel[query] - w, side="left")), query + 1)
        alive = set(window.tolist())
        self._sums = {key: v for key, v in self._sums.items() if key[0] in alive}
        self._hits = {i: h for i, h in self._hits.items() if i in alive}
        best: dict[int, float] = {}
        for i in window.tolist():
            for sim, j in zip(*self._nearest(session, i)):
                best[int(j)] = max(best.get(int(j), -np.inf), float(sim))
        centres = sorted(best, key=lambda j: (-best[j], j))[: self.ms.top_k]
        windows = sorted({self._map_window(c) for c in centres})
        for (lo, hi), p in zip(windows, self._pgat_scores(session, window, windows)):
            for a, i in enumerate(window.tolist()):
                for b, j in enumerate(range(lo, hi)):
                    acc = self._sums.setdefault((i, j), [0.0, 0])
                    acc[0] += float(p[a, b])
                    acc[1] += 1
        from pgat_slam.place.pgat_detector import best_by_average

        out = []
        for mean, i, j in best_by_average(self._sums, self._proposed, self.config.detector.pgat.min_probability,
                                          self.ms.max_candidates):
            self._proposed.add((i, j))
            dist, yaw = yaw_search_views(session.query_views(i), self.prior.db.contexts[j])
            out.append(LoopCandidate(session.ids[i], self.prior.db.ids[j], mean, self.name, yaw,
                                     {"pgat_probability": mean, "pgat_count": float(self._sums[(i, j)][1]),
                                      "scan_context_distance": dist, "inter_session": 1.0}))
        return out

    def _map_window(self, centre: int) -> tuple[int, int]:
        """Map positions [lo, hi) within ``window_m / 2`` of travel of ``centre`` (sessions of a merged map are
        ``SESSION_TRAVEL_GAP_M`` apart in travel, so no window spans two)."""
        half = self.config.detector.pgat.window_m / 2
        lo = int(np.searchsorted(self._travel, self._travel[centre] - half, side="left"))
        hi = int(np.searchsorted(self._travel, self._travel[centre] + half, side="right"))
        return lo, max(hi, centre + 1)

    def _pgat_scores(self, session: KeynodeDatabase, window: np.ndarray,
                     windows: list[tuple[int, int]]) -> list[np.ndarray]:
        """P-GAT probabilities of the session's query window against each map window, one batched pass:
        a list of (len(window), hi - lo) arrays."""
        import torch

        from pgat_slam.place.pgat_detector import stack_subgraphs

        with torch.no_grad():
            dev = next(self.model.parameters()).device
            pa, da, ma = stack_subgraphs(session, [window] * len(windows), dev)
            pb, dbd, mb = stack_subgraphs(self.prior.db, [np.arange(lo, hi) for lo, hi in windows], dev)
            prob = self.model(pa, da, ma, pb, dbd, mb)["prob"].cpu().numpy()  # (B, N, M)
        return [prob[b, : len(window), : hi - lo] for b, (lo, hi) in enumerate(windows)]


# -- the joint graph ----------------------------------------------------------------------------------------
def M(i: int) -> int:
    """The GTSAM key of prior-map keynode ``i``."""
    return gtsam.symbol("m", i)


@dataclass
class InterClosure:
    """A verified closure from session keynode ``query_id`` to map keynode ``match_id``."""

    closure: LoopClosure
    T_map_session: np.ndarray  # (4, 4) the frame change it implies, from the session pose when it was found


class JointGraph:
    """One pose graph over both sessions, solved in batch (Levenberg-Marquardt) after each change.

    Before localisation the session is anchored at its first keynode (its own frame) and is not
    connected to the map; once localised that anchor is dropped and the inter-session closures hold it
    in the map frame. Interface of ``pgat_slam.graph.PoseGraph`` for the session's keynodes.
    """

    def __init__(self, graph_cfg: GraphConfig, ms: MultisessionConfig, prior: PriorMap):
        self.config, self.ms, self.prior = graph_cfg, ms, prior
        self._ids: list[int] = []
        self._odom_pose: dict[int, np.ndarray] = {}
        self._odometry: list[tuple[int, int, np.ndarray, float]] = []
        self._loops: list[LoopClosure] = []
        self.inter: list[LoopClosure] = []
        self.rejected_by_gnc: list[LoopClosure] = []
        self.inter_rejected_by_gnc: list[LoopClosure] = []
        self.localised = False
        self._estimate: dict[int, np.ndarray] = {}  # session id -> pose (session frame until localised)
        self._map_estimate = {int(i): p.copy() for i, p in zip(prior.db.ids, prior.db.poses)}

    # PoseGraph's interface -------------------------------------------------------------------------------
    def add_keynode(self, keynode_id: int, pose: np.ndarray) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        if self._ids:
            prev = self._ids[-1]
            T = np.linalg.inv(self._odom_pose[prev]) @ pose
            self._odometry.append((prev, keynode_id, T, float(np.linalg.norm(T[:3, 3]))))
            self._estimate[keynode_id] = self._estimate[prev] @ T
        else:
            self._estimate[keynode_id] = pose.copy()
        self._odom_pose[keynode_id] = pose.copy()
        self._ids.append(keynode_id)

    def add_loop_closures(self, closures: list[LoopClosure]) -> None:
        if closures:
            self._loops += closures
            self._solve()

    def add_inter_closures(self, closures: list[LoopClosure], T_map_session: np.ndarray | None = None,
                           retracted: list[LoopClosure] = ()) -> None:
        """Add inter-session closures, take ``retracted`` ones out; ``T_map_session`` moves the session (as it is
        now) into the map frame: on localisation, and when the frame is re-decided."""
        if T_map_session is not None:
            self._estimate = {k: T_map_session @ p for k, p in self._estimate.items()}
            self.localised = True
        gone = {id(c) for c in retracted}
        self.inter = [c for c in self.inter if id(c) not in gone] + list(closures)
        self._solve()

    def odometry_step(self, keynode_id: int) -> np.ndarray:
        """(4, 4) the odometry's T_prev_this of a session keynode (the identity for the first)."""
        k = self._ids.index(keynode_id)
        return np.eye(4) if k == 0 else np.linalg.inv(self._odom_pose[self._ids[k - 1]]) @ self._odom_pose[keynode_id]

    @property
    def keynode_ids(self) -> list[int]:
        return list(self._ids)

    @property
    def loop_closures(self) -> list[LoopClosure]:
        return [c for c in self._loops if c not in self.rejected_by_gnc]

    @property
    def inter_closures(self) -> list[LoopClosure]:
        return [c for c in self.inter if c not in self.inter_rejected_by_gnc]

    def pose(self, keynode_id: int) -> np.ndarray:
        return self._estimate[keynode_id]

    def poses(self) -> dict[int, np.ndarray]:
        return {i: self._estimate[i] for i in self._ids}

    def map_poses(self) -> dict[int, np.ndarray]:
        return dict(self._map_estimate)

    # building and solving ------------------------------------------------------------------------------
    def _factors(self, loops: list[LoopClosure], inter: list[LoopClosure], robust: bool):
        """The whole problem: (graph, values, number of known-inlier factors listed first)."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pose3 = lambda T: gtsam.Pose3(np.asarray(T, dtype=np.float64))  # noqa: E731
        connected = self.localised
        if connected:
            ids, poses = self.prior.db.ids, self.prior.poses
            if self.ms.prior == "graph":
                # The map as a pose graph of its own: consecutive keynodes tied by their relative pose (the
                # odometry's noise model over the distance between them), its kept closures, and only its
                # first keynode anchored; both sessions are then solved as one (a merged map).
                graph.add(gtsam.PriorFactorPose3(M(ids[0]), pose3(poses[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
                for a, b, Pa, Pb in zip(ids[:-1], ids[1:], poses[:-1], poses[1:]):
                    T = np.linalg.inv(Pa) @ Pb
                    graph.add(gtsam.BetweenFactorPose3(M(a), M(b), pose3(T),
                                                       odometry_noise(self.config, float(np.linalg.norm(T[:3, 3])))))
                loop = gtsam.noiseModel.Diagonal.Sigmas(
                    np.array([self.config.loop_rot_sigma] * 3 + [self.config.loop_trans_sigma] * 3))
                for (q, m), T in zip(self.prior.closures, self.prior.closure_poses):
                    graph.add(gtsam.BetweenFactorPose3(M(int(m)), M(int(q)), pose3(T), loop))
            else:
                sig = (np.array([1e-6] * 6) if self.ms.prior == "fixed"
                       else np.array([self.ms.loose_rot_sigma] * 3 + [self.ms.loose_trans_sigma] * 3))
                noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
                for i, p0 in zip(ids, poses):
                    graph.add(gtsam.PriorFactorPose3(M(i), pose3(p0), noise))
            for i in ids:
                values.insert(M(i), pose3(self._map_estimate[int(i)]))
        else:
            first = self._ids[0]
            graph.add(gtsam.PriorFactorPose3(X(first), pose3(self._estimate[first]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        for k in self._ids:
            values.insert(X(k), pose3(self._estimate[k]))
        for a, b, T, d in self._odometry:
            graph.add(gtsam.BetweenFactorPose3(X(a), X(b), pose3(T), odometry_noise(self.config, d)))
        n_fixed = graph.size()
        for c in loops:
            graph.add(gtsam.BetweenFactorPose3(X(c.match_id), X(c.query_id), pose3(c.T_match_query),
                                               loop_noise(self.config, c, robust)))
        for c in inter if connected else []:
            graph.add(gtsam.BetweenFactorPose3(M(c.match_id), X(c.query_id), pose3(c.T_match_query),
                                               loop_noise(self.config, c, robust)))
        return graph, values, n_fixed

    def _read(self, result) -> None:
        for k in self._ids:
            self._estimate[k] = result.atPose3(X(k)).matrix()
        if self.localised:
            for i in self._map_estimate:
                self._map_estimate[i] = result.atPose3(M(i)).matrix()

    def _solve(self) -> None:
        graph, values, _ = self._factors(self.loop_closures, self.inter_closures, robust=True)
        self._read(gtsam.LevenbergMarquardtOptimizer(graph, values).optimize())

    def finalize(self) -> list[LoopClosure]:
        """GNC over every intra- and inter-session closure (odometry and priors known inliers), then a robust
        re-solve with the survivors; returns the intra-session closures it rejected (inter ones are kept in
        ``inter_rejected_by_gnc``)."""
        loops, inter = list(self._loops), list(self.inter) if self.localised else []
        if not self.config.gnc or not (loops or inter):
            return []
        graph, values, n_fixed = self._factors(loops, inter, robust=False)
        params = gtsam.GncLMParams()
        params.setLossType(gtsam.GncLossType.TLS if self.config.gnc_loss == "tls" else gtsam.GncLossType.GM)
        params.setKnownInliers(list(range(n_fixed)))
        optimizer = gtsam.GncLMOptimizer(graph, values, params)
        optimizer.setInlierCostThresholdsAtProbability(self.config.gnc_inlier_probability)
        optimizer.optimize()
        weights = np.asarray(optimizer.getWeights())[n_fixed:]
        self.rejected_by_gnc = [c for c, w in zip(loops, weights[: len(loops)]) if w < 0.5]
        self.inter_rejected_by_gnc = [c for c, w in zip(inter, weights[len(loops):]) if w < 0.5]
        self._solve()
        return list(self.rejected_by_gnc)


# -- the relocalisation logic ---------------------------------------------------------------------------------
@dataclass
class SessionLocaliser:
    """Inter-session detection, verification and consistency, and the session's frame in the map.

    ``step(closer, query)`` after the session keynode at position ``query`` was added to the session's loop
    closer ``closer``; returns the inter-session closures to add to the joint graph now, those to take out of it,
    and the frame change to apply to the session (else None). Each candidate is verified as an intra-session
    one is (``LoopCloser.register`` with the map's keynodes as the match side) and offered to the session's own
    consistency check (``closer.consistency``, the map a fixed chain ``MAP_CHAIN``). The first committed set
    localises the session; a later committed closure joins it; a re-decision replaces the contradicted closures
    and moves the session to the frame of the set that outweighed them (``events``).
    """

    prior: PriorMap
    config: Config
    graph: JointGraph
    detector: MapDetector
    decisions: list[LoopDecision] = field(default_factory=list)  # every verified inter-session candidate
    localised_at: int | None = None  # session keynode id at which the session was first localised
    events: list[dict] = field(default_factory=list)  # localisation and re-decisions of the frame
    _map: LoopCloser | None = None  # the map's keynodes as the match side of verification

    def _ready(self, closer: LoopCloser) -> None:
        if MAP_CHAIN not in closer.consistency.chains:
            closer.consistency.add_chain(MAP_CHAIN, self.prior.poses)
        if self._map is None:
            self._map = LoopCloser(self.config, encoder=closer.encoder, detector=closer.detector, features=closer.features)
            self._map.db = self.prior.db
            self._map._scans = {k: x for k, x in enumerate(self.prior.scans) if x is not None}

    def step(self, closer: LoopCloser, query: int) -> tuple[list[LoopClosure], list[LoopClosure], np.ndarray | None]:
        self._ready(closer)
        session, pcm = closer.db, closer.consistency
        out: list[LoopClosure] = []
        retracted: list[LoopClosure] = []
        T_frame = None
        for cand in self.detector.detect(session, query):
            q, j = session.index_of(cand.query_id), self.prior.db.index_of(cand.match_id)
            v = closer.register(q, j, yaw_guess=cand.yaw_guess, other=self._map)
            self.decisions.append(LoopDecision(
                query_id=cand.query_id, match_id=cand.match_id, detector=cand.detector, score=float(cand.score),
                extras={**{k: float(x) for k, x in cand.extras.items()}, "icp_accepted": float(v.accepted),
                        "query_travel_m": float(session.travel[q]),
                        "step_keynode": float(session.ids[query]), "step_travel_m": float(session.travel[query])},
                yaw_init_deg=float(np.degrees(v.yaw_init)), fitness=float(v.fitness),
                inlier_rmse=float(v.inlier_rmse), overlap=float(v.overlap), accepted=False, reason=v.reason,
                T_match_query=np.asarray(v.T_match_query).round(6), query_time=session.timestamps[q],
                match_time=self.prior.db.timestamps[j], margin=float(v.margin)))
            if not v.accepted:
                continue
            n = len(self.decisions) - 1
            info = np.diag([self.config.graph.loop_rot_sigma**-2] * 3 + [self.config.graph.loop_trans_sigma**-2] * 3)
            closure = LoopClosure(cand.query_id, cand.match_id, v.T_match_query, info, cand.score, cand.detector, v)
            status, committed = pcm.add(Closure((n, closure), q, j, v.T_match_query, chain=MAP_CHAIN))
            self._set(n, False, AWAITING if status == "pending" else f"rejected: {status} (inter-session)")
            for c in pcm.retracted:
                self._set(c.key[0], False, f"retracted: contradicted by the set closure {n} joined (frame re-decided)")
                retracted.append(c.key[1])
            for c in committed:
                self._set(c.key[0], True, "accepted")
                out.append(c.key[1])
            if committed and (status == "re-decided" or not self.graph.localised):
                # the frame of the newest closure of the set, from the session's pose now (the graph refines it)
                c = committed[-1]
                T_frame = self.prior.poses[c.match] @ c.T_match_query @ np.linalg.inv(self.graph.pose(c.key[1].query_id))
                event = "localised" if self.localised_at is None else "re-decided"
                if self.localised_at is None:
                    self.localised_at = session.ids[query]
                self.events.append({"event": event, "at_keynode": int(session.ids[query]),
                                    "travel_m": float(session.travel[query]), "decisions": [d.key[0] for d in committed],
                                    "retracted": [d.key[0] for d in pcm.retracted],
                                    "frame_change_m": float(np.linalg.norm(T_frame[:3, 3]))})
            if committed:
                break  # one committed inter-session step per keynode, like max_closures_per_keynode
        return out, retracted, T_frame

    def _set(self, n: int, accepted: bool, reason: str) -> None:
        self.decisions[n] = replace(self.decisions[n], accepted=accepted, reason=reason)

    def finish(self, closer: LoopCloser) -> None:
        """Closures still waiting when the session ends were never confirmed: recorded as rejected."""
        for c in closer.consistency.group(MAP_CHAIN, closer.consistency.pending):
            if self.decisions[c.key[0]].reason == AWAITING:
                self._set(c.key[0], False, "rejected: no consistent set of inter-session closures (session not localised)"
                          if not self.graph.localised else "rejected: never consistent with enough closures")


def replay_localisation(records: list[dict], odometry: np.ndarray, prior: PriorMap, config: Config) -> dict:
    """The first localisation the consistency check makes under ``config.consistency`` on a run's recorded
    inter-session candidates (``inter_session_candidates.json`` of one back end, in order), so other settings
    (``min_support``, the noise model) can be judged on the same verified closures without re-running the session.

    ``odometry`` (S, 4, 4): the session's odometry poses per scan (its ``odometry`` trajectory file); the
    records give each closure's query scan, keynode travel, ICP verdict and the keynode of the step it was
    found at. Exact up to localisation when the session's intra-session closures did not crowd the checker's
    pending list (verification does not depend on the rule); returns ``{"at_keynode", "travel_m", "closures"}``
    (the records that localised it), or None values and [].
    """
    from pgat_slam.verification.consistency import ConsistencyChecker

    pcm = ConsistencyChecker(config.consistency)
    pcm.add_chain(MAP_CHAIN, prior.poses)
    chain: dict[int, int] = {}  # session keynode id -> position in the replayed chain
    for r in sorted(records, key=lambda r: r["query_id"]):
        if r["query_id"] not in chain:
            chain[r["query_id"]] = len(chain)
            pcm.odometry.append(np.asarray(odometry[r["query_scan"]], dtype=np.float64))
            pcm.travel.append(float(r["query_travel_m"]))
    for n, r in enumerate(records):
        if not r.get("icp_accepted"):
            continue
        closure = Closure(n, chain[r["query_id"]], prior.db.index_of(r["match_id"]), np.asarray(r["T_match_query"]),
                          chain=MAP_CHAIN)
        _, committed = pcm.add(closure)
        if committed:
            return {"at_keynode": int(r["step_keynode"]), "travel_m": float(r["step_travel_m"]),
                    "closures": [records[c.key] for c in committed]}
    return {"at_keynode": None, "travel_m": None, "closures": []}
