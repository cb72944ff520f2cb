"""A person walking the campus loop with a hand-held sensor: keyframe poses and times.

The walker starts from standing still, follows the loop's centre line (arcs at the corners) at a smoothly
varying speed, slowing in the corners, and keeps walking past the start by ``overlap`` metres (the revisit). The sensor looks left and right
around the walking direction, pitches slowly up and down, and sways and bobs with the gait. Keyframes come
every ``keyframe_dt_min..max`` seconds, as a LIO system that stores a keyframe every few tenths of a second.
"""

from __future__ import annotations

import numpy as np

from pgat_slam.simulation.campus import CampusLoop, campus_loop, ground_of
from pgat_slam.simulation.config import WalkProfileConfig
from pgat_slam.simulation.route import _smooth_path

_WALK_STREAM = 105
_MAX_YAW_RATE = np.deg2rad(15.0)  # walkers slow down in tight corners: rad/s along the path


def _ramp(t, duration: float):
    """0 at t = 0 rising smoothly to 1 at t = duration (the walker starts from standing still)."""
    if duration <= 0:
        return np.ones_like(np.asarray(t, float))
    x = np.clip(np.asarray(t, float) / duration, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _walk_polyline(loop: CampusLoop, laps: int = 3) -> np.ndarray:
    """Vertices (M, 2) from the start point on side 0 around the loop ``laps`` times."""
    v = loop.vertices
    start = v[0] + loop.start * (v[1] - v[0])
    return np.concatenate([[start], np.concatenate([np.roll(v, -1, axis=0)] * laps)])


def _rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) -> (N, 3, 3)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)  # fmt: skip


def walk_keyframes(config: WalkProfileConfig) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe poses (N, 4, 4) T_world_sensor and times (N,) s of the walk (no meshes built)."""
    wc = config.walk
    loop = campus_loop(config.seed, config.campus, wc)
    ground = ground_of(config.seed, config.campus)
    rng = np.random.default_rng([config.seed, _WALK_STREAM])
    xy, heading, curvature = _smooth_path(_walk_polyline(loop), wc.corner_radius, step=0.05)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    keep = s <= wc.length
    xy, heading, curvature, s = xy[keep], heading[keep], curvature[keep], s[keep]

    # speed: smooth random variation in [speed_min, speed_max], capped in corners; integrate s(t) finely
    periods, phases = rng.uniform([15.0, 5.0], [30.0, 10.0]), rng.uniform(0, 2 * np.pi, 2)
    mid, amp = 0.5 * (wc.speed_min + wc.speed_max), 0.5 * (wc.speed_max - wc.speed_min)
    dt = 0.01
    t_fine, s_fine = [0.0], [0.0]
    while s_fine[-1] < s[-1]:
        t = t_fine[-1]
        v = mid + amp * (0.6 * np.sin(2 * np.pi * t / periods[0] + phases[0]) + 0.4 * np.sin(2 * np.pi * t / periods[1] + phases[1]))
        v = min(v, _MAX_YAW_RATE / max(abs(float(np.interp(s_fine[-1], s, curvature))), 1e-9)) * _ramp(t, wc.start_s)
        s_fine.append(s_fine[-1] + max(v, 0.2 * wc.speed_min * _ramp(t, wc.start_s)) * dt)
        t_fine.append(t + dt)
    t_fine, s_fine = np.array(t_fine), np.minimum(np.array(s_fine), s[-1])

    # keyframe times; the walk ends at the last keyframe before the end of the path
    steps = rng.uniform(wc.keyframe_dt_min, wc.keyframe_dt_max, int(t_fine[-1] / wc.keyframe_dt_min) + 2)
    times = np.concatenate([[0.0], np.cumsum(steps)])
    times = times[times <= t_fine[-1]]
    s_k = np.interp(times, t_fine, s_fine)
    xy_k = np.stack([np.interp(s_k, s, xy[:, 0]), np.interp(s_k, s, xy[:, 1])], 1)

    # orientation: walking direction + looking around + slow pitch + gait sway
    look_t = wc.look_period_s * rng.uniform(0.8, 1.25)
    ph = rng.uniform(0, 2 * np.pi, 5)
    look = np.deg2rad(wc.look_yaw_deg) * _ramp(times, wc.start_s) * (0.7 * np.sin(2 * np.pi * times / look_t + ph[0])
                                          + 0.3 * np.sin(2 * np.pi * times / (2.3 * look_t) + ph[1]))
    step = 2 * np.pi * wc.step_hz * times
    pitch_t = rng.uniform(6.0, 12.0)
    pitch = np.deg2rad(rng.uniform(-3.0, 3.0) + wc.pitch_deg * np.sin(2 * np.pi * times / pitch_t + ph[2])
                       + wc.sway_deg * np.sin(step + ph[3]))
    roll = np.deg2rad(wc.sway_deg * np.sin(0.5 * step + ph[4]))
    # in corners the walker looks where they turn: the look-around fades as the path's own yaw rate nears the cap
    speed_k = np.interp(times, t_fine[1:], np.diff(s_fine) / dt)
    turning = np.minimum(np.abs(np.interp(s_k, s, curvature)) * speed_k / _MAX_YAW_RATE, 1.0)
    yaw = np.interp(s_k, s, heading) + look * (1.0 - 0.8 * turning)
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    poses[:, :3, :3] = _rotation(yaw, pitch, roll)
    poses[:, :3, 3] = np.concatenate([xy_k, (ground.smooth_height(xy_k) + wc.height + wc.bob * np.sin(step))[:, None]], 1)
    return poses, times
