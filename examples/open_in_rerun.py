"""Run a sequence and look at it in the Rerun viewer: trajectories, loop edges, P-GAT attention.

    python examples/open_in_rerun.py [SEQUENCE_DIR] [--spawn]

Without --spawn the recording is saved to results/examples/rerun/recording.rrd; open it later with
`rerun results/examples/rerun/recording.rrd`. The viewer opens on a 3-D world view (scans,
reference / odometry / optimised trajectories, keynodes, accepted loop edges in green, rejected in
red, the last P-GAT decision's subgraphs with their strongest intra (grey) and inter (blue) attention
edges), a graph view of the two subgraphs, the similarity matrix, and the best probability over time.
"""

import sys
from pathlib import Path

from pgat_slam import open_sequence
from pgat_slam.simulation import SimulationConfig
from pipelines.demo import demo_config, demo_detectors, simulated_sequence
from pipelines.run import run_sequence

OUT = Path("results/examples/rerun")


def main(sequence: Path | None = None, spawn: bool = False) -> dict:
    sim = SimulationConfig.tiny()
    path = sequence or simulated_sequence(sim)
    cfg = demo_config(sim)
    metrics = run_sequence(open_sequence(path), OUT, cfg, demo_detectors(), overwrite=True,
                           rrd=OUT / "recording.rrd", spawn_viewer=spawn)
    print(f"recording: {OUT / 'recording.rrd'}   (rerun {OUT / 'recording.rrd'})")
    return metrics


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(Path(args[0]) if args else None, spawn="--spawn" in sys.argv)
