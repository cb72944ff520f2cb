"""``python -m benchmarks.robustness``: how much do false loop factors hurt each back-end variant?

One pipeline run (odometry + descriptor detector + ICP verification) records the keynode chain and the
closures that passed verification. Then, for each back-end variant, the same keynodes and closures are
replayed into a fresh iSAM2 pose graph in their live order, once as they are ("clean") and once with
``fraction x (number of true closures)`` wrong loop factors added: random keynode pairs more than
``min_separation`` m apart in the reference, each claiming a plausible small relative pose (as a
perceptual alias that slipped through verification would). Variants:
    robust+gnc   Huber loop factors in iSAM2 and the final GNC pass (the default configuration)
    robust       Huber loop factors, no GNC
    plain        Gaussian loop factors, no GNC
Reported per variant: injected, rejected by GNC (and how many of them were injected), injected factors
that survived, ATE clean, ATE with injection, their ratio. Outputs: OUT/robustness.json and .md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pgat_slam.config import Config, SimulationConfig
from pgat_slam.graph import GraphConfig, PoseGraph
from pgat_slam.metrics import trajectory_metrics
from pgat_slam.io.poses import write_json_atomic, write_text_atomic
from pgat_slam.types import LoopClosure, Verification
from pipelines.slam import FrontEnd

VARIANTS = {
    "robust+gnc": {"robust_kernel": "huber", "gnc": True},
    "robust": {"robust_kernel": "huber", "gnc": False},
    "plain": {"robust_kernel": "none", "gnc": False},
}
INJECTED = "injected"  # the ``detector`` of injected closures


@dataclass
class Recording:
    """What one pipeline run leaves for the back end: per-scan odometry, keynodes and verified closures."""

    front: FrontEnd
    reference: np.ndarray  # (N, 4, 4) reference pose per scan
    closures: list[LoopClosure]  # accepted by verification, in the order they were found
    true_radius: float = 5.0  # m; a closure is true when the reference puts its keynodes this close

    @property
    def keynode_reference(self) -> np.ndarray:  # (K, 3)
        return self.reference[self.front.keynode_scans][:, :3, 3]

    def is_true(self, c: LoopClosure) -> bool:
        pos = self.keynode_reference
        return bool(np.linalg.norm(pos[c.query_id] - pos[c.match_id]) <= self.true_radius)


def record(sequence: Path, config: Config, max_scans: int | None = None, progress: bool = True) -> Recording:
    """Run odometry and the descriptor detector over a sequence (no outputs written)."""
    from pgat_slam.io.datasets import open_sequence
    from pipelines.slam import SlamPipeline

    seq = open_sequence(sequence)
    if seq.gt_poses is None:
        raise ValueError(f"{sequence}: the robustness benchmark needs reference poses")
    pipeline = SlamPipeline(seq, config, ["descriptor"], progress=progress)
    front = pipeline.run(max_scans=max_scans)
    gt = np.asarray(seq.gt_poses)[: len(front.odom_poses)]
    return Recording(front, gt, list(pipeline.backends[0].closures), config.output.true_closure_radius)


def false_closures(keynode_reference: np.ndarray, n: int, rng: np.random.Generator, information: np.ndarray,
                   min_separation: float = 50.0) -> list[LoopClosure]:
    """``n`` wrong closures between keynodes more than ``min_separation`` m apart (reference positions
    (K, 3)), each measuring a small random transform (yaw within 15 deg, offsets within 2 m)."""
    far = np.linalg.norm(keynode_reference[:, None] - keynode_reference[None], axis=2) > min_separation
    pairs = np.argwhere(np.tril(far, k=-1))  # (P, 2): (query, older match)
    if len(pairs) < n:
        raise ValueError(f"only {len(pairs)} keynode pairs are over {min_separation} m apart, {n} needed")
    out = []
    for q, m in pairs[rng.choice(len(pairs), n, replace=False)]:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", rng.uniform(-15, 15), degrees=True).as_matrix()
        T[:3, 3] = [*rng.uniform(-2.0, 2.0, 2), rng.uniform(-0.2, 0.2)]
        out.append(LoopClosure(int(q), int(m), T, information, 1.0, INJECTED, Verification(True, INJECTED, T)))
    return out


def replay(front: FrontEnd, closures: list[LoopClosure], config: GraphConfig) -> PoseGraph:
    """A fresh pose graph fed as the live pipeline feeds it: keynode by keynode, each one's closures
    right after it; then the final pass (GNC, if configured)."""
    by_query: dict[int, list[LoopClosure]] = {}
    for c in closures:
        by_query.setdefault(c.query_id, []).append(c)
    graph = PoseGraph(config)
    for k, scan in enumerate(front.keynode_scans):
        graph.add_keynode(k, front.odom_poses[scan])
        graph.add_loop_closures(by_query.get(k, []))
    graph.finalize()
    return graph


def ate(rec: Recording, graph: PoseGraph) -> float:
    poses = rec.front.scan_poses([graph.pose(k) for k in range(len(rec.front.keynode_scans))])
    return trajectory_metrics(rec.reference, poses)["ate_m"]


def robustness_table(rec: Recording, fraction: float = 0.2, seed: int = 0, base: GraphConfig | None = None,
                     min_separation: float = 50.0) -> list[dict]:
    """One row per variant (see the module docstring); the same injected closures for every variant."""
    base = base or GraphConfig()
    n_true = sum(rec.is_true(c) for c in rec.closures)
    n_inject = int(round(fraction * n_true))
    information = np.diag([base.loop_rot_sigma**-2] * 3 + [base.loop_trans_sigma**-2] * 3)
    injected = false_closures(rec.keynode_reference, n_inject, np.random.default_rng(seed), information, min_separation)
    rows = []
    for name, overrides in VARIANTS.items():
        cfg = base.model_copy(update=overrides)
        t0 = time.perf_counter()
        clean = replay(rec.front, rec.closures, cfg)
        dirty = replay(rec.front, rec.closures + injected, cfg)
        rejected = dirty.rejected_by_gnc
        rows.append({
            "variant": name,
            "closures_true": n_true,
            "closures_verified": len(rec.closures),
            "injected": n_inject,
            "rejected_by_gnc": len(rejected),
            "rejected_injected": sum(c.detector == INJECTED for c in rejected),
            "survived_injected": n_inject - sum(c.detector == INJECTED for c in rejected),
            "ate_clean_m": ate(rec, clean),
            "ate_injected_m": ate(rec, dirty),
            "seconds": time.perf_counter() - t0,
        })
        rows[-1]["ratio"] = rows[-1]["ate_injected_m"] / rows[-1]["ate_clean_m"]
    return rows


def markdown(rows: list[dict], title: str) -> str:
    head = "| variant | injected | rejected by GNC (injected) | survived | ATE clean [m] | ATE injected [m] | ratio |"
    lines = [f"### {title}", "", head, "|" + "---|" * 7]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['injected']} | {r['rejected_by_gnc']} ({r['rejected_injected']}) | "
                     f"{r['survived_injected']} | {r['ate_clean_m']:.2f} | {r['ate_injected_m']:.2f} | {r['ratio']:.2f} |")
    return "\n".join(lines) + "\n"


def _sequence_config(path: Path) -> Config:
    """The pipeline settings for a sequence: the simulated sensor's range for simulator output."""
    from pgat_slam.io.datasets import SIM_MARKER
    from pipelines.demo import demo_config

    marker = path / SIM_MARKER
    if marker.is_file():
        return demo_config(SimulationConfig.model_validate(json.loads(marker.read_text())["config"]))
    return Config()


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.robustness", description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", type=Path, help="sequence folder with reference poses (default: the demo world)")
    parser.add_argument("--fraction", type=float, default=0.2, help="injected false factors per true closure")
    parser.add_argument("--quick", action="store_true", help="the simulator's tiny world instead of the demo world")
    parser.add_argument("--max-scans", type=int, help="stop the recording run after this many scans")
    parser.add_argument("--seed", type=int, default=0, help="seed of the injected closures")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results", help="output folder")
    args = parser.parse_args(argv)

    if args.sequence is None:
        from pipelines.demo import simulated_sequence

        args.sequence = simulated_sequence(SimulationConfig.tiny() if args.quick else SimulationConfig())
    t0 = time.perf_counter()
    rec = record(args.sequence, _sequence_config(args.sequence), args.max_scans)
    print(f"recorded {len(rec.front.odom_poses)} scans, {len(rec.front.keynode_scans)} keynodes, "
          f"{len(rec.closures)} verified closures in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    rows = robustness_table(rec, args.fraction, args.seed)
    if rows[0]["closures_true"] == 0:
        print(f"warning: no true closure, so nothing was injected (odometry ATE {rows[0]['ate_clean_m']:.1f} m: "
              "is the odometry tracking?)", file=sys.stderr)
    title = f"{Path(args.sequence).name}: {len(rec.front.keynode_scans)} keynodes, {rows[0]['closures_true']} true " \
            f"of {rows[0]['closures_verified']} verified closures, {args.fraction:.0%} false factors injected"
    text = markdown(rows, title)
    print(text)
    write_json_atomic(args.out / "robustness.json", {"sequence": str(args.sequence), "fraction": args.fraction,
                                                     "seed": args.seed, "rows": rows})
    write_text_atomic(args.out / "robustness.md", text)
    return rows


if __name__ == "__main__":
    main()
