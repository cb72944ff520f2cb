"""Bird's-eye-view (BEV) density images: the KITTI BEV data, rasterising clouds, and two BEV encoders.

Image format (that of ``../shared/data/real/kitti_bev``, from BEVPlace): 151 x 151 uint8 centred on the
sensor, 0.4 m pixels (about +-30 m). The cloud is voxelised at 0.4 m; a pixel counts the occupied voxels
of its vertical column, capped at 10, counts <= 1 set to 0 (this removes flat ground), scaled so the
image maximum is 255 (``np.rint``, which reproduces the stored values 26, 51, 76, ...). Row index grows
with -x (sensor forward is up), column index grows with -y (sensor left is left): pixel (r, c) is at
x = (75 - r) * 0.4, y = (75 - c) * 0.4. Checked against the KITTI ground-truth poses: warping frame j
into frame i with this convention overlaps occupied pixels 51-63 % of the time on straights and turns,
the three mirrored conventions 6-44 % (05: frames 100/110, 530/540, 527/543).

Encoders (registered with ``register_encoder`` when this module is imported; ``DescriptorConfig.encoder``
picks them by name). ``encode(points)`` rasterises a LiDAR cloud into the format above, ``encode_image``
takes a stored BEV image, so one encoder serves simulated scans and the KITTI images alike.
- ``"bev-polar"`` (training-free): the square root of the image (pixel / 255) sampled on a polar grid (``num_rings`` rings to the image
  edge x ``num_sectors`` sectors, bilinear, 2 x 2 samples per bin averaged), then per-ring DFT
  magnitudes along the sectors (yaw-invariant, as for the "scancontext" vector), frequency-major, the
  lowest ``dim`` kept, L2-normalised.
- ``"bev-cnn"`` (learned, :class:`PolarBEVNet`, 73 k parameters): the image sampled on a 24 x 64 polar grid, four
  convolutions with circular padding along the sectors (yaw-equivariant up to one sector), GeM pooling
  over the sectors (yaw-invariant), a linear map to ``dim``. Trained by :func:`train_bev_cnn` with an
  InfoNCE loss on simulated scans (positives < 5 m, negatives > 20 m, random yaw). Weights: the
  ``DescriptorConfig.checkpoint`` path, else the shipped ``checkpoints/bev_cnn.pt``.
Keynodes of the KITTI images: :func:`kitti_keynodes` (every ``spacing_m`` of travel, default 5 m: about
440 keynodes on 05, 245 on 06, about 20 per 100 m subgraph, the paper's subgraph size).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from scipy.ndimage import map_coordinates
from torch import nn

from pgat_slam.descriptors import DescriptorConfig, Encoder, check_points, register_encoder
from pgat_slam.keynode_data import KeynodeSequence
from pgat_slam.sim_keynodes import keynode_indices

BEV_CNN_CHECKPOINT = Path(__file__).parent / "checkpoints" / "bev_cnn.pt"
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
def rasterise(points: np.ndarray, cfg: BEVConfig | None = None) -> np.ndarray:
    """BEV density image of a cloud: (N, 3) (or (N, >=3), extra columns ignored) sensor frame -> (size, size) uint8."""
    cfg = cfg or BEVConfig()
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    pts = check_points(pts[:, :3])
    image = np.zeros((cfg.size, cfg.size), np.uint8)
    keys = np.floor(pts / cfg.resolution + 0.5).astype(np.int64)  # voxel (ix, iy, iz), voxel 0 centred on the sensor
    c = cfg.centre
    row, col = c - keys[:, 0], c - keys[:, 1]
    inside = (row >= 0) & (row < cfg.size) & (col >= 0) & (col < cfg.size)
    if not inside.any():
        return image
    pixel = row[inside] * cfg.size + col[inside]
    iz = keys[inside, 2] - keys[inside, 2].min()
    voxel = np.unique(pixel * (int(iz.max()) + 1) + iz)  # one entry per occupied voxel
    counts = np.bincount(voxel // (int(iz.max()) + 1), minlength=cfg.size * cfg.size)
    counts = np.minimum(counts, cfg.max_count)
    counts[counts <= cfg.min_count] = 0
    if counts.max() > 0:
        image = np.rint(counts * (255.0 / counts.max())).astype(np.uint8).reshape(cfg.size, cfg.size)
    return image


def check_image(image: np.ndarray, cfg: BEVConfig) -> np.ndarray:
    img = np.asarray(image)
    if img.shape != (cfg.size, cfg.size):
        raise ValueError(f"BEV image must be ({cfg.size}, {cfg.size}), got {img.shape}")
    return img


def load_kitti_bev(seq_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI BEV folder (imgs/NNNNNN.png, pose.txt) -> images (N,151,151) uint8, poses (N,4,4) T_world_lidar."""
    from PIL import Image

    seq_dir = Path(seq_dir)
    pose_file, img_dir = seq_dir / "pose.txt", seq_dir / "imgs"
    if not pose_file.is_file() or not img_dir.is_dir():
        raise FileNotFoundError(f"{seq_dir}: not a KITTI BEV folder (needs pose.txt and imgs/)")
    rows = np.loadtxt(pose_file, ndmin=2)
    if rows.shape[1] != 12:
        raise ValueError(f"{pose_file}: expected 12 numbers per line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    files = sorted(img_dir.glob("*.png"))
    if len(files) != len(poses):
        raise ValueError(f"{seq_dir}: {len(files)} images but {len(poses)} poses")
    images = np.stack([np.asarray(Image.open(f).convert("L")) for f in files])
    return images, poses


def kitti_keynodes(
    seq_dir: str | Path, encoder: BEVEncoder, spacing_m: float = 5.0, name: str | None = None
) -> KeynodeSequence:
    """Keynodes of a KITTI BEV sequence every ``spacing_m`` of travel: GT positions, BEV descriptors."""
    images, poses = load_kitti_bev(seq_dir)
    idx = keynode_indices(poses, spacing_m)
    desc = encoder.encode_images(images[idx])
    name = name or f"kitti-{Path(seq_dir).name}"
    return KeynodeSequence(name, poses[idx, :3, 3], desc, idx / 10.0, run_id=name)  # KITTI scans at 10 Hz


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


class BEVPolarEncoder(BEVEncoder):
    """Training-free: polar resampling of the BEV image, per-ring DFT magnitudes (see module docstring)."""

    name = "bev-polar"

    def __init__(self, cfg: DescriptorConfig, bev: BEVConfig | None = None):
        super().__init__(bev)
        self.cfg, self.dim = cfg, cfg.dim
        self.rings, self.sectors = cfg.num_rings, cfg.num_sectors
        if self.dim > self.rings * (self.sectors // 2 + 1):
            raise ValueError(f"bev-polar dim {self.dim} > num_rings * (num_sectors // 2 + 1) Fourier magnitudes")
        self._rows, self._cols = polar_grid(self.bev, self.rings, self.sectors, samples=2)

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        img = np.sqrt(check_image(image, self.bev) / 255.0)  # compress the density scale (AR@1 +2-4 points on KITTI)
        samples = map_coordinates(img, [self._rows, self._cols], order=1, mode="constant", cval=0.0)
        polar = samples.reshape(self.rings, 2, self.sectors, 2).mean((1, 3))  # (R, S)
        return ring_spectrum(polar, self.dim)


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


def save_bev_cnn(path: Path, net: PolarBEVNet, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arch = {"dim": net.dim, "rings": net.rings, "sectors": net.sectors, "width": net.width}
    torch.save({"format": BEV_CNN_FORMAT, "arch": arch, "bev": net.bev.model_dump(), "state_dict": net.state_dict(), "meta": meta}, path)


def load_bev_cnn(path: str | Path) -> PolarBEVNet:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"bev-cnn weights not found: {path} (train them with pgat_slam.bev.train_bev_cnn)")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != BEV_CNN_FORMAT:
        raise ValueError(f"{path}: not a bev-cnn weights file ({BEV_CNN_FORMAT} expected)")
    net = PolarBEVNet(**ckpt["arch"], bev=BEVConfig(**ckpt["bev"]))
    net.load_state_dict(ckpt["state_dict"])
    return net.eval()


register_encoder("bev-polar", BEVPolarEncoder, overwrite=True)
register_encoder("bev-cnn", BEVCNNEncoder, overwrite=True)


# -- training the CNN --------------------------------------------------------------------------------
class BEVTrainConfig(BaseModel):
    """Contrastive training of the bev-cnn encoder on BEV images with known positions."""

    model_config = ConfigDict(extra="forbid")

    steps: int = Field(400, ge=1, description="optimiser steps")
    batch_size: int = Field(48, ge=2, description="anchor-positive pairs per step")
    lr: float = Field(1e-3, gt=0, description="Adam learning rate (cosine decay to 0)")
    pos_radius: float = Field(5.0, gt=0, description="metres; closer images are positives")
    neg_radius: float = Field(20.0, gt=0, description="metres; farther images are negatives, between: ignored")
    temperature: float = Field(0.07, gt=0, description="InfoNCE temperature on cosine similarities")
    seed: int = Field(0, description="seed of sampling, augmentation and initialisation")


def simulated_bev_dataset(
    seeds: list[int], sessions: list[int], spacing_m: float = 4.0, base=None, cache_dir: Path | None = None
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """BEV images of simulated scans every ``spacing_m`` (ground truth, no drift), per (seed, session):
    (name, images (N,H,W) uint8, positions (N,3)). Worlds are separated by ``sim_keynodes.WORLD_OFFSET_M``
    as in ``simulated_sessions``; each session is cached as npz.
    """
    import hashlib

    from pgat_slam.sim_keynodes import WORLD_OFFSET_M, DriftConfig, SimKeynodeConfig, keynode_scans
    from pgat_slam.simulation import SimulationConfig

    base = base or SimulationConfig()
    cfg = SimKeynodeConfig(spacing_m=spacing_m, drift=DriftConfig(enabled=False))
    out = []
    for seed in seeds:
        for session in sessions:
            sim = base.model_copy(update={"seed": seed, "session": session})
            key = hashlib.sha1((sim.model_dump_json() + cfg.model_dump_json() + BEVConfig().model_dump_json()).encode()).hexdigest()[:12]
            path = None if cache_dir is None else Path(cache_dir) / f"bev-seed{seed}-session{session}-{key}.npz"
            if path is not None and path.is_file():
                with np.load(path) as z:
                    img, pos = z["images"], z["positions"]
            else:
                _, poses, scans = keynode_scans(sim, cfg)
                img, pos = np.stack([rasterise(p) for p in scans]), poses[:, :3, 3]
                if path is not None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    np.savez_compressed(path, images=img, positions=pos)
            out.append((f"sim-seed{seed}-session{session}-variant{sim.route.variant}", img, pos + [seed * WORLD_OFFSET_M, 0.0, 0.0]))
    return out


def train_bev_cnn(
    images: np.ndarray, positions: np.ndarray, cfg: BEVTrainConfig | None = None, net: PolarBEVNet | None = None,
    log_every: int = 50,
) -> tuple[PolarBEVNet, list[float]]:
    """Train on images (N,H,W) uint8 at positions (N,3) (one world frame; other worlds far apart).

    Each step: B anchors, one random positive each (< pos_radius); InfoNCE over the 2B images of the
    batch, where only images >= neg_radius away count as negatives; every image rotated by a random yaw.
    Returns the net (eval mode) and the loss per step.
    """
    from scipy.spatial import cKDTree

    cfg = cfg or BEVTrainConfig()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = net or PolarBEVNet()
    tree = cKDTree(positions)
    neighbours = tree.query_ball_point(positions, cfg.pos_radius)
    anchors = np.array([i for i, nb in enumerate(neighbours) if len(nb) > 1])
    if len(anchors) < cfg.batch_size:
        raise ValueError(f"only {len(anchors)} images have a positive within {cfg.pos_radius} m; need {cfg.batch_size}")
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    losses, t0 = [], time.perf_counter()
    net.train()
    for step in range(cfg.steps):
        a = rng.choice(anchors, cfg.batch_size, replace=False)
        p = np.array([rng.choice([j for j in neighbours[i] if j != i]) for i in a])
        ids = np.concatenate([a, p])  # (2B,)
        yaw = torch.from_numpy(rng.uniform(-np.pi, np.pi, len(ids))).float()
        z = net(torch.from_numpy(images[ids]), yaw)  # (2B, D)
        d = np.linalg.norm(positions[ids][:, None] - positions[ids][None], axis=-1)  # (2B, 2B)
        b = cfg.batch_size
        target = np.concatenate([np.arange(b, 2 * b), np.arange(b)])  # each image's partner
        allowed = torch.from_numpy(d >= cfg.neg_radius)
        allowed[torch.arange(2 * b), torch.from_numpy(target)] = True
        logits = (z @ z.T / cfg.temperature).masked_fill(~allowed, float("-inf"))
        loss = F.cross_entropy(logits, torch.from_numpy(target))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if log_every and (step + 1) % log_every == 0:
            print(f"bev-cnn step {step + 1}/{cfg.steps} loss {np.mean(losses[-log_every:]):.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return net.eval(), losses
