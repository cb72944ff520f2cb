"""What every back end of a run shares for verification: keynode clouds made ready, and registrations of them.

The back ends of a ``--compare`` run are fed the same keynode clouds (one odometry), and a session registers its
keynodes against a prior map's. What verification computes from a cloud (downsampling, normals, ground mask,
Scan Context, FPFH features, k-d tree: :class:`verification.PreparedCloud`) depends on the cloud and the
verification settings only, and a registration on its two clouds, where it starts (the detector's yaw guess,
or the pose a committed closure carries over) and the settings. Both are kept here by content: a cloud under a
digest of its points, a registration under the digests of its clouds, its start and the settings. A back end
therefore gets exactly what it would have computed itself, computed once for all of them::

    cache = FeatureCache()
    a, b = LoopCloser(cfg, features=cache), LoopCloser(cfg_other_detector, features=cache)
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import TYPE_CHECKING, Callable

import numpy as np

if TYPE_CHECKING:
    from pgat_slam.types import Verification
    from pgat_slam.verification.verify import PreparedCloud, VerificationConfig

# Clouds kept prepared (a few MB each for dense scans), least recently used dropped first: a revisit keeps
# hitting the same few old keynodes, and every back end asks for the same ones.
PREPARED_CLOUDS = 128
REGISTRATIONS = 4096  # registration outcomes kept (a 4x4 pose and a few figures each)
DERIVED = 16  # products of the newest keynodes' points (downsampled cloud, Scan Context): every back end's turn


def digest(points: np.ndarray) -> bytes:
    """A 16-byte digest of an array's shape, type and values: equal only for the same points."""
    points = np.ascontiguousarray(points)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{points.dtype.str}{points.shape}".encode())
    h.update(points.data)
    return h.digest()


class FeatureCache:
    """Prepared keynode clouds and registration outcomes by content, for every LoopCloser that is given it."""

    def __init__(self, clouds: int | None = None, registrations: int | None = None):
        self.capacity = (clouds or PREPARED_CLOUDS, registrations or REGISTRATIONS)
        self._clouds: OrderedDict[tuple, PreparedCloud] = OrderedDict()
        self._registrations: OrderedDict[tuple, Verification] = OrderedDict()
        self._derived: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self.stats = {"clouds_prepared": 0, "clouds_reused": 0, "registrations_made": 0, "registrations_reused": 0,
                      "derived_made": 0, "derived_reused": 0}

    def derived(self, what: str, key: bytes, settings: str, make: Callable[[], np.ndarray]) -> np.ndarray:
        """``make()``, what a closer derives from a keynode's points (``key``: their :func:`digest`) under
        ``settings``: its downsampled cloud, its Scan Context. Made once while the back ends take their turns on
        the keynode; read only (the back ends hold the same array)."""
        entry = (what, key, settings)
        if entry in self._derived:
            self._derived.move_to_end(entry)
            self.stats["derived_reused"] += 1
            return self._derived[entry]
        out = self._derived[entry] = make()
        out.flags.writeable = False
        self.stats["derived_made"] += 1
        if len(self._derived) > DERIVED:
            self._derived.popitem(last=False)
        return out

    def prepared(self, points: np.ndarray, config: VerificationConfig, key: bytes | None = None) -> PreparedCloud:
        """``points`` (N, 3) made ready for verification under ``config``, prepared once; ``key``: the points'
        :func:`digest`, where the caller keeps it."""
        from pgat_slam.verification.verify import prepare

        entry = (key or digest(points), config.model_dump_json())
        if entry in self._clouds:
            self._clouds.move_to_end(entry)
            self.stats["clouds_reused"] += 1
            return self._clouds[entry]
        ready = self._clouds[entry] = prepare(np.asarray(points, dtype=np.float64), config)
        self.stats["clouds_prepared"] += 1
        if len(self._clouds) > self.capacity[0]:
            self._clouds.popitem(last=False)
        return ready

    def registration(self, key: tuple, compute: Callable[[], Verification]) -> Verification:
        """The outcome of the registration that ``key`` names (digests, start, settings), computed once."""
        if key in self._registrations:
            self._registrations.move_to_end(key)
            self.stats["registrations_reused"] += 1
            return self._registrations[key]
        outcome = self._registrations[key] = compute()
        self.stats["registrations_made"] += 1
        if len(self._registrations) > self.capacity[1]:
            self._registrations.popitem(last=False)
        return outcome
