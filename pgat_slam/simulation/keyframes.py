"""Keyframe-only output of a drive: which scans a LIO system keeps, and when they were taken.

From the scans of a drive at the sensor rate: a keyframe every ``spacing`` metres (log-normal), now and then a
run of keyframes missing (a gap of ``gap_min..gap_max`` metres), and one sooner wherever the sensor has turned
``max_rotation_deg`` since the last (as LIO keyframe selectors do), and stops (on average one every ``stop_every``
metres) during which time runs on for ``stop_min_s..stop_max_s`` seconds while the car stands.
"""

from __future__ import annotations

import numpy as np

from pgat_slam.simulation.config import KeyframeConfig

_KEYFRAME_STREAM = 106


def select_keyframes(
    poses: np.ndarray, times: np.ndarray, config: KeyframeConfig, seed: int, variant: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Scan indices (K,) of the keyframes among ``poses`` (N, 4, 4) taken at ``times`` (N,), and their times (K,)
    with the stops added."""
    rng = np.random.default_rng([seed, _KEYFRAME_STREAM, variant])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))])
    index = [0]
    while True:
        step = config.spacing * np.exp(config.spacing_sigma * rng.standard_normal())
        if rng.random() < config.gap_probability:
            step = rng.uniform(config.gap_min, config.gap_max)
        last = index[-1]
        next_s = s[last] + step
        i = int(np.searchsorted(s, next_s))
        # ... or earlier, where the sensor has turned max_rotation_deg since the last keyframe
        window = poses[last + 1 : min(i, len(s) - 1) + 1, :3, :3]  # (W, 3, 3)
        rel = np.einsum("ji,njk->nik", poses[last, :3, :3], window)
        turned = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)))
        over = np.flatnonzero(turned >= config.max_rotation_deg)
        if len(over):
            i = last + 1 + int(over[0])
        if i >= len(s):
            break
        index.append(max(i, last + 1))
    index = np.array(index)
    # stops: an extra wait before some keyframes (the car stood still; its pose does not change)
    p_stop = np.minimum(np.diff(s[index], prepend=0.0) / config.stop_every, 1.0)
    waits = np.where(rng.random(len(index)) < p_stop, rng.uniform(config.stop_min_s, config.stop_max_s, len(index)), 0.0)
    waits[0] = 0.0
    return index, np.asarray(times, float)[index] + np.cumsum(waits)
