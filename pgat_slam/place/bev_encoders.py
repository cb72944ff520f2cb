"""Bird's-eye-view (BEV) density images and the two BEV encoders, for inference in the live pipeline.

Image format (that of ``../shared/data/real/kitti_bev``, from BEVPlace): 151 x 151 uint8 centred on the
sensor, 0.4 m pixels (about +-30 m). The cloud is voxelised at 0.4 m; a pixel counts the occupied voxels
of its vertical column, capped at 10, counts <= 1 set to 0 (this removes flat ground), scaled so the
image maximum is 255 (``np.rint``, which reproduces the stored values 26, 51, 76, ...). Row index grows
with -x (sensor forward is up), column index grows with -y (sensor left is left): pixel (r, c) is at
x = (75 - r) * 0.4, y = (75 - c) * 0.4. The convention was checked against the KITTI ground-truth poses:
frames warped into each other with it overlap in their occupied pixels far more than with any of the three
mirrored conventions (docs/results/kitti_bev.md, "Notes carried from the code").

Encoders (registered with ``register_encoder`` when this module is imported, which ``make_encoder`` does
for a name starting with "bev"). ``encode(points)`` rasterises a LiDAR cloud into the format above,
``encode_image`` takes a stored BEV image, so one encoder serves simulated scans and the KITTI images alike.
- ``"bev-polar"`` (training-free): the square root of the image (pixel / 255) sampled on a polar grid (``num_rings`` rings to the image
  edge x ``num_sectors`` sectors, bilinear, 2 x 2 samples per bin averaged), then per-ring DFT
  magnitudes along the sectors (yaw-invariant, as for the "scancontext" vector), frequency-major, the
  lowest ``dim`` kept, L2-normalised. Centred on the sensor, so a view of the same place from a few metres
  to the side samples other pixels in every ring.
- ``"bev-fourier"`` (training-free, Fourier-Mellin-like): the magnitude of the 2-D DFT of the square-rooted
  image (Hann-windowed, so the image edges do not ring), which a translation of the scene leaves unchanged
  up to what enters and leaves the window; a rotation of the scene rotates it about the zero frequency. It
  is sampled on a polar grid of the half plane (``num_rings`` frequency rings x ``num_sectors`` sectors over
  180 degrees: the magnitude of a real image's DFT is point-symmetric), log-compressed, and turned into
  per-ring DFT magnitudes along the sectors as for ``"bev-polar"`` (yaw-invariant), frequency-major, the
  lowest ``dim`` kept, L2-normalised. It matches views of a place from another lane, which the polar
  descriptor does not (see the README's KITTI tables).
- ``"bev-fourier-views"`` (training-free): ``"bev-fourier"`` of the image as seen from ``LATERAL_VIEWS_M``
  to the sensor's left and right as well as from the sensor (the image shifted sideways, what leaves it
  replaced by zeros), each view's vector L2-normalised and scaled by 1 / sqrt(V), concatenated: the
  descriptor's cosine is the mean of the views' cosines, and ``PGAT`` with ``views = V`` can also compare
  the views one by one (their max). A road driven the other way a lane or two across is seen from the
  middle of the road by one view of each pass: the views meet where one centred window never does.
  ``dim`` is the whole length (V x the per-view length; its default, ``default_dim``, is V x 256).
- ``"bev-cnn"`` (learned, :class:`PolarBEVNet`, 73 k parameters): the image sampled on a 24 x 64 polar grid, four
  convolutions with circular padding along the sectors (yaw-equivariant up to one sector), GeM pooling
  over the sectors (yaw-invariant), a linear map to ``dim``. Trained by
  :func:`pgat_slam.learning.bev.train_bev_cnn`. Weights: the ``DescriptorConfig.checkpoint`` path, else
  the shipped ``checkpoints/bev_cnn.pt``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from scipy.ndimage import map_coordinates
from torch import nn

from pgat_slam.place.descriptors import DescriptorConfig, Encoder, check_points, register_encoder

BEV_CNN_CHECKPOINT = Path(__file__).parents[1] / "checkpoints" / "bev_cnn.pt"
BEV_CNN_FORMAT = "pgat-slam-bev-cnn/1"


class BEVConfig(BaseModel):
    """The BEV density image (defaults: the KITTI BEV data's format)."""

    model_config = ConfigDict(extra="forbid")

    size: int = Field(151, ge=3, description="image height = width, pixels (odd: the sensor is the centre pixel)")
    resolution: float = Field(0.4, gt=0, description="metres per pixel and voxel edge")
    max_count: int = Field(10, ge=1, description="occupied voxels per column are capped at this")
    min_count: int = Field(1, ge=0, description="columns with this many voxels or fewer are set to 0")

    @property
    def centre(self) -> int:
        return self.size // 2

    @property
    def half_extent(self) -> float:
        """Metres from the sensor to the image edge (along x or y)."""
        return (self.centre + 0.5) * self.resolution


# -- images ------------------------------------------------------------------------------------------
def column_counts(points: np.ndarray, cfg: BEVConfig | None = None) -> np.ndarray:
    """Occupied voxels per BEV column of a cloud, capped at max_count, min_count or fewer set to 0:
    (N, 3) (or (N, >=3), extra columns ignored) sensor frame -> (size, size) int64."""
    cfg = cfg or BEVConfig()
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    pts = check_points(pts[:, :3])
    counts = np.zeros(cfg.size * cfg.size, np.int64)
    keys = np.floor(pts / cfg.resolution + 0.5).astype(np.int64)  # voxel (ix, iy, iz), voxel 0 centred on the sensor
    c = cfg.centre
    row, col = c - keys[:, 0], c - keys[:, 1]
    inside = (row >= 0) & (row < cfg.size) & (col >= 0) & (col < cfg.size)
    if inside.any():
        pixel = row[inside] * cfg.size + col[inside]
        iz = keys[inside, 2] - keys[inside, 2].min()
        voxel = np.unique(pixel * (int(iz.max()) + 1) + iz)  # one entry per occupied voxel
        counts = np.minimum(np.bincount(voxel // (int(iz.max()) + 1), minlength=cfg.size * cfg.size), cfg.max_count)
        counts[counts <= cfg.min_count] = 0
    return counts.reshape(cfg.size, cfg.size)


def rasterise(points: np.ndarray, cfg: BEVConfig | None = None) -> np.ndarray:
    """BEV density image of a cloud: (N, 3) (or (N, >=3), extra columns ignored) sensor frame -> (size, size) uint8,
    the column counts scaled so that the image maximum is 255 (as the KITTI BEV images are)."""
    return counts_image(column_counts(points, cfg))


def counts_image(counts: np.ndarray) -> np.ndarray:
    """Column counts (size, size) -> the uint8 BEV image: scaled so that the maximum is 255 (all 0 stays 0)."""
    if counts.max() == 0:
        return np.zeros(counts.shape, np.uint8)
    return np.rint(counts * (255.0 / counts.max())).astype(np.uint8)


def check_image(image: np.ndarray, cfg: BEVConfig) -> np.ndarray:
    img = np.asarray(image)
    if img.shape != (cfg.size, cfg.size):
        raise ValueError(f"BEV image must be ({cfg.size}, {cfg.size}), got {img.shape}")
    return img


# -- encoders ----------------------------------------------------------------------------------------
class BEVEncoder(Encoder):
    """An encoder of BEV images; ``encode(points)`` rasterises the cloud first."""

    def __init__(self, bev: BEVConfig | None = None):
        self.bev = bev or BEVConfig()

    def encode(self, points: np.ndarray) -> np.ndarray:
        return self.encode_image(rasterise(points, self.bev))

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        """(size, size) uint8 BEV image -> (dim,) float32, L2-normalised."""
        return self.encode_images(check_image(image, self.bev)[None])[0]

    def encode_images(self, images: np.ndarray) -> np.ndarray:  # (B, size, size) -> (B, dim)
        return np.stack([self.encode_image(im) for im in images]) if len(images) else np.zeros((0, self.dim), np.float32)


def polar_grid(bev: BEVConfig, rings: int, sectors: int, samples: int = 1, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Fractional (row, col) image coordinates (rings*samples, sectors*samples) of a polar sampling grid.

    Ring i spans radii [i, i+1) * half_extent / rings, sector j azimuths [j, j+1) * 2 pi / sectors
    (from +x towards +y) plus ``yaw``; each bin gets samples x samples points at sub-bin centres.
    """
    rho = (np.arange(rings * samples) + 0.5) * bev.half_extent / (rings * samples)
    phi = yaw + (np.arange(sectors * samples) + 0.5) * 2 * np.pi / (sectors * samples)
    x, y = rho[:, None] * np.cos(phi)[None], rho[:, None] * np.sin(phi)[None]
    return bev.centre - x / bev.resolution, bev.centre - y / bev.resolution


def ring_spectrum(polar: np.ndarray, dim: int) -> np.ndarray:
    """Yaw-invariant vector of a (rings, sectors) polar image: |rfft| per ring, frequency-major, first dim."""
    sectors = polar.shape[1]
    spectrum = np.abs(np.fft.rfft(polar, axis=1)) / sectors  # (R, S//2 + 1)
    last = sectors // 2 + 1 if sectors % 2 else sectors // 2
    spectrum[:, 1:last] *= np.sqrt(2.0)  # Parseval scaling, as the scancontext vector
    v = spectrum.T.reshape(-1)[:dim]
    n = np.linalg.norm(v)
    return (v / n if n > 0 else v).astype(np.float32)


class _RingSpectrumEncoder(BEVEncoder):
    """A training-free encoder whose vector is ``ring_spectrum`` of a (num_rings, num_sectors) polar image."""

    def __init__(self, cfg: DescriptorConfig, bev: BEVConfig | None = None):
        super().__init__(bev)
        self.cfg, self.dim = cfg, cfg.dim
        self.rings, self.sectors = cfg.num_rings, cfg.num_sectors
        if self.dim > self.rings * (self.sectors // 2 + 1):
            raise ValueError(f"{self.name} dim {self.dim} > num_rings * (num_sectors // 2 + 1) Fourier magnitudes")


class BEVPolarEncoder(_RingSpectrumEncoder):
    """Training-free: polar resampling of the BEV image, per-ring DFT magnitudes (see module docstring)."""

    name = "bev-polar"

    def __init__(self, cfg: DescriptorConfig, bev: BEVConfig | None = None):
        super().__init__(cfg, bev)
        self._rows, self._cols = polar_grid(self.bev, self.rings, self.sectors, samples=2)

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        img = np.sqrt(check_image(image, self.bev) / 255.0)  # compress the density scale (AR@1 +2-4 points on KITTI)
        samples = map_coordinates(img, [self._rows, self._cols], order=1, mode="constant", cval=0.0)
        polar = samples.reshape(self.rings, 2, self.sectors, 2).mean((1, 3))  # (R, S)
        return ring_spectrum(polar, self.dim)


class BEVFourierEncoder(_RingSpectrumEncoder):
    """Training-free: polar samples of the image's DFT magnitude, per-ring DFT magnitudes (module docstring)."""

    name = "bev-fourier"

    def __init__(self, cfg: DescriptorConfig, bev: BEVConfig | None = None):
        super().__init__(cfg, bev)
        hann = np.hanning(self.bev.size)
        self._window = hann[:, None] * hann[None, :]  # (size, size)
        # Frequency-plane grid: after fftshift the zero frequency is pixel (centre, centre) (odd size), the
        # highest frequency centre pixels away; 2 x 2 samples per bin over the half plane phi in [0, pi).
        c, n = self.bev.centre, 2
        rho = (np.arange(self.rings * n) + 0.5) * c / (self.rings * n)
        phi = (np.arange(self.sectors * n) + 0.5) * np.pi / (self.sectors * n)
        self._rows = c - rho[:, None] * np.cos(phi)[None]
        self._cols = c - rho[:, None] * np.sin(phi)[None]

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        img = np.sqrt(check_image(image, self.bev) / 255.0) * self._window
        magnitude = np.abs(np.fft.fftshift(np.fft.fft2(img)))  # (size, size), zero frequency at the centre
        samples = map_coordinates(magnitude, [self._rows, self._cols], order=1, mode="nearest")
        polar = np.log1p(samples).reshape(self.rings, 2, self.sectors, 2).mean((1, 3))  # (R, S) over 180 deg
        return ring_spectrum(polar, self.dim)


LATERAL_VIEWS_M = (-8.0, 0.0, 8.0)  # metres to the sensor's left (+) of the views of "bev-fourier-views"


def lateral_view(image: np.ndarray, left_m: float, bev: BEVConfig) -> np.ndarray:
    """The BEV image (size, size) re-centred ``left_m`` metres to the sensor's left (negative: right), float32;
    pixels shifted in from outside the image are 0. Columns grow with -y, so the content ``left_m`` to the
    left (lower columns) moves right by ``left_m / resolution`` columns."""
    img = np.asarray(image, dtype=np.float32)
    k = int(round(left_m / bev.resolution))
    out = np.zeros_like(img)
    if k >= 0:
        out[:, k:] = img[:, : img.shape[1] - k]
    else:
        out[:, :k] = img[:, -k:]
    return out


class BEVFourierViewsEncoder(BEVEncoder):
    """Training-free: ``"bev-fourier"`` of lateral views of the image, concatenated (module docstring)."""

    name = "bev-fourier-views"
    views_m = LATERAL_VIEWS_M
    views = len(LATERAL_VIEWS_M)
    default_dim = 256 * len(LATERAL_VIEWS_M)

    def __init__(self, cfg: DescriptorConfig, bev: BEVConfig | None = None):
        super().__init__(bev)
        if cfg.dim % self.views:
            raise ValueError(f"{self.name} dim {cfg.dim} must be a multiple of its {self.views} views "
                             f"(default {self.default_dim})")
        self.cfg, self.dim = cfg, cfg.dim
        self.view_encoder = BEVFourierEncoder(cfg.model_copy(update={"dim": cfg.dim // self.views}), self.bev)

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        image = check_image(image, self.bev)
        parts = [self.view_encoder.encode_image(lateral_view(image, m, self.bev)) for m in self.views_m]
        return (np.concatenate(parts) / math.sqrt(self.views)).astype(np.float32)


class _CircularConv(nn.Module):
    """3x3 conv, circular padding along sectors (width), zero padding along rings, then BatchNorm + ReLU."""

    def __init__(self, cin: int, cout: int, ring_stride: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, stride=(ring_stride, 1), padding=(1, 0), bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.bn(self.conv(F.pad(x, (1, 1, 0, 0), mode="circular"))))


class PolarBEVNet(nn.Module):
    """BEV image batch (B, size, size) uint8/float in [0, 255] -> (B, dim) L2-normalised descriptors."""

    def __init__(self, dim: int = 256, rings: int = 24, sectors: int = 64, width: int = 32, bev: BEVConfig | None = None):
        super().__init__()
        self.bev, self.rings, self.sectors, self.width, self.dim = bev or BEVConfig(), rings, sectors, width, dim
        self.convs = nn.Sequential(
            _CircularConv(1, 16, 1), _CircularConv(16, 32, 2), _CircularConv(32, width, 2), _CircularConv(width, width, 1)
        )  # (B, width, rings / 4, sectors)
        self.gem_p = nn.Parameter(torch.tensor(3.0))
        self.head = nn.Linear(width * math.ceil(rings / 4), dim)

    def polar(self, images: torch.Tensor, yaw: torch.Tensor | None = None) -> torch.Tensor:
        """(B, H, W) -> (B, 1, rings, sectors) bilinear polar samples in [0, 1]; ``yaw`` (B,) rotates the grid."""
        b = images.shape[0]
        rows, cols = polar_grid(self.bev, self.rings, self.sectors)  # (R, S) for yaw 0
        rows, cols = torch.as_tensor(rows, dtype=torch.float32), torch.as_tensor(cols, dtype=torch.float32)
        if yaw is not None:  # rotate the sample points about the centre pixel
            c = float(self.bev.centre)
            dr, dc = rows - c, cols - c  # = -x/res, -y/res
            cy, sy = torch.cos(yaw)[:, None, None], torch.sin(yaw)[:, None, None]
            rows, cols = c + cy * dr - sy * dc, c + sy * dr + cy * dc
        else:
            rows, cols = rows.expand(b, -1, -1), cols.expand(b, -1, -1)
        scale = 2.0 / (self.bev.size - 1)
        grid = torch.stack([cols * scale - 1, rows * scale - 1], -1).to(images.device)  # (B, R, S, 2) as (x, y)
        img = images.float()[:, None] / 255.0
        return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)

    def forward(self, images: torch.Tensor, yaw: torch.Tensor | None = None) -> torch.Tensor:
        x = self.convs(self.polar(images, yaw))  # (B, C, R', S)
        p = self.gem_p.clamp(1.0, 8.0)
        x = x.clamp_min(1e-6).pow(p).mean(-1).pow(1.0 / p)  # (B, C, R') GeM over sectors: yaw-invariant
        return F.normalize(self.head(x.flatten(1)), dim=-1)


class BEVCNNEncoder(BEVEncoder):
    """The learned ``"bev-cnn"`` encoder (see module docstring); weights from cfg.checkpoint or the shipped file."""

    name = "bev-cnn"

    def __init__(self, cfg: DescriptorConfig, net: PolarBEVNet | None = None):
        if net is None:
            path = Path(cfg.checkpoint) if cfg.checkpoint else BEV_CNN_CHECKPOINT
            net = load_bev_cnn(path)
        super().__init__(net.bev)
        self.cfg, self.net, self.dim, self.device = cfg, net.to(cfg.device).eval(), net.dim, cfg.device
        self.cache_token = str(sum(float(p.double().sum()) for p in net.state_dict().values()))  # sim_keynodes cache key

    def encode_images(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        if images.ndim != 3 or images.shape[1:] != (self.bev.size, self.bev.size):
            raise ValueError(f"BEV images must be (B, {self.bev.size}, {self.bev.size}), got {images.shape}")
        out = []
        with torch.inference_mode():
            for s in range(0, len(images), 256):
                out.append(self.net(torch.from_numpy(images[s : s + 256]).to(self.device)).float().cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.dim), np.float32)


def load_bev_cnn(path: str | Path) -> PolarBEVNet:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"bev-cnn weights not found: {path} (train them with pgat_slam.learning.bev.train_bev_cnn)")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != BEV_CNN_FORMAT:
        raise ValueError(f"{path}: not a bev-cnn weights file ({BEV_CNN_FORMAT} expected)")
    net = PolarBEVNet(**ckpt["arch"], bev=BEVConfig(**ckpt["bev"]))
    net.load_state_dict(ckpt["state_dict"])
    return net.eval()


register_encoder("bev-polar", BEVPolarEncoder, overwrite=True)
register_encoder("bev-fourier", BEVFourierEncoder, overwrite=True)
register_encoder("bev-cnn", BEVCNNEncoder, overwrite=True)
register_encoder("bev-fourier-views", BEVFourierViewsEncoder, overwrite=True)
