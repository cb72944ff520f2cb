"""``python -m benchmarks.backend_scaling``: what one keynode costs the loop-closing back end as the map grows.

A long run's time per scan must not grow with the map. Its odometry share depends on the place (how much
structure lies within range), not on the map size (README, long run); this measures the back end's parts
that could grow with the map, on a synthetic drive that keeps revisiting places, so that their growth is
seen in seconds instead of a 5 km run:

- ``closer``: ``LoopCloser.add_keynode`` with the default (descriptor) detector: Scan Context of the cloud,
  the consistency checker's odometry chain, the database, the FAISS search over every old keynode and the
  Scan Context re-ranking, and the first step of verifying what it proposes (clouds of 60 points, fewer than
  ``verification.min_points``: rejected once prepared; registration costs the same at any map size);
- ``pcm``: offering a closure to the consistency checker (pairwise tests against the committed closures);
- ``graph``: ``PoseGraph.add_keynode`` (iSAM2 update and estimate) and, at a revisit, a closure added to
  the graph and the optimised poses handed back to the loop closer, as ``pipelines.slam.BackEnd`` does.

The drive: a keynode every 10 m on a 100 m street grid (turns at intersections, the same places again and
again); a keynode within 3 m of one at least 30 keynodes older gets a closure from the true relative pose
(a stress test: far more closures than a real run). Reported: median CPU ms per keynode of each part over
the keynodes around each checkpoint (``--at``), and the ratio of the last checkpoint to the first.
Outputs in OUT: backend_scaling.json and .md.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import typer
from rich.console import Console

from benchmarks.common import machine_info

console = Console(stderr=True)
SPACING_M, BLOCK_M, REVISIT_M, MIN_GAP = 10.0, 100.0, 3.0, 30
PARTS = ("closer", "pcm", "graph")


def grid_drive(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) poses of a drive on a 100 m street grid, a keynode every 10 m, heading along the street."""
    rng = np.random.default_rng(seed)
    headings = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.float64)
    h, xy = 0, np.zeros(2)
    per_block = round(BLOCK_M / SPACING_M)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        if k and k % per_block == 0:
            h = (h + rng.choice([0, 1, 3])) % 4
        yaw = np.arctan2(headings[h][1], headings[h][0])
        poses[k, :2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        poses[k, :2, 3] = xy
        xy = xy + SPACING_M * headings[h]
    return poses


def measure(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """CPU seconds per keynode of each part (PARTS), (n,) each, and the closures added."""
    from pgat_slam.config import Config
    from pgat_slam.verification.consistency import Closure
    from pgat_slam.graph import PoseGraph
    from pgat_slam.loop_closer import LoopCloser
    from pgat_slam.types import LoopClosure, Verification

    cfg = Config()
    closer, graph = LoopCloser(cfg), PoseGraph(cfg.graph)
    poses = grid_drive(n, seed)
    rng = np.random.default_rng(seed)
    cost = {p: np.zeros(n) for p in PARTS}
    closures = 0
    for k in range(n):
        cloud = rng.uniform(-20, 20, (60, 3))  # (60, 3): below verification.min_points, so a candidate is rejected
        # after its clouds are prepared, and what is timed is the map-dependent bookkeeping
        descriptor = rng.standard_normal(cfg.descriptor.dim).astype(np.float32)
        c0 = time.process_time()
        closer.add_keynode(k, poses[k], cloud, float(k), descriptor / np.linalg.norm(descriptor))
        c1 = time.process_time()
        graph.add_keynode(k, poses[k])
        c2 = time.process_time()
        cost["closer"][k], cost["graph"][k] = c1 - c0, c2 - c1
        d = np.linalg.norm(poses[: max(k - MIN_GAP, 0), :2, 3] - poses[k, :2, 3], axis=1)
        if len(d) and d.min() < REVISIT_M:
            m = int(np.argmin(d))
            T = np.linalg.inv(poses[m]) @ poses[k]
            v = Verification(True, "accepted", T, 0.9, 0.05, 0.9)
            closure = LoopClosure(k, m, T, np.eye(6) * 100.0, 1.0, "descriptor", v)
            c0 = time.process_time()
            status, committed = closer.consistency.add(Closure(closures, k, m, T))
            c1 = time.process_time()
            if committed:
                graph.add_loop_closures([closure])
                closer.update_poses(graph.poses())
            c2 = time.process_time()
            cost["pcm"][k], cost["graph"][k] = c1 - c0, cost["graph"][k] + c2 - c1
            closures += 1
    cost["closures"] = np.array([closures])
    return cost


def run(out: Path, at: list[int], window: int, seed: int = 0) -> dict:
    from pgat_slam.io.poses import write_json_atomic, write_text_atomic

    machine = machine_info()
    n = max(at) + window // 2
    cost = measure(n, seed)
    rows = []
    for a in at:
        lo, hi = max(a - window // 2, 0), min(a + window // 2, n)
        rows.append({"keynodes": a, **{p: float(np.median(cost[p][lo:hi])) * 1e3 for p in PARTS},
                     "total": float(np.median(sum(cost[p][lo:hi] for p in PARTS))) * 1e3,
                     "mean_total": float(np.mean(sum(cost[p][lo:hi] for p in PARTS))) * 1e3})
    ratio = rows[-1]["total"] / rows[0]["total"]
    report = {"machine": machine, "at": at, "window": window, "closures": int(cost["closures"][0]), "rows": rows,
              "last_over_first": ratio}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "backend_scaling.json", report)
    write_text_atomic(out / "backend_scaling.md", to_markdown(report))
    return report


def to_markdown(r: dict) -> str:
    m = r["machine"]
    head = "| keynodes in the map | " + " | ".join(f"{p} [ms]" for p in PARTS) + " | total, median [ms] | mean [ms] |"
    lines = [f"| {x['keynodes']} | " + " | ".join(f"{x[p]:.2f}" for p in PARTS) + f" | {x['total']:.2f} | "
             f"{x['mean_total']:.2f} |" for x in r["rows"]]
    return "\n".join([
        "# Back end per keynode versus map size", "",
        f"{m['date']}; {m['cpu']}, load average at start {', '.join(map(str, m['load_average_1_5_15']))}; commit "
        f"{m['git_commit']}. Synthetic grid drive (a keynode every {SPACING_M:g} m, {r['closures']} closures); CPU ms "
        f"per keynode, median over the {r['window']} keynodes around each size.", "",
        head, "|" + "---|" * (len(PARTS) + 3), *lines, "",
        f"last / first (median total): {r['last_over_first']:.2f}x", ""])


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main(
    out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder"),
    at: str = typer.Option("100,1000", help="comma-separated map sizes (keynodes) to report"),
    window: int = typer.Option(40, min=2, help="keynodes around each size whose median is reported"),
) -> None:
    """Per-keynode cost of the loop-closing back end at several map sizes, in one run."""
    try:
        sizes = sorted({int(s) for s in at.split(",")})
    except ValueError:
        console.print(f"[bold red]error:[/] --at must be comma-separated integers, got '{at}'", highlight=False)
        raise typer.Exit(code=2)
    if sizes[0] < window:
        console.print(f"[bold red]error:[/] the smallest --at size ({sizes[0]}) must be at least --window ({window})",
                      highlight=False)
        raise typer.Exit(code=2)
    r = run(out, sizes, window)
    console.print(to_markdown(r), highlight=False)
    console.print(f"wrote {out / 'backend_scaling.md'}", highlight=False)


if __name__ == "__main__":
    app()
