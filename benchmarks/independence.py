"""Are closures evidence independent of the odometry? Inject drift into a real run's odometry and look.

    python -m benchmarks.independence ../shared/data/real/hku1_livox_loop/Scans \
        --gt ../shared/data/real/hku1_livox_loop/optimized_poses.txt --config configs/livox_handheld.yaml \
        --odometry OUT/Scans_odometry_poses_kitti.txt --drift 0.03

The odometry poses (a ``run``'s ``*_odometry_poses_kitti.txt``) get a world-frame position drift that grows
with travel (``--drift`` m per m along x, half of it along y). Keynodes, their clouds (as the config says) and
the descriptor detector's LoopCloser then run on the drifted poses. For every closure that enters the graph it
prints the error of its relative pose against the reference and its difference from the drifted odometry's
relative pose: independent evidence agrees with the reference and differs from the odometry by about the
injected drift; a closure that repeats the odometry would show the opposite.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pgat_slam.config import load_config
from pgat_slam.io.datasets import open_sequence
from pgat_slam.keynodes import KeynodeSelector, SubmapBuilder, keynode_cloud
from pgat_slam.loop_closer import LoopCloser
from pgat_slam.metrics import pose_difference


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scans")
    ap.add_argument("--gt", required=True)
    ap.add_argument("--config", required=True)
    ap.add_argument("--odometry", required=True, help="KITTI poses of the odometry (a run's output)")
    ap.add_argument("--drift", type=float, default=0.03, help="injected drift, m per m of travel")
    args = ap.parse_args()

    cfg = load_config(args.config)
    cfg.detector.name = "descriptor"
    if cfg.keynodes.cloud == "local_map":
        raise SystemExit("keynodes.cloud local_map needs the odometry's map; use scan or submap here")
    seq = open_sequence(args.scans, gt=args.gt)
    rows = np.loadtxt(args.odometry).reshape(-1, 3, 4)
    odom = np.tile(np.eye(4), (len(rows), 1, 1))
    odom[:, :3] = rows
    travel = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(odom[:, :3, 3], axis=0), axis=1))])
    drifted = odom.copy()
    drifted[:, 0, 3] += args.drift * travel
    drifted[:, 1, 3] += 0.5 * args.drift * travel

    closer, selector = LoopCloser(cfg), KeynodeSelector(cfg.keynodes)
    submaps = SubmapBuilder(cfg.keynodes) if cfg.keynodes.cloud == "submap" else None
    scans, closures = [], []
    start = time.perf_counter()
    for i, pose in enumerate(drifted):
        points, _ = seq[i]
        if submaps is not None:
            for k, cloud in submaps.add_scan(pose, points):
                closer.set_cloud(k, cloud)
        if selector.update(pose):
            k = len(scans)
            scans.append(i)
            cloud = submaps.keynode_cloud(k) if submaps is not None else keynode_cloud(cfg.keynodes, pose, points, None)
            stamp = float(seq.times[i]) if seq.times is not None else float(i)
            closures += closer.add_keynode(k, pose, cloud, stamp)
    wall = time.perf_counter() - start

    gt = np.asarray(seq.gt_poses)
    print(f"{len(scans)} keynodes, {len(closer.decisions)} candidates verified in "
          f"{closer.timings['verification']:.1f} s ({closer.timings['verification'] / max(1, len(closer.decisions)):.2f} "
          f"s each), {len(closures)} closures in the graph, {wall:.0f} s in all")
    print("query match | vs reference: m  deg | vs drifted odometry: m  deg")
    for c in closures:
        q, m = scans[c.query_id], scans[c.match_id]
        ref = pose_difference(np.linalg.inv(gt[m]) @ gt[q], c.T_match_query)
        odo = pose_difference(np.linalg.inv(drifted[m]) @ drifted[q], c.T_match_query)
        print(f"{c.query_id:5d} {c.match_id:5d} | {ref[0]:6.2f} {ref[1]:5.2f} | {odo[0]:6.2f} {odo[1]:5.2f}")


if __name__ == "__main__":
    main()
