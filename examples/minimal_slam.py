"""A minimal LiDAR SLAM loop of your own: KISS-ICP odometry, your GTSAM graph, pgat-slam loop closures.

    python examples/minimal_slam.py [SEQUENCE_DIR]      (default: the tiny simulated world)

This is the shape of a user's own system: it owns the graph and the optimiser; pgat-slam only finds,
verifies and hands over loop closures (`LoopCloser`).
"""

import sys
from pathlib import Path

import gtsam
import numpy as np
from kiss_icp.config import load_config
from kiss_icp.kiss_icp import KissICP

from pgat_slam import Config, LoopCloser, open_sequence
from pgat_slam.simulation import SimulationConfig, simulate

KEYNODE_SPACING = 5.0  # m of travel between keynodes
X = lambda i: gtsam.symbol("x", i)  # noqa: E731  (the keys of *your* graph)


def main(sequence_dir: Path) -> dict:
    seq = open_sequence(sequence_dir)
    kiss_cfg = load_config(None)
    kiss_cfg.data.deskew, kiss_cfg.data.max_range = False, 60.0
    kiss_cfg.mapping.voxel_size = 0.6
    odometry = KissICP(kiss_cfg)

    config = Config()
    config.detector.name = "descriptor"
    config.detector.exclude_recent_m = 40.0
    closer = LoopCloser(config)

    isam = gtsam.ISAM2()
    odom_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.005] * 3 + [0.05] * 3))
    keynode_poses, keynode_scans, last_position, travel, closures = [], [], None, 0.0, []
    for i in range(len(seq)):
        points, _ = seq[i]
        odometry.register_frame(points, np.array([]))
        pose = odometry.last_pose.copy()
        if last_position is not None:
            travel += np.linalg.norm(pose[:3, 3] - last_position)
        last_position = pose[:3, 3]
        if keynode_poses and travel < KEYNODE_SPACING:
            continue
        travel, k = 0.0, len(keynode_poses)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(pose), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
            values.insert(X(0), gtsam.Pose3(pose))
        else:
            step = np.linalg.inv(keynode_poses[-1]) @ pose
            graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(step), odom_noise))
            values.insert(X(k), isam.calculateEstimate().atPose3(X(k - 1)).compose(gtsam.Pose3(step)))
        keynode_poses.append(pose)
        keynode_scans.append(i)

        # pgat-slam: hand over the keynode, get verified closures and ready factors back.
        estimate = values.atPose3(X(k)).matrix()
        new = closer.add_keynode(k, estimate, points, timestamp=float(i))
        for factor in closer.factors(new, key=X):
            graph.add(factor)
        isam.update(graph, values)
        if new:
            isam.update()
            result = isam.calculateEstimate()
            closer.update_poses({j: result.atPose3(X(j)).matrix() for j in range(k + 1)})  # keep P-GAT's view current
        closures += new

    result = isam.calculateEstimate()
    optimised = np.array([result.atPose3(X(j)).matrix() for j in range(len(keynode_poses))])
    print(f"{len(keynode_poses)} keynodes, {len(closures)} loop closures:",
          [(c.query_id, c.match_id, round(c.verification.fitness, 2)) for c in closures])
    return {"keynodes": len(keynode_poses), "closures": closures, "optimised": optimised,
            "odometry": np.array(keynode_poses), "scans": np.array(keynode_scans)}


if __name__ == "__main__":
    if len(sys.argv) > 1:
        path = Path(sys.argv[1])
    else:
        path = Path("results/examples/tiny")
        if not (path / "pgat_sim.json").exists():
            simulate(path, SimulationConfig.tiny(), overwrite=True)
    main(path)
