"""pgat-slam: P-GAT loop closure for LiDAR SLAM (KISS-ICP odometry, GTSAM pose graph, Rerun views).

The public API:
    Config, load_config          one typed configuration for every stage
    open_sequence                read any kiss-icp format or the simulator's layout (+ reference poses)
    LoopCloser                   feed keynodes, get verified closures / GTSAM factors back; save / load
    LoopClosure, Verification    what LoopCloser returns (plain data)
    Encoder, TorchEncoder, make_encoder, register_encoder   global descriptors, bring your own
    PoseGraph                    the iSAM2 keynode graph the pipeline uses (optional for plugin users)
"""

from pgat_slam.config import Config, load_config
from pgat_slam.datasets import open_sequence
from pgat_slam.descriptors import Encoder, TorchEncoder, make_encoder, register_encoder
from pgat_slam.graph import PoseGraph
from pgat_slam.loop_closer import LoopCloser
from pgat_slam.types import Keynode, LoopCandidate, LoopClosure, Verification

__version__ = "0.1.0"
__all__ = [
    "Config", "load_config", "open_sequence", "LoopCloser", "LoopClosure", "LoopCandidate", "Verification",
    "Keynode", "Encoder", "TorchEncoder", "make_encoder", "register_encoder", "PoseGraph",
]  # fmt: skip
