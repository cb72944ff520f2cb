"""The public loop-closure API: feed keynodes, get verified closures (and GTSAM factors) back.

    closer = LoopCloser(Config())
    for each keynode of your SLAM system:
        closures = closer.add_keynode(k, T_world_sensor, points_sensor_frame, timestamp)
        graph.push_back(closer.factors(closures))      # your own GTSAM graph
        ... optimise ...
        closer.update_poses({k: optimised T_world_sensor for every keynode})
    closer.save("map.npz");  closer = LoopCloser.load("map.npz")

Frames: ``pose`` is T_world_sensor in the caller's frame (odometry or optimised). Detectors only use
positions relative to other keynodes in a local window (P-GAT normalises every subgraph), never an
absolute frame. A closure's ``T_match_query`` is the query keynode's pose in the match keynode's frame,
measured by registration of the two keynode clouds; the factor is BetweenFactorPose3(match, query).
A verified closure enters the returned list only once it is consistent with the odometry and the other
closures (pgat_slam.verification.consistency); a first, lone one waits for support, so ``add_keynode`` may return
closures whose query is an earlier keynode. Each decision records its ``consistency`` status and the
registration's difference from the odometry's relative pose (``odometry_difference_m`` / ``_deg``).
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from pgat_slam.config import Config
from pgat_slam.verification.consistency import Closure, ConsistencyChecker
from pgat_slam.place.descriptors import Encoder, ScanContextEncoder, make_encoder
from pgat_slam.place.detectors import KeynodeDatabase, LoopDetector, make_detector
from pgat_slam.graph import X, loop_factor
from pgat_slam.keynodes import voxel_downsample
from pgat_slam.metrics import pose_difference
from pgat_slam.io.poses import save_npz_atomic
from pgat_slam.types import LoopCandidate, LoopClosure, LoopDecision, Verification
from pgat_slam.feature_cache import FeatureCache, digest
from pgat_slam.verification.verify import PreparedCloud, information_from_icp, refine_on_scans, rejected, verify

if TYPE_CHECKING:
    import gtsam

MAP_FORMAT = "pgat-slam-map/1"
TRACK_LOOKBACK = 32  # the newest committed closures searched for one to carry an estimate over from


class LoopCloser:
    """Finds, verifies and hands over loop closures for a stream of keynodes."""

    def __init__(self, config: Config | None = None, encoder: Encoder | None = None, detector: LoopDetector | None = None,
                 features: FeatureCache | None = None):
        """``features``: the prepared clouds and registrations this closer shares with others fed the same keynode
        clouds (the back ends of one run, a session and its prior map); its own cache when None."""
        self.config = config or Config()
        self.encoder = encoder or make_encoder(self.config.descriptor)
        self.detector = detector or make_detector(self.config)
        self._contexts = ScanContextEncoder(self.config.descriptor)  # yaw guesses for every detector
        self.db = KeynodeDatabase()
        self.consistency = ConsistencyChecker(self.config.consistency)  # PCM over the verified closures
        self.decisions: list[LoopDecision] = []  # every verified candidate: scores, verification figures, decision
        self.timings: dict[str, float] = defaultdict(float)  # seconds per stage
        self._scans: dict[int, np.ndarray] = {}  # db index -> the keynode's own scan (N, 3), where its cloud is a submap
        self.features = features if features is not None else FeatureCache()
        self._digests: dict[tuple[str, int], bytes] = {}  # ("cloud" | "scan", db index) -> digest of its points

    # -- the stream -------------------------------------------------------------------------------------
    def add_keynode(
        self,
        keynode_id: int,
        pose: np.ndarray,
        points: np.ndarray,
        timestamp: float = 0.0,
        descriptor: np.ndarray | None = None,
        scan: np.ndarray | None = None,
    ) -> list[LoopClosure]:
        """Add a keynode (pose T_world_sensor, points (N, 3) in its sensor frame); returns accepted closures.

        ``scan``: the keynode's own scan (N, 3), where ``points`` is a submap composed around it with the
        odometry; a closure between submaps is then cross-checked against the bare scans (verification.
        cross_check), since a submap warped by bad short-range odometry registers to a wrong rotation.
        """
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"keynode {keynode_id}: pose must be a finite 4x4 matrix, got shape {pose.shape}")
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        points = points[np.all(np.isfinite(points), axis=1)]

        t0 = time.perf_counter()
        key = digest(points)  # what every back end derives from these points is made once (the feature cache)
        if descriptor is None:
            descriptor = self.features.derived("descriptor", key, f"{self.encoder.name} {self.config.descriptor.model_dump_json()}",
                                               lambda: np.asarray(self.encoder.encode(points), dtype=np.float32))
        elif len(descriptor) != self.encoder.dim:
            raise ValueError(f"keynode {keynode_id}: descriptor has {len(descriptor)} dims, the encoder gives {self.encoder.dim}")
        views = self.features.derived("scan context views", key, self.config.descriptor.model_dump_json(),
                                      lambda: self._contexts.query_views(points))  # (V, R, S), own view first
        self.consistency.add_keynode(np.linalg.inv(self.db.poses[-1]) @ pose if self.db.poses else np.eye(4))
        query = self.db.add(keynode_id, pose, timestamp, descriptor, views[0], self._downsampled("cloud", points, key))
        if len(views) > 1:
            self.db.views[query] = views
        if scan is not None:
            scan = np.asarray(scan, dtype=np.float64).reshape(-1, 3)
            scan = scan[np.all(np.isfinite(scan), axis=1)]
            self._scans[query] = self._downsampled("scan", scan)
        self.timings["descriptor"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        candidates = self.detector.detect(self.db, query)
        self.timings["detection"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        closures = self._verify(candidates)
        self.timings["verification"] += time.perf_counter() - t0
        return closures

    def set_cloud(self, keynode_id: int, points: np.ndarray) -> None:
        """Replace a keynode's cloud ((N, 3), its sensor frame), e.g. once the scans after it completed its submap."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        points = points[np.all(np.isfinite(points), axis=1)]
        index = self.db.index_of(keynode_id)
        self.db.clouds[index] = self._downsampled("cloud", points)
        self._digests.pop(("cloud", index), None)

    def _downsampled(self, what: str, points: np.ndarray, key: bytes | None = None) -> np.ndarray:
        """``points`` (N, 3) at the verification voxel size, float32, made once for every closer of the cache."""
        voxel = self.config.verification.voxel_size
        return self.features.derived(what, key or digest(points), repr(voxel),
                                     lambda: voxel_downsample(points, voxel).astype(np.float32))

    def _points(self, kind: str, index: int) -> np.ndarray:
        return self.db.clouds[index] if kind == "cloud" else self._scans[index]

    def _digest(self, kind: str, index: int) -> bytes:
        """The digest of keynode ``index``'s cloud or scan, the key of its features in the shared cache."""
        key = (kind, index)
        if key not in self._digests:
            self._digests[key] = digest(self._points(kind, index))
        return self._digests[key]

    def _ready(self, kind: str, index: int) -> PreparedCloud:
        """Keynode ``index``'s cloud or scan prepared for verification, computed once for every closer that shares
        this one's feature cache (least recently used dropped first)."""
        return self.features.prepared(self._points(kind, index), self.config.verification, self._digest(kind, index))

    def _verify(self, candidates: list[LoopCandidate]) -> list[LoopClosure]:
        closures: list[LoopClosure] = []
        verified: dict[int, int] = defaultdict(int)  # query keynode -> accepted closures (a detector may propose for several)
        for cand in candidates:
            if verified[cand.query_id] >= self.config.detector.max_closures_per_keynode:
                continue
            q, match = self.db.index_of(cand.query_id), self.db.index_of(cand.match_id)
            if match >= q:
                raise RuntimeError(f"detector {cand.detector} proposed keynode {cand.match_id}, not older than {cand.query_id}")
            if match >= self._eligible(q):  # every detector: never a recent keynode (travel, time, count)
                continue
            out_of_reach = self._out_of_reach(q, match)
            carried = None if out_of_reach else self._carried_over(q, match)
            tracked = None if carried is None else carried[0]
            if out_of_reach:
                v = rejected(out_of_reach)
            else:  # from the estimate a committed closure nearby carries over (one ICP), or a global search
                v = self.register(q, match, yaw_guess=cand.yaw_guess, estimate=None if carried is None else carried[1])
                if carried is not None and not v.accepted:
                    v = replace(v, reason=f"from the estimate of closure {tracked}: {v.reason}")
            self.decisions.append(
                LoopDecision(
                    query_id=cand.query_id,
                    match_id=cand.match_id,
                    detector=cand.detector,
                    score=float(cand.score),
                    extras={k: float(v) for k, v in cand.extras.items() if np.isscalar(v)},
                    yaw_init_deg=float(np.degrees(v.yaw_init)),
                    fitness=float(v.fitness),
                    inlier_rmse=float(v.inlier_rmse),
                    overlap=float(v.overlap),
                    accepted=bool(v.accepted),
                    reason=v.reason,
                    T_match_query=np.asarray(v.T_match_query, dtype=np.float64).round(6),  # as recorded in JSON
                    query_time=self.db.timestamps[q],
                    match_time=self.db.timestamps[match],
                    margin=float(v.margin),
                    tracked_from=tracked,
                )
            )
            if v.accepted:
                verified[cand.query_id] += 1
                closure = LoopClosure(cand.query_id, cand.match_id, v.T_match_query, self._information(q, match, v),
                                      cand.score, cand.detector, v)
                closures += self._check_pcm(q, match, closure)
        return closures

    def register(self, q: int, match: int, yaw_guess: float | None = None, estimate: np.ndarray | None = None,
                 other: "LoopCloser | None" = None) -> Verification:
        """The registration and acceptance of every closure, within a session or between two: keynode ``q``'s cloud
        against keynode ``match``'s (of this closer, or of ``other``: a prior map's keynodes).

        The keynode clouds are registered from no pose guess (``verify``: the detector's yaw, FPFH + RANSAC when
        needed), or from ``estimate``, the pose a committed closure nearby carries over (one ICP; where the keynodes'
        own scans are there and ``verification.scans_first``, the cheaper registration of the scans runs first from
        it). Where both keynodes have their own scans (their clouds are submaps) and ``verification.refine_on_scans``,
        an accepted registration is refined on the scans and must pass the same tests there: a submap warped by
        short-range odometry can register to a wrong rotation that agrees with the equally wrong odometry.
        """
        cfg, other = self.config.verification, other or self
        on_scans = cfg.refine_on_scans and q in self._scans and match in other._scans
        # the same two clouds, the same start and the same settings register the same way: once per feature cache
        key = (self._digest("cloud", q), other._digest("cloud", match),
               (self._digest("scan", q), other._digest("scan", match)) if on_scans else None,
               None if yaw_guess is None else float(yaw_guess),
               None if estimate is None else np.asarray(estimate, dtype=np.float64).tobytes(), cfg.model_dump_json())
        return self.features.registration(key, lambda: self._register(q, match, yaw_guess, estimate, other, on_scans))

    def _register(self, q: int, match: int, yaw_guess: float | None, estimate: np.ndarray | None,
                  other: "LoopCloser", on_scans: bool) -> Verification:
        cfg = self.config.verification
        if estimate is not None:
            if on_scans and cfg.scans_first:
                v = refine_on_scans(self._ready("scan", q), other._ready("scan", match), estimate, cfg)
                if not v.accepted:
                    return replace(v, reason=f"keynode scans: {v.reason}")
            v = verify(self._ready("cloud", q), other._ready("cloud", match), cfg, initial=estimate)
        else:
            v = verify(self._ready("cloud", q), other._ready("cloud", match), cfg, yaw_guess=yaw_guess)
        if v.accepted and on_scans:
            v = refine_on_scans(self._ready("scan", q), other._ready("scan", match), v.T_match_query, cfg, v.margin,
                                v.yaw_init)
            if not v.accepted:
                v = replace(v, reason=f"keynode scans: {v.reason}")
        return v

    def _closure_of(self, decision: int, T: np.ndarray) -> tuple[int, LoopClosure]:
        """The consistency key of a verified candidate, rebuilt from its decision record (after load)."""
        d = self.decisions[decision]
        v = Verification(True, "accepted", T, d.fitness, d.inlier_rmse, d.overlap, np.radians(d.yaw_init_deg))
        q, match = self.db.index_of(d.query_id), self.db.index_of(d.match_id)
        return decision, LoopClosure(d.query_id, d.match_id, T, self._information(q, match, v), d.score, d.detector, v)

    def _eligible(self, q: int) -> int:
        d = self.config.detector
        return self.db.eligible(q, d.exclude_recent_m, d.exclude_recent_s, d.exclude_recent_keynodes)

    def _check_pcm(self, q: int, match: int, closure: LoopClosure) -> list[LoopClosure]:
        """Offer a verified closure to the consistency check (pgat_slam.verification.consistency); returns the closures
        that enter the graph now (this one and pending ones it supports, or none). Updates the decisions."""
        T_odom = self.consistency.relative(match, q)  # the odometry's relative pose, for the record
        diff_m, diff_deg = pose_difference(T_odom, closure.T_match_query)
        status, committed = self.consistency.add(Closure((len(self.decisions) - 1, closure), q, match, closure.T_match_query))
        record = replace(self.decisions[-1], odometry_difference_m=diff_m, odometry_difference_deg=diff_deg,
                         consistency=status)
        if status != "committed":
            record = replace(record, accepted=False,
                             reason=status if status != "pending" else "pending: awaits a consistent second closure")
        self.decisions[-1] = record
        out = []
        for c in committed:
            index, lc = c.key
            update = {"accepted": True, "reason": "accepted", "consistency": "committed"}
            if index != len(self.decisions) - 1:  # a pending closure that this one supports
                update["committed_with"] = closure.query_id
            self.decisions[index] = replace(self.decisions[index], **update)
            self.detector.closed(lc.query_id, lc.match_id)
            out.append(lc)
        return out

    def _carried_over(self, q: int, match: int) -> tuple[int, np.ndarray] | None:
        """The query keynode id of a committed closure nearby and the estimate of T_match_query it carries over, or None.

        A committed closure (q', m', T') whose query lies at most ``verification.track_travel_m`` of travel before
        ``q`` and whose match lies within that distance of ``match`` in the graph gives
        ``inv(P_match) P_m' T' inv(P_q') P_q``: its registration chained with the short stretches of graph on both
        sides (P: graph poses). Its evidence is that closure's registration, which passed the acceptance tests and the
        consistency check (the first closure of a revisit after a global search; later ones may themselves be
        tracked), not the odometry's belief about ``q`` and ``match``. The newest such closure is used.

        Where ICP from that estimate fails, no global search follows: a pose it could find far from the estimate
        would contradict the committed closure over a short odometry cycle, which the consistency check rejects
        (``consistency.ConsistencyChecker.add``: every committed closure), and a pose near it is where ICP started.
        """
        limit = self.config.verification.track_travel_m
        if limit <= 0:
            return None
        poses, travel = self.db.poses, self.db.travel
        for c in reversed(self.consistency.group(None)[-TRACK_LOOKBACK:]):  # the session's own closures
            if not 0 <= travel[q] - travel[c.query] <= limit:
                continue
            T_match_source = np.linalg.inv(poses[match]) @ poses[c.match]
            if np.linalg.norm(T_match_source[:3, 3]) > limit:
                continue
            estimate = T_match_source @ c.T_match_query @ np.linalg.inv(poses[c.query]) @ poses[q]
            return self.db.ids[c.query], estimate
        return None

    def _out_of_reach(self, q: int, match: int) -> str | None:
        """Why no registration of this pair could pass the consistency check's unary test, from the odometry alone, or None.

        An accepted registration moves the query by at most ``max_translation``, so a closure between keynodes
        ``d`` metres apart in the odometry differs from it by at least ``d - max_translation``; when that is over the
        unary test's reach (``ConsistencyChecker.unary_reach``), registering them (FPFH + RANSAC included, the
        costliest part of verification) would end in the same rejection. Only ever rejects what that test would.
        """
        if not self.config.consistency.enabled:
            return None
        d = float(np.linalg.norm(self.consistency.relative(match, q)[:3, 3]))
        least = d - self.config.verification.max_translation
        reach = self.consistency.unary_reach(q, match)
        if least <= reach:
            return None
        travel = self.consistency.travel[q] - self.consistency.travel[match]
        return (f"inconsistent with odometry before registration: at least {least:.1f} m off over {travel:.0f} m "
                f"of travel (> {reach:.1f} m)")

    def _information(self, q: int, match: int, v: Verification) -> np.ndarray:
        """The closure's 6x6 information: the registration's (``graph.loop_information: icp``) or the fixed sigmas'."""
        g = self.config.graph
        if g.loop_information == "icp":
            return information_from_icp(self._ready("cloud", q), self._ready("cloud", match), v.T_match_query,
                                        self.config.verification)
        return np.diag([g.loop_rot_sigma**-2] * 3 + [g.loop_trans_sigma**-2] * 3)

    def update_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Take the caller's optimised keynode poses (id -> T_world_sensor)."""
        for keynode_id, pose in poses.items():
            self.db.poses[self.db.index_of(keynode_id)] = np.asarray(pose, dtype=np.float64).copy()

    def factors(self, closures: list[LoopClosure], key: Callable[[int], int] = X) -> list[gtsam.BetweenFactorPose3]:
        """Ready GTSAM factors with the configured robust noise model; ``key`` maps keynode ids to your keys."""
        return [loop_factor(self.config.graph, c, robust=True, key=key) for c in closures]

    # -- persistence ------------------------------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        """Save the keynode database, the configuration and the decisions to one .npz file (atomically)."""
        arrays = self.db.to_arrays()
        arrays.update(self.consistency.to_arrays(lambda key: key[0]))  # keys: (decision index, LoopClosure)
        arrays["format"] = np.array(MAP_FORMAT)
        arrays["config_json"] = np.array(self.config.model_dump_json())
        arrays["decisions_json"] = np.array(json.dumps([d.to_dict() for d in self.decisions]))
        arrays["encoder"] = np.array(self.encoder.name)
        save_npz_atomic(Path(path), **arrays)

    @classmethod
    def load(cls, path: Path | str, encoder: Encoder | None = None, detector: LoopDetector | None = None) -> "LoopCloser":
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"map file does not exist: {path}")
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        if str(arrays.get("format", "")) != MAP_FORMAT:
            raise ValueError(f"{path} is not a pgat-slam map ({MAP_FORMAT})")
        closer = cls(Config.model_validate_json(str(arrays["config_json"])), encoder, detector)
        if str(arrays["encoder"]) != closer.encoder.name:
            raise ValueError(f"{path} was built with encoder '{arrays['encoder']}', not '{closer.encoder.name}'")
        closer.db = KeynodeDatabase.from_arrays(arrays)
        closer.decisions = [LoopDecision.from_dict(d) for d in json.loads(str(arrays["decisions_json"]))]
        if "consistency_odometry" in arrays:
            closer.consistency = ConsistencyChecker.from_arrays(closer.config.consistency, arrays, closer._closure_of)
        else:  # a map saved before the consistency check: its chain from the saved poses, no closures
            for k, pose in enumerate(closer.db.poses):
                closer.consistency.add_keynode(np.linalg.inv(closer.db.poses[k - 1]) @ pose if k else np.eye(4))
        closer.detector.reset()
        return closer
