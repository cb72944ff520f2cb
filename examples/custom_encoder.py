"""Bring your own global descriptor: a torch module, or descriptors you computed elsewhere.

    python examples/custom_encoder.py [SEQUENCE_DIR]      (default: the tiny simulated world)

1. Wrap any torch module as an Encoder (`TorchEncoder`), register it by name, select it in the config.
2. Or pass a precomputed descriptor with each keynode: `LoopCloser.add_keynode(..., descriptor=d)`.
Either way retrieval, P-GAT (when trained on that encoder) and verification are unchanged.
"""

import sys
from pathlib import Path

import numpy as np
import torch

from pgat_slam import Config, LoopCloser, TorchEncoder, open_sequence, register_encoder
from pgat_slam.simulation import SimulationConfig, simulate

DIM = 64


class OccupancyNet(torch.nn.Module):
    """A toy encoder: a 32 x 32 bird's-eye occupancy image -> conv -> global mean -> DIM (untrained)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Sequential(torch.nn.Conv2d(1, 16, 3, padding=1), torch.nn.ReLU(),
                                        torch.nn.Conv2d(16, DIM, 3, padding=1))

    def forward(self, bev):  # (B, 1, 32, 32) -> (B, DIM)
        return self.conv(bev).mean(dim=(2, 3))


def bev_image(points: np.ndarray) -> torch.Tensor:
    """(N, 3) sensor-frame points -> (1, 32, 32) occupancy over +-40 m."""
    ij = np.floor((points[:, :2] + 40.0) / 2.5).astype(int)
    ij = ij[(ij >= 0).all(1) & (ij < 32).all(1)]
    img = np.zeros((32, 32), np.float32)
    img[ij[:, 0], ij[:, 1]] = 1.0
    return torch.from_numpy(img)[None]


def main(sequence_dir: Path) -> dict:
    register_encoder("occupancy-net", lambda cfg: TorchEncoder(OccupancyNet(), bev_image, DIM, "occupancy-net"),
                     overwrite=True)
    config = Config()
    config.descriptor.encoder, config.descriptor.dim = "occupancy-net", DIM
    config.detector.name = "descriptor"
    with_module = LoopCloser(config)

    # The same through precomputed descriptors: here computed by the module ourselves, one per keynode.
    precomputed = LoopCloser(config)
    net = OccupancyNet().eval()

    seq = open_sequence(sequence_dir)
    for k, i in enumerate(range(0, len(seq), 8)):  # every 8th scan as a keynode, at its reference pose
        points, _ = seq[i]
        with_module.add_keynode(k, seq.gt_poses[i], points)
        with torch.no_grad():
            d = net(bev_image(points)[None])[0].numpy()
        precomputed.add_keynode(k, seq.gt_poses[i], points, descriptor=d / np.linalg.norm(d))
    a = np.stack(with_module.db.descriptors)
    b = np.stack(precomputed.db.descriptors)
    print(f"{len(a)} keynodes with {DIM}-d descriptors; module and precomputed agree: {np.allclose(a, b, atol=1e-5)}")
    return {"module": a, "precomputed": b}


if __name__ == "__main__":
    if len(sys.argv) > 1:
        path = Path(sys.argv[1])
    else:
        path = Path("results/examples/tiny")
        if not (path / "pgat_sim.json").exists():
            simulate(path, SimulationConfig.tiny(), overwrite=True)
    main(path)
