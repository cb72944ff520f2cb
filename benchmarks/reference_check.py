"""Does a reference trajectory agree with its own scans? Two checks that need no other ground truth.

    python -m benchmarks.reference_check POSES --vehicle [--scans SCANS] [--trajectory NAME=POSES ...]

- **Side-slip** (``--vehicle``: a car, whose sensor is bolted to a body that moves along its own forward axis):
  for every reference step longer than ``--min-step`` m, the angle in the horizontal plane between the step's
  direction in the sensor frame and the sequence's forward axis (the median step direction). A car can drift a
  few degrees in a bend; tens of degrees for many steps mean the reference's positions and headings disagree.
- **Scan fit**: the share of scan k+1's points within ``--tolerance`` m of scan k's (both voxelised at
  ``--voxel`` m) when placed by the reference's relative pose k -> k+1, and by each ``--trajectory``'s (say, an
  odometry run's KITTI pose file), with ``--scans``. Reported, not judged: after a long step the scans overlap
  little, so a wrong short step can fit them better than the right long one, and this fit is no evidence against
  a reference on its own.

Only the reference's own side-slip judges it, so the verdict never rests on the trajectories it is compared with:
a step is *inconsistent* when its side-slip exceeds ``--max-slip-deg``; the reference's *consistent prefix* ends
where ``--run`` consecutive inconsistent steps begin. The report gives each trajectory's ATE on that prefix and on
the whole sequence (SE(3)-aligned, as the suite measures it). Without ``--vehicle`` there is no verdict (the
prefix is the whole sequence). Writes ``--out``/reference_check.{json,md,png}; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import machine_info

MIN_STEP_M = 1.0  # steps shorter than this have no direction worth judging
MAX_SLIP_DEG = 20.0  # a car's step this far off its forward axis is inconsistent
RUN = 3  # consecutive inconsistent steps that end the consistent prefix


def side_slip_deg(poses: np.ndarray, min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Per step of ``poses`` (N, 4, 4): horizontal angle (deg) between the step's direction in the sensor frame and
    the median direction of the steps longer than ``min_step`` m (NaN for shorter steps); and the step lengths (m)."""
    rel = np.linalg.inv(poses[:-1]) @ poses[1:]
    t = rel[:, :3, 3]
    length = np.linalg.norm(t, axis=1)
    angle = np.arctan2(t[:, 1], t[:, 0])
    moving = length > min_step
    if not moving.any():
        return np.full(len(t), np.nan), length
    axis = np.angle(np.median(np.cos(angle[moving])) + 1j * np.median(np.sin(angle[moving])))
    slip = np.degrees(np.abs(np.angle(np.exp(1j * (angle - axis)))))
    slip[~moving] = np.nan
    return slip, length


def scan_fits(sequence, relative: dict[str, np.ndarray], voxel: float, tolerance: float) -> dict[str, np.ndarray]:
    """name -> (N-1,) share of scan k+1's voxelised points within ``tolerance`` of scan k's, placed by that
    trajectory's relative pose k -> k+1 (``relative[name]`` (N-1, 4, 4))."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    def load(k: int) -> np.ndarray:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(sequence[k][0], dtype=np.float64)))
        return np.asarray(cloud.voxel_down_sample(voxel).points)

    n = len(next(iter(relative.values()))) + 1
    out = {name: np.zeros(n - 1) for name in relative}
    previous = load(0)
    for k in range(n - 1):
        current = load(k + 1)
        tree = cKDTree(previous)
        for name, rel in relative.items():
            moved = current @ rel[k, :3, :3].T + rel[k, :3, 3]
            dist, _ = tree.query(moved, k=1, distance_upper_bound=tolerance)
            out[name][k] = float(np.mean(np.isfinite(dist))) if len(moved) else 0.0
        previous = current
        if (k + 1) % 25 == 0 or k + 2 == n:
            print(f"scan fit: {k + 1}/{n - 1} steps", file=sys.stderr, flush=True)
    return out


def consistent_prefix(bad: np.ndarray, run: int) -> int:
    """Number of leading poses before the first run of ``run`` consecutive inconsistent steps (len + 1 if none)."""
    count = 0
    for k, b in enumerate(bad):
        count = count + 1 if b else 0
        if count >= run:
            return k - run + 1 + 1  # poses 0 .. first bad step's start
    return len(bad) + 1


def check(reference: Path, trajectories: dict[str, Path], vehicle: bool, scans: Path | None = None,
          voxel: float = 0.5, tolerance: float = 1.0, min_step: float = MIN_STEP_M, max_slip_deg: float = MAX_SLIP_DEG,
          run: int = RUN) -> dict:
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.metrics import trajectory_metrics
    from pgat_slam.io.poses import read_poses

    ref = read_poses(reference)[0]
    sequence = open_sequence(scans, gt=reference) if scans is not None else None
    if sequence is not None and sequence.gt_poses is not None:
        ref = sequence.gt_poses  # as the pipeline aligns it to the scans
    n = len(ref) if sequence is None else min(len(sequence), len(ref))
    ref = ref[:n]
    others = {}
    for name, path in trajectories.items():
        poses = np.load(path) if path.suffix == ".npy" else read_poses(path)[0]
        if len(poses) < n:
            raise SystemExit(f"error: {path} has {len(poses)} poses, the sequence {n}")
        others[name] = poses[:n]
    rel = {"reference": np.linalg.inv(ref[:-1]) @ ref[1:]}
    rel.update({name: np.linalg.inv(p[:-1]) @ p[1:] for name, p in others.items()})
    fits = scan_fits(sequence, rel, voxel, tolerance) if sequence is not None else {}
    slip, length = side_slip_deg(ref, min_step)
    bad = (np.nan_to_num(slip, nan=0.0) > max_slip_deg) if vehicle else np.zeros(n - 1, dtype=bool)
    prefix = consistent_prefix(bad, run)
    ate = {}
    for name, poses in others.items():
        ate[name] = {"whole_m": trajectory_metrics(ref, poses)["ate_m"],
                     "prefix_m": trajectory_metrics(ref[:prefix], poses[:prefix])["ate_m"] if prefix >= 3 else None}
    return {
        "scans": None if scans is None else str(scans), "reference": str(reference), "trajectories": {k: str(v) for k, v in trajectories.items()},
        "vehicle": vehicle, "settings": {"voxel": voxel, "tolerance": tolerance, "min_step": min_step,
                                         "max_slip_deg": max_slip_deg, "run": run},
        "poses": n, "consistent_prefix": prefix,
        "prefix_path_m": float(length[: max(prefix - 1, 0)].sum()), "path_m": float(length.sum()),
        "inconsistent_steps": int(bad.sum()), "max_slip_deg": float(np.nanmax(slip)) if np.isfinite(slip).any() else None,
        "median_slip_deg": float(np.nanmedian(slip)) if np.isfinite(slip).any() else None,
        "median_fit": {name: float(np.median(f)) for name, f in fits.items()},
        "median_fit_after_prefix": ({name: float(np.median(f[prefix - 1:])) for name, f in fits.items()}
                                    if prefix <= n - 1 and fits else None),
        "ate": ate,
        "per_step": {"slip_deg": [None if not np.isfinite(x) else round(float(x), 2) for x in slip],
                     "length_m": [round(float(x), 3) for x in length],
                     "fit": {name: [round(float(x), 3) for x in f] for name, f in fits.items()}},
    }


def write(result: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    result = {**result, "machine": machine_info()}
    (out / "reference_check.json").write_text(json.dumps(result, indent=1))
    fmt = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    verdict = (f"consistent prefix: the first {result['consistent_prefix']} poses ({result['prefix_path_m']:.0f} m); "
               f"steps with side-slip over {result['settings']['max_slip_deg']:g} deg: {result['inconsistent_steps']}"
               if result["vehicle"] else "no verdict (not a vehicle)")
    lines = [f"# Reference check: {result['reference']}", "",
             f"{result['poses']} poses, {result['path_m']:.0f} m; side-slip median {fmt(result['median_slip_deg'])} "
             f"deg, largest {fmt(result['max_slip_deg'])} deg; {verdict}", "",
             "| trajectory | median scan fit | after the prefix | ATE whole [m] | ATE on the prefix [m] |",
             "|---|---|---|---|---|"]
    after = result["median_fit_after_prefix"] or {}
    for name in ["reference", *result["ate"]]:
        a = result["ate"].get(name, {})
        lines.append(f"| {name} | {fmt(result['median_fit'].get(name))} | {fmt(after.get(name))} | "
                     f"{fmt(a.get('whole_m'))} | {fmt(a.get('prefix_m'))} |")
    (out / "reference_check.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.arange(1, result["poses"])
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    ax1.set_title("scan fit at each trajectory's relative pose (reported, not judged)", fontsize=9)
    for name, f in result["per_step"]["fit"].items():
        ax1.plot(steps, f, label=name, lw=1.2 if name == "reference" else 0.9)
    ax1.set_ylabel("scan fit (share of points)")
    if result["per_step"]["fit"]:
        ax1.legend(fontsize=8)
    slip = np.array([np.nan if x is None else x for x in result["per_step"]["slip_deg"]], dtype=float)
    ax2.plot(steps, slip, color="tab:red", lw=1)
    ax2.axhline(result["settings"]["max_slip_deg"], color="grey", ls="--", lw=0.8)
    ax2.set_ylabel("reference side-slip [deg]")
    ax2.set_xlabel("step (scan k -> k+1)")
    for ax in (ax1, ax2):
        ax.axvline(result["consistent_prefix"], color="black", ls=":", lw=1)
    fig.suptitle(Path(result["reference"]).parent.name + ": the reference against its scans and its own heading",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "reference_check.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("reference", type=Path, help="the reference poses (KITTI or TUM)")
    p.add_argument("--scans", type=Path, help="its scans (sequence folder): adds the scan fits")
    p.add_argument("--trajectory", action="append", default=[], metavar="NAME=POSES",
                   help="another trajectory of the same scans (KITTI or TUM pose file, or (N, 4, 4) .npy), e.g. odometry=run/x_odometry_poses_kitti.txt")
    p.add_argument("--vehicle", action="store_true", help="a car: check the reference's side-slip")
    p.add_argument("--voxel", type=float, default=0.5)
    p.add_argument("--tolerance", type=float, default=1.0)
    p.add_argument("--min-step", type=float, default=MIN_STEP_M)
    p.add_argument("--max-slip-deg", type=float, default=MAX_SLIP_DEG)
    p.add_argument("--run", type=int, default=RUN)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/reference_check"))
    a = p.parse_args(argv)
    trajectories = {}
    for item in a.trajectory:
        name, sep, path = item.partition("=")
        if not sep or not name or not Path(path).is_file():
            raise SystemExit(f"error: --trajectory needs NAME=POSES with an existing file, got {item!r}")
        trajectories[name] = Path(path)
    for path in [a.reference] + ([a.scans] if a.scans else []):
        if not path.exists():
            raise SystemExit(f"error: {path} does not exist")
    result = check(a.reference, trajectories, a.vehicle, a.scans, a.voxel, a.tolerance, a.min_step, a.max_slip_deg,
                   a.run)
    write(result, a.out)
    print((a.out / "reference_check.md").read_text())


if __name__ == "__main__":
    main()
