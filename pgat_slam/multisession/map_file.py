"""Maps of earlier sessions: save a session's map, read one back (refusing a file that does not fit the run),
merge a session into it.

A *map* is one ``.npz`` (a superset of what ``LoopCloser.save`` writes, so ``LoopCloser.load`` opens it
too): the keynode database with the optimised poses (map frame), descriptors, Scan Context matrices
and the downsampled clouds verification registers, the pose graph's closures, the configuration, the
encoder name, the P-GAT checkpoint's SHA-256 (when one was resolvable), the keynodes' reference poses
(when the session had them) and a format version.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
import numpy as np
from pydantic import ValidationError

from pgat_slam.config import Config, describe_error
from pgat_slam.place.detectors import KeynodeDatabase
from pgat_slam.loop_closer import MAP_FORMAT, LoopCloser
from pgat_slam.io.poses import save_npz_atomic
from pgat_slam.types import LoopDecision

MULTISESSION_VERSION = "pgat-slam-multisession/1"
SESSION_TRAVEL_GAP_M = 1.0e5  # travel added between sessions of a merged map: no subgraph window spans two


class MapMismatchError(ValueError):
    """A prior map that cannot be used (not a map, damaged, or built with another configuration); the message
    names what is wrong, in one line."""


def file_sha256(path: Path | str | None) -> str:
    if path is None or not Path(path).is_file():
        return ""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def checkpoint_identity(config: Config) -> str:
    """SHA-256 of the P-GAT checkpoint the configuration resolves to ('' when none)."""
    path = config.detector.pgat.checkpoint
    if path is None:
        try:
            from pgat_slam.place.pgat_detector import default_checkpoint  # torch: only when P-GAT is installed
        except ImportError:
            return ""
        path = default_checkpoint()
    return file_sha256(path)


# -- the map file ------------------------------------------------------------------------------------------
@dataclass
class PriorMap:
    """A loaded map: keynodes in the map frame, their closures, and what they were built with."""

    db: KeynodeDatabase
    config: Config
    encoder: str
    checkpoint_sha256: str
    closures: np.ndarray  # (C, 2) int64 (query id, match id) of the map's kept closures
    closure_poses: np.ndarray  # (C, 4, 4) T_match_query of each
    sessions: np.ndarray  # (K,) int64 session number of each keynode
    reference: np.ndarray | None  # (K, 4, 4) reference poses of the keynodes (a world frame), or None
    T_world_map: np.ndarray | None  # (4, 4) the map frame in the reference's world frame, or None
    scans: list[np.ndarray | None] = field(default_factory=list)  # per keynode: its own scan where its cloud is a submap

    @property
    def poses(self) -> np.ndarray:
        return np.asarray(self.db.poses).reshape(-1, 4, 4)


def save_map(path: Path | str, db: KeynodeDatabase, config: Config, encoder: str, *,
             decisions: list[LoopDecision] = (), closures: list[tuple[int, int, np.ndarray]] = (),
             sessions: np.ndarray | None = None, reference: np.ndarray | None = None,
             T_world_map: np.ndarray | None = None, checkpoint_sha256: str | None = None,
             scans: list[np.ndarray | None] | None = None) -> None:
    """Write a keynode database (its poses the optimised ones, map frame) as a map, atomically.

    The arrays are those of ``LoopCloser.save`` plus: ``closure_ids`` (C, 2) and ``closure_poses``
    (C, 4, 4) of the pose graph's kept closures (query id, match id, T_match_query), ``sessions`` (K,),
    ``reference`` (K, 4, 4) reference poses of the keynodes (NaN without), ``T_world_map`` (4, 4) the
    map frame in the reference's frame (NaN without), the checkpoint's SHA-256 and the version; ``scan_sizes``
    (K,) and ``scans`` (the keynodes' own downsampled scans where their clouds are submaps, -1 where none), which
    inter-session verification re-registers on as intra-session verification does.
    """
    n = len(db)
    scans = list(scans or [None] * n)
    arrays = db.to_arrays()
    arrays.update({
        "format": np.array(MAP_FORMAT),
        "config_json": np.array(config.model_dump_json()),
        "decisions_json": np.array(json.dumps([d.to_dict() for d in decisions])),
        "encoder": np.array(encoder),
        "multisession_version": np.array(MULTISESSION_VERSION),
        "checkpoint_sha256": np.array(checkpoint_identity(config) if checkpoint_sha256 is None else checkpoint_sha256),
        "closure_ids": np.asarray([(q, m) for q, m, _ in closures], dtype=np.int64).reshape(-1, 2),
        "closure_poses": np.asarray([T for _, _, T in closures], dtype=np.float64).reshape(-1, 4, 4),
        "sessions": np.zeros(n, np.int64) if sessions is None else np.asarray(sessions, dtype=np.int64),
        "reference": np.full((n, 4, 4), np.nan) if reference is None else np.asarray(reference, dtype=np.float64),
        "T_world_map": np.full((4, 4), np.nan) if T_world_map is None else np.asarray(T_world_map, dtype=np.float64),
        "scan_sizes": np.asarray([-1 if x is None else len(x) for x in scans], dtype=np.int64),
        "scans": np.concatenate([np.zeros((0, 3), np.float32)] + [np.asarray(x, np.float32).reshape(-1, 3)
                                                                  for x in scans if x is not None]),
    })
    save_npz_atomic(Path(path), **arrays)


def save_closer_map(path: Path | str, closer: LoopCloser, **kwargs) -> None:
    """``save_map`` of a ``LoopCloser``'s database, configuration, encoder and decisions."""
    scans = [closer._scans.get(k) for k in range(len(closer.db))]
    save_map(path, closer.db, closer.config, closer.encoder.name, decisions=closer.decisions, scans=scans, **kwargs)


def merge(prior: PriorMap, session: KeynodeDatabase, session_poses: dict[int, np.ndarray],
          map_poses: dict[int, np.ndarray]) -> tuple[KeynodeDatabase, dict[int, int]]:  # scans: ``merged_scans``
    """The prior map's keynodes (at ``map_poses``) followed by the session's (at ``session_poses``, map
    frame), the session's ids offset past the map's and its travel past the map's by a large gap (no
    subgraph window spans two sessions); returns the database and session id -> merged id."""
    out = KeynodeDatabase()
    for k, i in enumerate(prior.db.ids):
        out.add(i, map_poses[i], prior.db.timestamps[k], prior.db.descriptors[k], prior.db.contexts[k], prior.db.clouds[k])
    out.travel = list(prior.db.travel)
    offset = max(prior.db.ids) + 1
    base = out.travel[-1] + SESSION_TRAVEL_GAP_M
    ids = {}
    for k, i in enumerate(session.ids):
        ids[i] = offset + i
        out.add(offset + i, session_poses[i], session.timestamps[k], session.descriptors[k], session.contexts[k],
                session.clouds[k])
        out.travel[-1] = base + session.travel[k]
    return out, ids


DAMAGED = "the file is damaged or not a pgat-slam map"
MAP_TEXTS = ("config_json", "encoder", "checkpoint_sha256")  # strings (0-d arrays) of a map besides its version
# (K, ...) arrays of a map with K keynodes: the trailing shape of each (None: any)
MAP_PER_KEYNODE = {"ids": (), "poses": (4, 4), "travel": (), "timestamps": (), "descriptors": (None,),
                   "contexts": None, "cloud_sizes": (), "sessions": ()}


def _map_arrays_disagree(a: dict[str, np.ndarray]) -> list[str]:
    """What is inconsistent about the arrays of a map file (empty when nothing is): each a few words."""
    n = len(a["ids"]) if a["ids"].ndim == 1 else None
    if n is None:
        return [f"ids of shape {a['ids'].shape}"]
    wrong = []
    for name, tail in MAP_PER_KEYNODE.items():
        x = a[name]
        rows = len(x) if x.ndim else 0
        fits = tail is None or (x.ndim == 1 + len(tail) and all(t in (None, s) for t, s in zip(tail, x.shape[1:])))
        if rows != n:
            wrong.append(f"{name}: {rows} rows for {n} keynodes")
        elif not fits or x.dtype.kind not in "iuf":
            wrong.append(f"{name} of shape {x.shape}, dtype {x.dtype}")
    if not wrong:
        if a["clouds"].ndim != 2 or a["clouds"].shape[1] != 3:
            wrong.append(f"clouds of shape {a['clouds'].shape}")
        elif np.any(a["cloud_sizes"] < 0) or int(a["cloud_sizes"].sum()) != len(a["clouds"]):
            wrong.append(f"cloud_sizes sum to {int(a['cloud_sizes'].sum())} points, clouds hold {len(a['clouds'])}")
        if len(np.unique(a["ids"])) != n:
            wrong.append("ids repeat")
        if not np.all(np.isfinite(a["poses"])):
            wrong.append("poses not finite")
    ref = a["reference"]
    if ref.ndim != 3 or ref.shape[1:] != (4, 4) or len(ref) not in (0, n):
        wrong.append(f"reference of shape {ref.shape} for {n} keynodes")
    if a["T_world_map"].shape != (4, 4):
        wrong.append(f"T_world_map of shape {a['T_world_map'].shape}")
    ids, poses = a["closure_ids"], a["closure_poses"]
    if ids.ndim != 2 or ids.shape[1] != 2 or poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(ids) != len(poses):
        wrong.append(f"closure_ids of shape {ids.shape}, closure_poses of shape {poses.shape}")
    elif not np.isin(ids, a["ids"]).all():
        wrong.append("closure_ids name keynodes the map does not hold")
    return wrong


def _read_map_file(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a map file, checked to be a pgat-slam map of this version with all its arrays; one-line
    MapMismatchError otherwise."""
    if path.is_dir():
        raise MapMismatchError(f"{path} is a folder; give the .npz file written by --save-map")
    if not path.is_file():
        raise MapMismatchError(f"map file does not exist: {path}")
    if not zipfile.is_zipfile(path):  # np.load would try it as .npy or pickle and say so
        raise MapMismatchError(f"{path}: not an .npz (no complete zip archive); {DAMAGED}")
    try:
        with np.load(path, allow_pickle=False) as f:
            a = {k: f[k] for k in f.files}
    except Exception as e:  # noqa: BLE001  (a broken member: numpy and zipfile raise anything)
        text = str(e).splitlines()[0] if str(e) else ""
        raise MapMismatchError(f"{path}: not a readable .npz ({type(e).__name__}" + (f": {text[:80]}" if text else "")
                               + f"); {DAMAGED}") from None
    not_arrays = [k for k, v in a.items() if not isinstance(v, np.ndarray)]  # numpy hands a non-.npy member over as bytes
    if not_arrays:
        raise MapMismatchError(f"{path}: {', '.join(not_arrays)} is not an array; {DAMAGED}")
    if str(a.get("format", "")) != MAP_FORMAT or "multisession_version" not in a:
        raise MapMismatchError(f"{path} is not a pgat-slam map (format {MAP_FORMAT}, {MULTISESSION_VERSION})")
    if str(a["multisession_version"]) != MULTISESSION_VERSION:
        raise MapMismatchError(f"{path}: map version {a['multisession_version']}, this version reads {MULTISESSION_VERSION}")
    missing = [k for k in (*MAP_TEXTS, *MAP_PER_KEYNODE, "clouds", "reference", "T_world_map", "closure_ids",
                           "closure_poses") if k not in a]
    if missing:
        raise MapMismatchError(f"{path}: map arrays missing ({', '.join(missing)}); {DAMAGED}")
    texts = [k for k in MAP_TEXTS if a[k].ndim != 0 or a[k].dtype.kind != "U"]
    if texts:
        raise MapMismatchError(f"{path}: map arrays disagree ({', '.join(texts)} not text); {DAMAGED}")
    return a


def load_map(path: Path | str, config: Config, detectors: list[str] | None = None) -> PriorMap:
    """Read a map and check it fits ``config`` (and the P-GAT checkpoint, when ``config.detector.name`` or one of
    ``detectors`` is pgat); a mismatch, a damaged file or one that is no map raises MapMismatchError naming it
    (one line)."""
    path = Path(path)
    a = _read_map_file(path)
    try:
        map_config = Config.model_validate_json(str(a["config_json"]))
    except ValidationError as e:
        raise MapMismatchError(f"{path}: the map's configuration cannot be read ({describe_error(e)}); {DAMAGED}") from None
    wrong = _map_arrays_disagree(a)
    if wrong:
        shown = "; ".join(wrong[:3]) + (f"; {len(wrong) - 3} more" if len(wrong) > 3 else "")
        raise MapMismatchError(f"{path}: map arrays disagree ({shown}); {DAMAGED}")
    from pgat_slam.place.descriptors import make_encoder

    encoder = make_encoder(config.descriptor).name
    if str(a["encoder"]) != encoder:
        raise MapMismatchError(f"{path}: map built with encoder '{a['encoder']}', this configuration uses '{encoder}'")
    if map_config.descriptor != config.descriptor:
        diff = [k for k in type(config.descriptor).model_fields if getattr(map_config.descriptor, k) != getattr(config.descriptor, k)]
        raise MapMismatchError(f"{path}: map built with other descriptor settings (descriptor.{', descriptor.'.join(diff)})")
    if not np.isclose(map_config.verification.voxel_size, config.verification.voxel_size):
        raise MapMismatchError(f"{path}: map clouds downsampled at verification.voxel_size "
                               f"{map_config.verification.voxel_size:g}, this configuration uses {config.verification.voxel_size:g}")
    if config.detector.name == "pgat" or "pgat" in (detectors or []):
        mine, theirs = checkpoint_identity(config), str(a["checkpoint_sha256"])
        if theirs and mine != theirs:
            raise MapMismatchError(f"{path}: map built with P-GAT checkpoint sha256 {theirs[:12]}, this configuration "
                                   f"resolves to {mine[:12] or 'none'}")
    db = KeynodeDatabase.from_arrays(a)
    if len(db) == 0:
        raise MapMismatchError(f"{path}: the map holds no keynode")
    reference = a["reference"] if np.all(np.isfinite(a["reference"])) and len(a["reference"]) else None
    T_world_map = a["T_world_map"] if np.all(np.isfinite(a["T_world_map"])) else None
    return PriorMap(db, map_config, str(a["encoder"]), str(a["checkpoint_sha256"]), a["closure_ids"],
                    a["closure_poses"], a["sessions"], reference, T_world_map, _map_scans(a, path))


def _map_scans(a: dict[str, np.ndarray], path: Path) -> list[np.ndarray | None]:
    """The keynodes' own scans of a map file (None where a keynode has none, or all None for a map without them)."""
    n = len(a["ids"])
    if "scan_sizes" not in a or "scans" not in a:
        return [None] * n
    sizes, scans = a["scan_sizes"], a["scans"]
    if sizes.shape != (n,) or scans.ndim != 2 or scans.shape[1] != 3 or int(sizes[sizes > 0].sum()) != len(scans):
        raise MapMismatchError(f"{path}: map arrays disagree (scan_sizes of shape {sizes.shape}, scans of shape "
                               f"{scans.shape}); {DAMAGED}")
    out, offset = [], 0
    for size in sizes:
        out.append(None if size < 0 else scans[offset: offset + size])
        offset += max(int(size), 0)
    return out


def merged_scans(prior: PriorMap, session_scans: list[np.ndarray | None]) -> list[np.ndarray | None]:
    """The keynodes' own scans of ``merge``'s database: the map's, then the session's."""
    return list(prior.scans or [None] * len(prior.db)) + list(session_scans)


# -- detection against the map -------------------------------------------------------------------------------
