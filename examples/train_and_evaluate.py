"""Train P-GAT on your own keynode sequences and evaluate it against the base descriptor.

    python examples/train_and_evaluate.py [--quick]

Here the "own sequences" are simulated sessions (tiny worlds, so it runs in a few minutes on a CPU);
with real data, build `KeynodeSequence(name, positions (n, 3) metres, descriptors (n, E))` per run,
or save them with `pgat_slam.learning.keynode_data.save_npz` and pass the file to `pgat-slam train --data`.
"""

import sys
from pathlib import Path

from pgat_slam.place.descriptors import make_encoder
from pgat_slam.learning.settings import LearningConfig, TrainConfig
from pgat_slam.learning.sim_keynodes import SimKeynodeConfig, simulated_sessions
from pgat_slam.simulation import SimulationConfig
from pipelines.evaluate import eval_command
from pipelines.train import train_command

OUT = Path("results/examples/pgat")


def main(quick: bool = False) -> dict:
    encoder = make_encoder()  # the built-in Scan Context encoder (256-d); any Encoder works
    keynodes = SimKeynodeConfig(spacing_m=5.0)
    base = SimulationConfig.tiny()
    train_runs = simulated_sessions([1, 2] if quick else [1, 2, 3, 4], range(2), range(1), encoder, keynodes,
                                    OUT / "cache", base, progress=True)
    test_runs = simulated_sessions([9], range(2), range(1), encoder, keynodes, OUT / "cache", base, progress=True)

    settings = LearningConfig()  # the `pgat-slam train` recipe, shortened
    settings.data.encoder = encoder.name
    settings.train = TrainConfig(epochs=2 if quick else 10, pairs_per_epoch=256 if quick else 1024, batch_size=32,
                                 max_travel=60.0, threads=1)
    train_command(OUT / "pgat_tiny.pt", settings, sequences=train_runs)
    report = eval_command(OUT / "pgat_tiny.pt", OUT / "eval", sequences=test_runs, protocol="multi-session")
    print({k: report[k] for k in report if k in ("base", "pgat")})
    return report


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
