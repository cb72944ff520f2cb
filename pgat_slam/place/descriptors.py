"""Global descriptors of keynode clouds: an encoder interface, a registry, and Scan Context.

An :class:`Encoder` maps one cloud, (N, 3) float64 in its sensor frame, to one L2-normalised
float32 vector of ``dim`` entries, the descriptor that retrieval and P-GAT compare by cosine
similarity. Encoders are made by name with :func:`make_encoder`; :func:`register_encoder` plugs in
others, and :class:`TorchEncoder` wraps any ``torch.nn.Module`` ("bring your own encoder").

The built-in training-free encoder ``"scancontext"``:

1. The Scan Context matrix of Kim & Kim, "Scan Context: Egocentric Spatial Descriptor for Place
   Recognition within 3D Point Cloud Map", IROS 2018 (written here from the paper's description):
   a polar grid of ``num_rings`` rings x ``num_sectors`` sectors out to ``max_range`` around the
   sensor; each bin holds the maximum point height ``z + sensor_height`` (clipped at 0), empty
   bins 0. Ring ``i`` covers ranges [i, i+1) * max_range / num_rings; sector ``j`` covers azimuths
   [-pi + j*d, -pi + (j+1)*d), d = 2 pi / num_sectors. A yaw rotation of the sensor is a circular
   shift of the columns. :func:`yaw_search` is the paper's distance (1 - mean cosine similarity
   of the non-empty column pairs, minimised over column shifts) and returns the best shift as yaw.
2. The global vector: the Fourier magnitudes of every ring along the sector axis. A circular
   shift only changes the phases of a DFT, so the magnitudes do not change with yaw (the
   DFT shift theorem, the idea behind Fourier descriptors of closed contours, Zahn & Roskies 1972).
   A ring's spectrum is ``|rfft(row)| / num_sectors``, with the non-DC, non-Nyquist terms scaled
   by sqrt(2) so that its squared norm equals the ring's mean squared bin value (Parseval); its DC
   term is the paper's ring key (the ring mean). The coefficients are taken in frequency-major
   order (every ring's DC, then every ring's first harmonic, ...) and the first ``dim`` kept: the
   lowest frequencies, the coarse layout that changes least when the sensor moves a little. With
   the defaults (20 x 60, dim 256) that is harmonics 0-11 of all 20 rings and harmonic 12 of
   rings 0-15. Then L2-normalised. The price of invariance: the phases between rings are lost too,
   so two scenes whose rings are turned independently look alike; :func:`yaw_search` on the full
   matrices does not have that blind spot and is the natural re-ranking step.

   A cloud with no point in range gives the all-zero vector (cosine similarity 0 with anything).
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

if TYPE_CHECKING:
    import torch


class DescriptorConfig(BaseModel):
    """Which global descriptor to compute for each keynode, and its parameters."""

    model_config = ConfigDict(extra="forbid")

    encoder: str = Field("scancontext", description="registered encoder name (see available_encoders())")
    dim: int = Field(256, gt=0, description="descriptor length E; the encoder must produce exactly this")
    num_rings: int = Field(20, gt=0, description="Scan Context rings (radial bins)")
    num_sectors: int = Field(60, ge=4, description="Scan Context sectors (azimuth bins, 360/num_sectors deg each)")
    max_range: float = Field(80.0, gt=0, description="metres; points farther from the sensor axis are ignored")
    sensor_height: float | None = Field(
        2.0,
        description="metres added to z so bin heights are >= 0 (the sensor's height above the ground); "
        "None: measure heights from the lowest point of each cloud",
    )
    checkpoint: str | None = Field(None, description="weights file for a learned encoder (unused by scancontext)")
    device: str = Field("cpu", description="torch device for a learned encoder (unused by scancontext)")
    query_offsets_m: list[tuple[float, float]] = Field(
        [(0.0, -3.5), (0.0, 3.5), (-4.0, 0.0), (4.0, 0.0)],
        description="(forward, left) metres in the sensor frame from which a query keynode's Scan Context is also "
        "taken, as if the sensor stood there; re-ranking keeps the smallest distance of the views. Scan Context's "
        "polar bins change when the sensor stands a few metres away, so a revisit in the other lane, the other way "
        "or between two keynodes of the earlier pass would otherwise rank below look-alike places. Empty: the "
        "query's own view only.",
    )

    @model_validator(mode="after")
    def _dim_fits_spectrum(self) -> DescriptorConfig:
        available = self.num_rings * (self.num_sectors // 2 + 1)
        if self.encoder == "scancontext" and self.dim > available:
            raise ValueError(
                f"scancontext dim {self.dim} > num_rings * (num_sectors // 2 + 1) = {available} Fourier magnitudes"
            )
        return self


def check_points(points: np.ndarray, what: str = "points") -> np.ndarray:
    """Return ``points`` as (N, 3) float64, or raise ValueError (wrong shape, NaN or inf).

    Non-finite points are the caller's to drop (e.g. ``points[np.isfinite(points).all(1)]``):
    silently dropping them here would hide a broken loader.
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{what} must have shape (N, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr).all(axis=1)).sum())
        raise ValueError(f"{what} has {bad} non-finite (NaN/inf) rows; drop them before this call")
    return arr


class Encoder(ABC):
    """A global descriptor: one cloud (N, 3) float64 in its sensor frame -> (dim,) float32, L2-normalised."""

    name: str
    dim: int

    @abstractmethod
    def encode(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64 -> (dim,) float32 with unit norm (all zeros if the cloud carries no information)."""

    def encode_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """A list of B clouds -> (B, dim) float32. Override when batching is faster (e.g. on a GPU)."""
        out = np.zeros((len(clouds), self.dim), dtype=np.float32)
        for i, points in enumerate(clouds):
            out[i] = self.encode(points)
        return out


def _l2_normalise(x: np.ndarray) -> np.ndarray:
    """Rows of x scaled to unit norm; zero rows stay zero. (..., D) -> (..., D) float32."""
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return (x / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def scan_context(
    points: np.ndarray,
    num_rings: int = 20,
    num_sectors: int = 60,
    max_range: float = 80.0,
    sensor_height: float | None = 2.0,
) -> np.ndarray:
    """The Scan Context matrix of a cloud: (num_rings, num_sectors) float32, bin = max height >= 0, empty 0.

    Heights are ``z + sensor_height`` (or ``z - min z`` of the in-range points when sensor_height is
    None), clipped at 0; a bin whose points all lie below that ground level reads as empty.
    """
    pts = check_points(points)
    r = np.hypot(pts[:, 0], pts[:, 1])
    keep = r < max_range
    pts, r = pts[keep], r[keep]
    sc = np.zeros(num_rings * num_sectors, dtype=np.float64)
    if len(pts) == 0:
        return sc.reshape(num_rings, num_sectors).astype(np.float32)
    ring = np.minimum((r * (num_rings / max_range)).astype(np.int64), num_rings - 1)
    azimuth = np.arctan2(pts[:, 1], pts[:, 0]) + np.pi  # [0, 2 pi]
    sector = (azimuth * (num_sectors / (2 * np.pi))).astype(np.int64) % num_sectors
    height = pts[:, 2] + sensor_height if sensor_height is not None else pts[:, 2] - pts[:, 2].min()
    np.maximum.at(sc, ring * num_sectors + sector, height)  # sc starts at 0, so heights < 0 stay 0
    return sc.reshape(num_rings, num_sectors).astype(np.float32)


def shift_distances(sc_query: np.ndarray, sc_match: np.ndarray) -> np.ndarray:
    """Scan Context distance for every circular column shift s: (S,) float64 in [0, 1].

    ``d[s]`` compares ``np.roll(sc_query, s, axis=1)`` with ``sc_match``: 1 - the mean cosine similarity
    of the column pairs where both columns are non-empty; 1.0 where no pair is.
    """
    if sc_query.shape != sc_match.shape or sc_query.ndim != 2:
        raise ValueError(
            f"scan contexts must have the same (rings, sectors) shape, got {sc_query.shape} and {sc_match.shape}"
        )
    return shift_distances_many(sc_query, sc_match[None])[0]


def _circular_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum over rows r and columns c of a[r, c] * b[k, r, (c + s) % S], for every shift s:
    (R, S), (K, R, S) -> (K, S), by the DFT (correlation is a product of spectra), O(K R S log S)."""
    num = a.shape[-1]
    spectrum = (np.conj(np.fft.rfft(a, axis=-1)) * np.fft.rfft(b, axis=-1)).sum(axis=1)  # (K, S//2 + 1)
    return np.fft.irfft(spectrum, n=num, axis=-1)


def shift_distances_many(sc_query: np.ndarray, sc_matches: np.ndarray) -> np.ndarray:
    """:func:`shift_distances` of one query against K matches at once: (R, S), (K, R, S) -> (K, S) float64.

    With q and m the column-normalised matrices, shift s pairs query column a with match column (a + s) % S,
    so the summed cosines and the number of non-empty column pairs are circular correlations over the
    sector axis: a few small FFTs for all matches and shifts, instead of an (S, S) matrix of column cosines
    and a gather per match. Equal to the direct sums up to float rounding (about 1e-15); the pair counts
    are integers and rounded to them exactly.
    """
    sc_matches = np.asarray(sc_matches)
    if sc_query.ndim != 2 or sc_matches.ndim != 3 or sc_matches.shape[1:] != sc_query.shape:
        raise ValueError(f"scan contexts must have the same (rings, sectors) shape, got {sc_query.shape} and "
                         f"{sc_matches.shape[1:] if sc_matches.ndim == 3 else sc_matches.shape}")
    q = sc_query.astype(np.float64)
    m = sc_matches.astype(np.float64)  # (K, R, S)
    nq, nm = np.linalg.norm(q, axis=0), np.linalg.norm(m, axis=1)  # (S,), (K, S)
    sims = _circular_correlation(q / np.where(nq > 0, nq, 1.0), m / np.where(nm > 0, nm, 1.0)[:, None, :])  # (K, S)
    pairs = np.rint(_circular_correlation((nq > 0)[None].astype(np.float64), (nm > 0)[:, None].astype(np.float64)))
    return np.where(pairs > 0, 1.0 - sims / np.maximum(pairs, 1), 1.0).clip(0.0, 1.0)


def shift_to_yaw(shift: float, num_sectors: int) -> float:
    """Column shift -> yaw in rad, wrapped to [-pi, pi)."""
    yaw = 2 * np.pi * shift / num_sectors
    return float((yaw + np.pi) % (2 * np.pi) - np.pi)


def yaw_search(sc_query: np.ndarray, sc_match: np.ndarray) -> tuple[float, float]:
    """Scan Context distance in [0, 1] and the yaw (rad, [-pi, pi)) of the query relative to the match.

    Sign: rotating the query points by ``yaw`` about z (``Rz(yaw) @ p``) aligns them with the match
    frame, i.e. ``yaw`` is the query sensor's heading in the match sensor frame (the yaw part of
    T_match_query). Resolution: one sector (360 / num_sectors deg). Two empty contexts give (1.0, 0.0).
    """
    d = shift_distances(sc_query, sc_match)
    best = int(np.argmin(d))
    return float(d[best]), shift_to_yaw(best, sc_query.shape[1])


def yaw_search_views(views: np.ndarray, sc_match: np.ndarray) -> tuple[float, float]:
    """:func:`yaw_search` of the best of several views of the query ((V, R, S), see
    :meth:`ScanContextEncoder.query_views`) against one match: the smallest distance and its yaw."""
    [(dist, yaw)] = yaw_search_many(views, [sc_match])
    return dist, yaw


def yaw_search_many(sc_query: np.ndarray, sc_matches) -> list[tuple[float, float]]:
    """:func:`yaw_search` of one query ((R, S), or several views of it (V, R, S)) against K matches ((K, R, S) or a
    list of (R, S)): per match the smallest distance over the views and shifts, and the yaw of that shift (an
    offset view is not turned, so its shift is the query's yaw too)."""
    views = np.asarray(sc_query)
    views = views[None] if views.ndim == 2 else views
    if len(sc_matches) == 0:
        return []
    m = np.asarray(sc_matches)
    d = np.stack([shift_distances_many(v, m) for v in views])  # (V, K, S)
    flat = d.transpose(1, 0, 2).reshape(len(m), -1)  # (K, V * S)
    best = np.argmin(flat, axis=1)
    sectors = views.shape[2]
    return [(float(flat[k, b]), shift_to_yaw(int(b % sectors), sectors)) for k, b in enumerate(best)]


class ScanContextEncoder(Encoder):
    """Scan Context with a yaw-invariant Fourier-magnitude global vector (see the module docstring)."""

    name = "scancontext"

    def __init__(self, cfg: DescriptorConfig) -> None:
        self.cfg = cfg
        self.dim = cfg.dim

    def scan_context(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (num_rings, num_sectors) float32 Scan Context with this encoder's parameters."""
        c = self.cfg
        return scan_context(points, c.num_rings, c.num_sectors, c.max_range, c.sensor_height)

    def query_views(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (1 + len(query_offsets_m), num_rings, num_sectors): the Scan Context of the cloud, then of
        the cloud seen from each ``query_offsets_m`` (forward, left) offset (the points moved the other way)."""
        views = [self.scan_context(points)]
        for dx, dy in self.cfg.query_offsets_m:
            views.append(self.scan_context(points - np.array([dx, dy, 0.0])))
        return np.stack(views)

    def encode(self, points: np.ndarray) -> np.ndarray:
        sc = self.scan_context(points).astype(np.float64)  # (R, S)
        num_sectors = sc.shape[1]
        spectrum = np.abs(np.fft.rfft(sc, axis=1)) / num_sectors  # (R, S//2 + 1)
        last = num_sectors // 2 + 1 if num_sectors % 2 else num_sectors // 2  # first index not doubled
        spectrum[:, 1:last] *= np.sqrt(2.0)  # conjugate pairs: squared norm = mean squared bin (Parseval)
        return _l2_normalise(spectrum.T.reshape(-1)[: self.dim])  # frequency-major, lowest `dim` terms


class TorchEncoder(Encoder):
    """Wrap a torch module as an Encoder: ``module(stack([preprocess(points), ...])) -> (B, dim)``.

    ``preprocess`` turns one (N, 3) float64 cloud into one fixed-shape tensor (e.g. a BEV image
    (C, H, W)); the outputs are L2-normalised here, so the module need not do it.
    """

    def __init__(
        self,
        module: torch.nn.Module,
        preprocess: Callable[[np.ndarray], torch.Tensor],
        dim: int,
        name: str = "torch",
        device: str = "cpu",
    ) -> None:
        self.module = module.to(device).eval()
        self.preprocess = preprocess
        self.dim = dim
        self.name = name
        self.device = device

    def encode(self, points: np.ndarray) -> np.ndarray:
        return self.encode_batch([points])[0]

    def encode_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        import torch

        if len(clouds) == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        batch = torch.stack([self.preprocess(check_points(p)) for p in clouds]).to(self.device)
        with torch.inference_mode():
            out = self.module(batch)
        out = out.detach().float().cpu().numpy().reshape(len(clouds), -1)  # (B, dim)
        if out.shape[1] != self.dim:
            raise ValueError(f"encoder {self.name!r} produced {out.shape[1]} values per cloud, expected dim {self.dim}")
        return _l2_normalise(out)


EncoderFactory = Callable[[DescriptorConfig], Encoder]
_REGISTRY: dict[str, EncoderFactory] = {"scancontext": ScanContextEncoder}


def register_encoder(name: str, factory: EncoderFactory, overwrite: bool = False) -> None:
    """Make ``make_encoder`` build ``factory(cfg)`` when ``cfg.encoder == name``."""
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"encoder {name!r} is already registered (pass overwrite=True to replace it)")
    _REGISTRY[name] = factory


def _factory(name: str) -> EncoderFactory:
    if name not in _REGISTRY and name.startswith("bev"):
        importlib.import_module(BEV_ENCODERS_MODULE)  # registers the BEV encoders; imports torch
    if name not in _REGISTRY:
        raise ValueError(f"unknown encoder {name!r}; available: {', '.join(available_encoders())}")
    return _REGISTRY[name]


def encoder_config(name: str, **fields) -> DescriptorConfig:
    """A DescriptorConfig for the encoder ``name`` with its own default length (``default_dim`` of its
    factory, e.g. V x 256 for the multi-view "bev-fourier-views"; else DescriptorConfig's)."""
    default = getattr(_factory(name), "default_dim", None)
    return DescriptorConfig(encoder=name, **({"dim": default} if default is not None else {}), **fields)


def encoder_views(name: str) -> int:
    """How many equal views the encoder's vector concatenates (1 for all but multi-view encoders, and for a
    name not registered here: keynode files may hold descriptors of an encoder of the user's own)."""
    try:
        factory = _factory(name)
    except ValueError:
        return 1
    return int(getattr(factory, "views", 1))


# The encoders of pgat_slam.place.bev_encoders, registered when that module is first imported (it imports torch, so
# only when one of them is asked for); named here so that the list of encoders is complete before that. The
# module is looked up by its name: it imports this one (the Encoder interface), never the reverse.
BEV_ENCODERS = ("bev-polar", "bev-fourier", "bev-cnn", "bev-fourier-views")
BEV_ENCODERS_MODULE = "pgat_slam.place.bev_encoders"


def available_encoders() -> list[str]:
    """Every encoder name ``make_encoder`` builds: the registered ones and the built-in BEV encoders."""
    return sorted(set(_REGISTRY) | set(BEV_ENCODERS))


def make_encoder(cfg: DescriptorConfig | None = None) -> Encoder:
    """Build the encoder named by ``cfg.encoder`` (default: Scan Context) and check its dim."""
    cfg = cfg or DescriptorConfig()
    encoder = _factory(cfg.encoder)(cfg)
    if encoder.dim != cfg.dim:
        raise ValueError(f"encoder {cfg.encoder!r} has dim {encoder.dim}, config asks for dim {cfg.dim}")
    return encoder
