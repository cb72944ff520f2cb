"""``python -m benchmarks.ddp_training``: P-GAT training samples/s with 1 and 2 CPU processes (DDP, gloo).

The same tiny synthetic dataset, model and pairs per epoch for both; with 2 processes each trains on half of
every epoch's pairs (``pgat_slam.training.train`` under ``torch.distributed``, launched here with
``torch.multiprocessing.spawn`` as torchrun would: WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR/PORT), one torch
thread per process. samples/s = subgraph pairs trained per second of wall time, the first epoch (warm-up)
excluded. The machine's core count bounds the speed-up; the report names it. ``run_training`` is also what
tests/test_ddp.py runs to check that both ranks end with identical weights and the single-process loss.
Outputs in OUT: ddp_training.json and ddp_training.md.
"""

from __future__ import annotations

import json
import os
import socket
import tempfile
import time
from pathlib import Path

import numpy as np
import typer
from rich.console import Console

console = Console(stderr=True)
DIM = 16


def _learning():
    """The learning modules (keynode_data, training), in pgat_slam.learning since the layout of issue 11."""
    from pgat_slam.learning import keynode_data, training
    return keynode_data, training


def tiny_setup(epochs: int, pairs_per_epoch: int, batch_size: int, checkpoint: Path):
    """The dataset and configs every process builds identically: (runs, model config, train config)."""
    from pgat_slam.place.model import PGATConfig

    keynode_data, training = _learning()
    make_synthetic_runs, TrainConfig = keynode_data.make_synthetic_runs, training.TrainConfig

    runs = make_synthetic_runs(num_runs=3, length_m=800.0, descriptor_dim=DIM, seed=0)
    model = PGATConfig(descriptor_dim=DIM, hidden_dim=32, num_layers=2, num_heads=2, pos_mlp_hidden=[16, 32])
    train = TrainConfig(epochs=epochs, pairs_per_epoch=pairs_per_epoch, batch_size=batch_size, lr=3e-3,
                        yaw_augmentation=False, val_fraction=0.0, selection="last", checkpoint=checkpoint,
                        device="cpu")  # no validation data: the last epoch is the model
    return runs, model, train


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, spec: dict) -> None:
    """One process: train, then write its final weights, history and timing to spec['out']/rank<r>.pt."""
    import torch

    _, training = _learning()
    torch.set_num_threads(1)
    if world > 1:
        os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                          LOCAL_RANK=str(rank))
    out = Path(spec["out"])
    runs, model_cfg, train_cfg = tiny_setup(spec["epochs"], spec["pairs_per_epoch"], spec["batch_size"] // world,
                                            out / "pgat.pt")
    made = []  # the model train() builds: its weights after training are what the ranks must agree on

    class Recorded(training.PGAT):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    training.PGAT = Recorded
    t0 = time.perf_counter()
    history = training.train(runs, model_cfg, train_cfg, progress=False)
    torch.save({"state": {k: v.detach().clone() for k, v in made[0].state_dict().items()}, "history": history.as_dict(),
                "seconds": time.perf_counter() - t0}, out / f"rank{rank}.pt")


def run_training(world: int, epochs: int = 4, pairs_per_epoch: int = 128, batch_size: int = 64,
                 out: Path | None = None) -> list[dict]:
    """Train with ``world`` processes (batch_size is the global batch: each rank takes batch_size / world);
    returns each rank's {"state", "history", "seconds"}."""
    import torch
    import torch.multiprocessing as mp

    if batch_size % world or pairs_per_epoch % world:
        raise ValueError(f"batch_size {batch_size} and pairs_per_epoch {pairs_per_epoch} must divide by {world}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(out or tmp)
        spec = {"out": str(folder), "epochs": epochs, "pairs_per_epoch": pairs_per_epoch, "batch_size": batch_size}
        if world == 1:
            _worker(0, 1, 0, spec)
        else:
            mp.spawn(_worker, args=(world, _free_port(), spec), nprocs=world, join=True)
        return [torch.load(folder / f"rank{r}.pt", weights_only=False) for r in range(world)]


def samples_per_s(result: list[dict], pairs_per_epoch: int) -> float:
    seconds = result[0]["history"]["seconds"][1:] or result[0]["history"]["seconds"]
    return pairs_per_epoch / float(np.mean(seconds))


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main(
    out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder"),
    epochs: int = typer.Option(4, min=2, help="epochs (the first is not timed)"),
    pairs: int = typer.Option(512, min=2, help="pairs per epoch"),
    batch: int = typer.Option(64, min=2, help="global batch (pairs per step over all processes)"),
) -> None:
    """Samples/s of P-GAT training with 1 and 2 CPU processes, and the loss of each."""
    from benchmarks.common import machine_info
    from pgat_slam.io.poses import write_json_atomic, write_text_atomic

    rows = []
    for world in (1, 2):
        r = run_training(world, epochs, pairs, batch)
        rows.append({"processes": world, "samples_per_s": samples_per_s(r, pairs),
                     "final_loss": r[0]["history"]["train_loss"][-1],
                     "epoch_seconds": r[0]["history"]["seconds"]})
        console.print(f"{world} process(es): {rows[-1]['samples_per_s']:.0f} samples/s, final loss "
                      f"{rows[-1]['final_loss']:.5f}", highlight=False)
    m = machine_info()
    report = {"machine": m, "epochs": epochs, "pairs_per_epoch": pairs, "global_batch": batch, "rows": rows,
              "speedup_2_vs_1": rows[1]["samples_per_s"] / rows[0]["samples_per_s"]}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "ddp_training.json", report)
    md = ["# P-GAT training across processes (DDP, gloo, CPU)", "",
          f"{m['date']}; {m['cpu']}, {m['logical_cores']} logical cores, load average at start "
          f"{', '.join(map(str, m['load_average_1_5_15']))}; commit {m['git_commit']}. {pairs} pairs per epoch, "
          f"global batch {batch}, {epochs} epochs (the first not timed), one torch thread per process.", "",
          "| processes | samples/s | final train loss |", "|---|---|---|"]
    md += [f"| {r['processes']} | {r['samples_per_s']:.0f} | {r['final_loss']:.5f} |" for r in rows]
    md += ["", f"2 processes / 1 process: {report['speedup_2_vs_1']:.2f}x.", ""]
    write_text_atomic(out / "ddp_training.md", "\n".join(md))
    console.print(f"2 vs 1 process: {report['speedup_2_vs_1']:.2f}x; wrote {out / 'ddp_training.md'}", highlight=False)


if __name__ == "__main__":
    app()
