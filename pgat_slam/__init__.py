"""pgat-slam: P-GAT loop closure for LiDAR SLAM (KISS-ICP odometry, GTSAM pose graph, Rerun views).

The public API:
    Config, load_config          one typed configuration for every stage
    open_sequence                read any kiss-icp format or the simulator's layout (+ reference poses)
    LoopCloser                   feed keynodes, get verified closures / GTSAM factors back; save / load
    LoopClosure, Verification    what LoopCloser returns (plain data)
    LoopDecision                 every verified candidate as the loop closer decided it
    Encoder, TorchEncoder, make_encoder, register_encoder   global descriptors, bring your own
    LoopDetector, register_detector                         loop detectors, bring your own
    PoseGraph                    the iSAM2 keynode graph the pipeline uses (optional for plugin users)

Names are imported on first use, so ``import pgat_slam`` (or ``from pgat_slam import Config``) loads no
heavy library; torch, open3d, gtsam, rerun and kiss-icp are imported by the stages that need them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_EXPORTS = {
    "Config": "pgat_slam.config",
    "load_config": "pgat_slam.config",
    "open_sequence": "pgat_slam.io.datasets",
    "Encoder": "pgat_slam.place.descriptors",
    "TorchEncoder": "pgat_slam.place.descriptors",
    "make_encoder": "pgat_slam.place.descriptors",
    "register_encoder": "pgat_slam.place.descriptors",
    "LoopDetector": "pgat_slam.place.detectors",
    "register_detector": "pgat_slam.place.detectors",
    "PoseGraph": "pgat_slam.graph",
    "LoopCloser": "pgat_slam.loop_closer",
    "LoopCandidate": "pgat_slam.types",
    "LoopClosure": "pgat_slam.types",
    "LoopDecision": "pgat_slam.types",
    "Verification": "pgat_slam.types",
}
__all__ = list(_EXPORTS)

if TYPE_CHECKING:
    from pgat_slam.config import Config, load_config
    from pgat_slam.io.datasets import open_sequence
    from pgat_slam.place.descriptors import Encoder, TorchEncoder, make_encoder, register_encoder
    from pgat_slam.place.detectors import LoopDetector, register_detector
    from pgat_slam.graph import PoseGraph
    from pgat_slam.loop_closer import LoopCloser
    from pgat_slam.types import LoopCandidate, LoopClosure, LoopDecision, Verification


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'pgat_slam' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
