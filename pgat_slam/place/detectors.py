"""Loop detectors: the seam where place recognition plugs in.

A detector sees the keynode database (everything added so far, nothing newer) and, for the newest
keynode, returns scored candidates. It never sees global ground truth, and it must not propose
keynodes from the robot's own recent path (``exclude_recent_m`` of travel).

Built in: ``DescriptorDetector`` (nearest neighbours of the global descriptor through FAISS, re-ranked
by Scan Context's shift-searched distance, which also gives the yaw for verification). The P-GAT
detector lives in ``pgat_slam.place.pgat_detector`` and implements the same interface.

Detectors are plug-ins, made by name: :func:`register_detector` adds one (a factory ``Config ->
LoopDetector``, its colour in the Rerun views, and what keeps it from running with a configuration);
the configuration (``detector.name``), the CLI's ``--detector`` and ``--compare``, the demo, the Rerun
views and the benchmarks all read :func:`available_detectors`. ``"none"`` (odometry only) is the
baseline every run has; it needs no descriptor.
"""

from __future__ import annotations

import bisect
import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from pgat_slam.place.descriptors import yaw_search_many
from pgat_slam.types import LoopCandidate

if TYPE_CHECKING:
    import faiss

    from pgat_slam.config import Config


@dataclass
class KeynodeDatabase:
    """Everything the loop closer keeps per keynode, in insertion (time) order."""

    ids: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)  # (4, 4) caller-frame poses, updated after optimisation
    travel: list[float] = field(default_factory=list)  # m, path length from the first keynode (odometry)
    timestamps: list[float] = field(default_factory=list)
    descriptors: list[np.ndarray] = field(default_factory=list)  # (E,) float32, L2-normalised
    contexts: list[np.ndarray] = field(default_factory=list)  # (rings, sectors) Scan Context matrices
    # index -> (V, rings, sectors) views of a keynode as a query (its context first, then sideways offsets:
    # ScanContextEncoder.query_views); a keynode without them is queried by its context alone
    views: dict[int, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    clouds: list[np.ndarray] = field(default_factory=list)  # (N, 3) float32, keynode frame
    _index: dict[int, int] = field(default_factory=dict, repr=False)  # keynode id -> position
    _stamp_max: list[float] = field(default_factory=list, repr=False, compare=False)  # running max of timestamps (non-decreasing: eligible binary-searches it)

    def __len__(self) -> int:
        return len(self.ids)

    def index_of(self, keynode_id: int) -> int:
        return self._index[keynode_id]

    def query_views(self, index: int) -> np.ndarray:
        """(V, rings, sectors) Scan Contexts of keynode ``index`` as a query (see ``views``)."""
        views = self.views.get(index)
        return views if views is not None else self.contexts[index][None]

    def add(self, keynode_id, pose, timestamp, descriptor, context, cloud) -> int:
        if keynode_id in self._index:
            raise ValueError(f"keynode id {keynode_id} was already added")
        step = 0.0 if not self.poses else float(np.linalg.norm(pose[:3, 3] - self.poses[-1][:3, 3]))
        self.travel.append((self.travel[-1] if self.travel else 0.0) + step)
        self._index[keynode_id] = len(self.ids)
        self.ids.append(int(keynode_id))
        self.poses.append(np.asarray(pose, dtype=np.float64).copy())
        self.timestamps.append(float(timestamp))
        self._stamp_max.append(max(self._stamp_max[-1], float(timestamp)) if self._stamp_max else float(timestamp))
        self.descriptors.append(np.asarray(descriptor, dtype=np.float32))
        self.contexts.append(np.asarray(context, dtype=np.float32))
        self.clouds.append(np.asarray(cloud, dtype=np.float32))
        return len(self.ids) - 1

    def eligible(self, query: int, exclude_recent_m: float, exclude_recent_s: float = 0.0,
                 exclude_recent_keynodes: int = 0) -> int:
        """Number of keynodes (a prefix) older than ``query`` by more than ``exclude_recent_m`` of travel,
        more than ``exclude_recent_s`` seconds and at least ``exclude_recent_keynodes`` keynodes.

        Travel alone is not enough: jittery odometry overstates it, so near neighbours would pass;
        time and keynode count do not depend on the odometry.
        """
        # binary searches on the lists themselves: a query costs O(log n), not a copy of the map's lists
        by_travel = bisect.bisect_right(self.travel, self.travel[query] - exclude_recent_m, 0, query + 1)
        by_time = bisect.bisect_right(self._stamp_max, self.timestamps[query] - exclude_recent_s, 0, query + 1)
        by_count = max(0, query + 1 - max(exclude_recent_keynodes, 1))
        return int(min(by_travel, by_time, by_count, query))

    # -- persistence ------------------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        sizes = np.array([len(c) for c in self.clouds], dtype=np.int64)
        return {
            "ids": np.asarray(self.ids, dtype=np.int64),
            "poses": np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4),
            "travel": np.asarray(self.travel, dtype=np.float64),
            "timestamps": np.asarray(self.timestamps, dtype=np.float64),
            "descriptors": np.asarray(self.descriptors, dtype=np.float32),
            "contexts": np.asarray(self.contexts, dtype=np.float32),
            "cloud_sizes": sizes,
            "clouds": np.concatenate(self.clouds).astype(np.float32) if self.clouds else np.zeros((0, 3), np.float32),
        }

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> "KeynodeDatabase":
        db = cls()
        offsets = np.concatenate([[0], np.cumsum(a["cloud_sizes"])])
        db._index = {int(i): k for k, i in enumerate(a["ids"])}
        db.ids = [int(i) for i in a["ids"]]
        db.poses = list(a["poses"])
        db.travel = [float(t) for t in a["travel"]]
        db.timestamps = [float(t) for t in a["timestamps"]]
        db._stamp_max = np.maximum.accumulate(np.asarray(db.timestamps, dtype=np.float64)).tolist()
        db.descriptors = list(a["descriptors"])
        db.contexts = list(a["contexts"])
        db.clouds = [a["clouds"][offsets[k] : offsets[k + 1]] for k in range(len(db.ids))]
        return db


class LoopDetector(ABC):
    """Proposes loop candidates for the newest keynode of the database."""

    name: str = "base"

    @abstractmethod
    def detect(self, db: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        """Candidates for keynode ``db.ids[query]``, best first; only keynodes before ``query`` may appear."""

    def reset(self) -> None:
        """Forget cached state (called after a database is loaded)."""

    def closed(self, query_id: int, match_id: int) -> None:
        """Told by the loop closer when a closure of this detector entered the graph (verified and consistent;
        default: ignored)."""


class NoDetector(LoopDetector):
    """Odometry only."""

    name = "none"

    def detect(self, db: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        return []


class DescriptorIndex:
    """FAISS inner-product index over the keynodes outside the recent band, grown as they leave it."""

    def __init__(self, exclude_recent_m: float, exclude_recent_s: float = 0.0, exclude_recent_keynodes: int = 0):
        self.exclude_recent_m = exclude_recent_m
        self.exclude_recent_s = exclude_recent_s
        self.exclude_recent_keynodes = exclude_recent_keynodes
        self._index: faiss.IndexFlatIP | None = None
        import faiss  # noqa: F401  (loaded with the detector, before the scan loop, not at the first keynode)

    def sync(self, db: KeynodeDatabase, query: int, eligible: int | None = None) -> int:
        """Index every keynode outside the recent band of ``query`` (KeynodeDatabase.eligible); returns how many.

        ``eligible``: that count when the caller already has it (``db.eligible`` converts the travel list).
        """
        n = (db.eligible(query, self.exclude_recent_m, self.exclude_recent_s, self.exclude_recent_keynodes)
             if eligible is None else eligible)
        if self._index is None:
            import faiss

            self._index = faiss.IndexFlatIP(len(db.descriptors[query]))
        if self._index.ntotal > n:  # the database was rewound: rebuild
            self._index.reset()
        if self._index.ntotal < n:
            self._index.add(np.stack(db.descriptors[self._index.ntotal : n]).astype(np.float32))
        return n

    def search(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, E) -> similarities (Q, k), database positions (Q, k) (-1 where fewer exist)."""
        return self._index.search(np.ascontiguousarray(descriptors, dtype=np.float32), k)


class DescriptorDetector(LoopDetector):
    """Global-descriptor retrieval (FAISS inner product) re-ranked by Scan Context distance."""

    name = "descriptor"

    def __init__(self, exclude_recent_m: float, top_k: int, max_candidates: int, max_distance: float,
                 exclude_recent_s: float = 0.0, exclude_recent_keynodes: int = 0):
        self.exclude_recent_m = exclude_recent_m
        self.exclude_recent_s = exclude_recent_s
        self.exclude_recent_keynodes = exclude_recent_keynodes
        self.top_k = top_k
        self.max_candidates = max_candidates
        self.max_distance = max_distance
        self.reset()

    @classmethod
    def from_config(cls, config: Config) -> "DescriptorDetector":
        d = config.detector
        return cls(d.exclude_recent_m, d.top_k, d.max_candidates, d.max_descriptor_distance, d.exclude_recent_s,
                   d.exclude_recent_keynodes)

    def reset(self) -> None:
        self._index = DescriptorIndex(self.exclude_recent_m, self.exclude_recent_s, self.exclude_recent_keynodes)

    def detect(self, db: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        n = self._index.sync(db, query)
        if n == 0:
            return []
        sims, idx = self._index.search(db.descriptors[query][None, :], min(self.top_k, n))
        found = [(float(sim), int(j)) for sim, j in zip(sims[0], idx[0]) if j >= 0]
        searched = yaw_search_many(db.query_views(query), [db.contexts[j] for _, j in found])  # one call
        ranked = [(dist, j, sim, yaw) for (sim, j), (dist, yaw) in zip(found, searched) if dist <= self.max_distance]
        ranked.sort()
        return [
            LoopCandidate(
                query_id=db.ids[query],
                match_id=db.ids[j],
                score=1.0 - dist,
                detector=self.name,
                yaw_guess=yaw,
                extras={"descriptor_similarity": sim, "scan_context_distance": dist},
            )
            for dist, j, sim, yaw in ranked[: self.max_candidates]
        ]


# -- the registry --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DetectorSpec:
    """A registered detector: how to build it, how the views draw it, when it cannot run."""

    name: str
    factory: Callable[[Config], LoopDetector]
    color: tuple[int, int, int] = (255, 255, 255)  # RGB of its trajectory in the Rerun views
    unavailable: Callable[[Config], str | None] | None = None  # why it cannot run with a config, or None


_DETECTORS: dict[str, DetectorSpec] = {}


def register_detector(
    name: str,
    factory: Callable[[Config], LoopDetector],
    color: tuple[int, int, int] = (255, 255, 255),
    unavailable: Callable[[Config], str | None] | None = None,
    overwrite: bool = False,
) -> None:
    """Make ``make_detector`` build ``factory(config)`` when ``config.detector.name == name``."""
    if name in _DETECTORS and not overwrite:
        raise ValueError(f"detector {name!r} is already registered (pass overwrite=True to replace it)")
    _DETECTORS[name] = DetectorSpec(name, factory, color, unavailable)


def available_detectors() -> list[str]:
    """Registered detector names, in registration order ("none" first)."""
    return list(_DETECTORS)


def detector_spec(name: str) -> DetectorSpec:
    if name not in _DETECTORS:
        raise ValueError(f"unknown detector {name!r}; choose one of {', '.join(_DETECTORS)}")
    return _DETECTORS[name]


def why_unavailable(name: str, config: Config) -> str | None:
    """Why detector ``name`` cannot run with ``config`` (one line), or None when it can."""
    spec = detector_spec(name)
    return spec.unavailable(config) if spec.unavailable is not None else None


def make_detector(config: Config) -> LoopDetector:
    """The detector ``config.detector.name`` names, built by its registered factory."""
    return detector_spec(config.detector.name).factory(config)


def _descriptor_detector(config: Config) -> DescriptorDetector:
    return DescriptorDetector.from_config(config)


# The P-GAT detector is built on this module's classes and imports torch: it is looked up by its module's name when
# first used, so pgat_slam.place.pgat_detector imports this module and never the reverse.
PGAT_DETECTOR_MODULE = "pgat_slam.place.pgat_detector"


def _pgat_detector(config: Config) -> LoopDetector:
    return importlib.import_module(PGAT_DETECTOR_MODULE).PGATDetector.from_config(config)


def _pgat_unavailable(config: Config) -> str | None:
    try:
        default_checkpoint = importlib.import_module(PGAT_DETECTOR_MODULE).default_checkpoint
    except (ImportError, AttributeError) as e:
        return f"cannot import the P-GAT detector ({e})"

    if config.detector.pgat.checkpoint is None and default_checkpoint() is None:
        return "no P-GAT checkpoint ships with this install and the config names none (detector.pgat.checkpoint)"
    return None


register_detector("none", lambda config: NoDetector(), color=(230, 120, 40))
register_detector("descriptor", _descriptor_detector, color=(70, 140, 230))
register_detector("pgat", _pgat_detector, color=(60, 200, 90), unavailable=_pgat_unavailable)
