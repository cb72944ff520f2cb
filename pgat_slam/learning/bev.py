"""The learning side of the BEV encoders: the KITTI BEV data, its keynodes, simulated BEV images, and
training the ``"bev-cnn"`` encoder (the encoders themselves: :mod:`pgat_slam.place.bev_encoders`).

Keynodes of the KITTI images: :func:`kitti_keynodes` (every ``spacing_m`` of travel, default 5 m: about 20
per 100 m subgraph, the paper's subgraph size; the keynode counts of 05 and 06 are in docs/results/kitti_bev.md).
``train_bev_cnn`` trains :class:`~pgat_slam.place.bev_encoders.PolarBEVNet` with an InfoNCE loss on simulated
scans (positives < 5 m, negatives > 20 m, random yaw).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field

from pgat_slam.place.bev_encoders import BEV_CNN_FORMAT, BEVConfig, BEVEncoder, PolarBEVNet, rasterise
from pgat_slam.learning.keynode_data import KeynodeSequence
from pgat_slam.learning.sim_keynodes import DriftConfig, drift_error, keynode_indices
from pgat_slam.io.poses import read_poses

def load_kitti_bev(seq_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI BEV folder (imgs/NNNNNN.png, pose.txt) -> images (N,151,151) uint8, poses (N,4,4) T_world_lidar."""
    from PIL import Image

    seq_dir = Path(seq_dir)
    pose_file, img_dir = seq_dir / "pose.txt", seq_dir / "imgs"
    if not pose_file.is_file() or not img_dir.is_dir():
        raise FileNotFoundError(f"{seq_dir}: not a KITTI BEV folder (needs pose.txt and imgs/)")
    poses, _ = read_poses(pose_file, fmt="kitti")  # (N, 4, 4)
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


class KittiAugmentConfig(BaseModel):
    """How one KITTI BEV sequence is multiplied into several training runs (each a different keynode draw)."""

    model_config = ConfigDict(extra="forbid")

    copies: int = Field(8, ge=1, description="runs drawn from each sequence")
    spacing_m: float = Field(5.0, gt=0, description="mean travel between keynodes, metres (the evaluation's)")
    spacing_jitter: float = Field(0.3, ge=0, lt=1, description="each run's spacing is spacing_m x U(1 - j, 1 + j)")
    drop_rate: float = Field(0.1, ge=0, lt=1, description="share of keynodes dropped at random (the first kept)")
    drift: DriftConfig = Field(default_factory=DriftConfig, description="odometry-like position error per run")
    val_copies: int = Field(0, ge=0, description="further runs per sequence drawn as the evaluation draws keynodes "
                            "(spacing_m exactly, a random offset, no drops, no drift), listed after every augmented run")
    seed: int = Field(0, description="seed of spacings, offsets, drops and drift")


def kitti_training_runs(
    seq_dirs: list[str | Path], encoder: BEVEncoder, cfg: KittiAugmentConfig | None = None
) -> list[KeynodeSequence]:
    """Augmented keynode runs of KITTI BEV sequences: per sequence ``cfg.copies`` runs, each with its own
    spacing, random offset in [0, spacing), random drops and smooth drift of the positions (every frame can
    be a keynode). Yaw augmentation happens in training. Every frame is encoded once per sequence.

    Then ``cfg.val_copies`` runs per sequence drawn like the evaluation's keynodes (every ``spacing_m`` from
    a random offset, ground-truth positions), all after the augmented ones, so that holding out the last
    runs validates on the protocol the model is tested with: the augmentations misalign the neighbours that
    the aligned context compares, and dropped keynodes thin out the revisits a held-out copy can score."""
    cfg = cfg or KittiAugmentConfig()
    runs, clean = [], []
    for k, seq_dir in enumerate(seq_dirs):
        images, poses = load_kitti_bev(seq_dir)
        desc = encoder.encode_images(images)  # (N, E), every frame
        rng = np.random.default_rng([cfg.seed, k])
        for c in range(cfg.copies):
            spacing = cfg.spacing_m * rng.uniform(1 - cfg.spacing_jitter, 1 + cfg.spacing_jitter)
            idx = keynode_indices(poses, spacing, rng.uniform(0, spacing))
            keep = rng.random(len(idx)) >= cfg.drop_rate
            keep[0] = True
            idx = idx[keep]
            pos = poses[idx, :3, 3]
            travel = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
            pos = pos + drift_error(travel, cfg.drift, rng)
            name = f"kitti-{Path(seq_dir).name}-aug{c}"
            runs.append(KeynodeSequence(name, pos, desc[idx], idx / 10.0, run_id=name))
        for c in range(cfg.val_copies):
            idx = keynode_indices(poses, cfg.spacing_m, rng.uniform(0, cfg.spacing_m))
            name = f"kitti-{Path(seq_dir).name}-val{c}"
            clean.append(KeynodeSequence(name, poses[idx, :3, 3], desc[idx], idx / 10.0, run_id=name))
    return runs + clean


def save_bev_cnn(path: Path, net: PolarBEVNet, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arch = {"dim": net.dim, "rings": net.rings, "sectors": net.sectors, "width": net.width}
    torch.save({"format": BEV_CNN_FORMAT, "arch": arch, "bev": net.bev.model_dump(), "state_dict": net.state_dict(), "meta": meta}, path)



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

    from pgat_slam.learning.sim_keynodes import WORLD_OFFSET_M, DriftConfig, SimKeynodeConfig, keynode_scans, sequence_name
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
            out.append((sequence_name(sim), img, pos + [seed * WORLD_OFFSET_M, 0.0, 0.0]))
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
