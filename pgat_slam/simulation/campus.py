"""A campus around a closed footpath, for the hand-held profile: the loop, and the scene built along it.

The loop is a jittered rectangle (sometimes with one notched corner) scaled to the walked length; each side
has its own path width. Along both sides of every side stand, in random runs, building facades (with
pilasters), garden walls, hedges, rows of trees or open lawn; lamp posts and benches line the path; one side
leads through a building (a covered passage: walls, ceiling and the building mass around it, the indoor
stretch); farther buildings and trees fill the margin. No object enters the path's corridor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pgat_slam.simulation.config import CampusConfig, WalkConfig, WalkProfileConfig, WorldConfig
from pgat_slam.simulation.lidar import RosetteLidar
from pgat_slam.simulation.world import _CYLINDER, _SPHERE, Ground, _Builder, raycasting_scene

_LOOP, _OBJECTS, _MARGIN, _GROUND_STREAM = 101, 102, 103, 104
_CLEARANCE = 0.4  # m kept free beyond the path's edge


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, stream])


@dataclass(frozen=True)
class CampusLoop:
    """The footpath: a closed polygon, the path width of each side, and where on side 0 the walk starts."""

    vertices: np.ndarray  # (K, 2) corners in walking order; side k runs from vertex k to vertex k + 1 (mod K)
    widths: np.ndarray  # (K,) path width of each side, m
    start: float  # where the walk starts on side 0, share of its length
    passage_side: int  # the side that leads through a building, -1: none
    passage_span: tuple[float, float]  # metres along that side covered by the building

    def sides(self):
        """(a, b, u, n, length, width) per side: a -> b in walking order, n to the left."""
        k = len(self.vertices)
        for i in range(k):
            a, b = self.vertices[i], self.vertices[(i + 1) % k]
            length = float(np.linalg.norm(b - a))
            u = (b - a) / length
            yield a, b, u, np.array([-u[1], u[0]]), length, float(self.widths[i])

    def samples(self, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """Points on the closed centre line (M, 2), the half path width (M,) and the side (M,) of each."""
        xy, half, side = [], [], []
        for k, (a, _, u, _, length, width) in enumerate(self.sides()):
            s = np.arange(0.0, length, step)
            xy.append(a + s[:, None] * u)
            half.append(np.full(len(s), width / 2))
            side.append(np.full(len(s), k))
        return np.concatenate(xy), np.concatenate(half), np.concatenate(side)


def campus_loop(seed: int, campus: CampusConfig, walk: WalkConfig) -> CampusLoop:
    """The loop of ``seed``: perimeter = walked length - overlap, randomly shaped, placed and oriented."""
    rng = _rng(seed, _LOOP)
    perimeter = walk.length - walk.overlap
    aspect = rng.uniform(1.0, campus.aspect_max)
    h = perimeter / (2 * (1 + aspect))
    w = aspect * h
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    corners += rng.uniform(-1, 1, (4, 2)) * campus.corner_jitter * min(w, h)
    if rng.random() < 0.5:  # notch one corner: an L-shaped loop with two more turns
        k = rng.integers(4)
        prev, here, nxt = corners[k - 1], corners[k], corners[(k + 1) % 4]
        f1, f2 = rng.uniform(0.25, 0.45, 2)
        p = here + f1 * (prev - here)
        q = here + f2 * (nxt - here)
        corners = np.concatenate([corners[:k], [p, p + (q - here), q], corners[k + 1 :]])
    if rng.random() < 0.5:  # walk clockwise
        corners = corners[::-1]
    closed = np.concatenate([corners, corners[:1]])
    corners *= perimeter / np.sum(np.linalg.norm(np.diff(closed, axis=0), axis=1))  # exact perimeter
    theta = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    corners = (corners - corners.mean(0)) @ rot.T
    widths = rng.uniform(campus.path_width_min, campus.path_width_max, len(corners))
    lengths = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    passage_side, span = -1, (0.0, 0.0)
    if campus.passage:
        order = np.argsort(-lengths)
        candidates = [int(k) for k in order if k != 0 and lengths[k] >= 10.0] or [int(k) for k in order if lengths[k] >= 10.0]
        if candidates:
            passage_side = candidates[0]
            span_len = min(campus.passage_length_max, 0.6 * lengths[passage_side])
            s0 = rng.uniform(2.0, lengths[passage_side] - span_len - 2.0)
            span = (float(s0), float(s0 + span_len))
    start = 0.5 if passage_side != 0 else 0.05
    return CampusLoop(corners, widths, start, passage_side, span)


def ground_of(seed: int, campus: CampusConfig) -> Ground:
    """The campus ground: the town's ground model with the campus's gentler grade and roughness."""
    return Ground(seed + _GROUND_STREAM, WorldConfig(ground_grade=campus.ground_grade, ground_amplitude=campus.ground_amplitude,
                                                     ground_wavelength=120.0, roughness=campus.roughness,
                                                     roughness_wavelength=2.5, ground_resolution=1.0))


class Campus:
    """The campus of a walk profile as one RaycastingScene, scanned by a rosette LiDAR."""

    def __init__(self, config: WalkProfileConfig):
        self.config = config
        cc = config.campus
        self.loop = campus_loop(config.seed, cc, config.walk)
        self.ground = ground_of(config.seed, cc)
        self.lidar = RosetteLidar(config.lidar)
        self._path_xy, self._path_half, self._path_side = self.loop.samples()
        builder = _Builder(self.ground)
        lo, hi = self.loop.vertices.min(0) - cc.margin, self.loop.vertices.max(0) + cc.margin
        self._add_ground(builder, lo, hi)
        rng = _rng(config.seed, _OBJECTS)
        self._add_passage(builder, rng)
        for k, side in enumerate(self.loop.sides()):
            for sign in (1.0, -1.0):
                self._add_frontage(builder, k, side, sign, rng)
        self._add_margin(builder, lo, hi, _rng(config.seed, _MARGIN))
        self.scene, self._reflectivity, self.bounds, self.num_triangles = raycasting_scene(builder.meshes)

    # -- placement -------------------------------------------------------------------------------------
    def _blocked(self, origin, u, n, s0, s1, d0, d1, skip_side: int = -1) -> bool:
        """Whether the box s0..s1 along u, d0..d1 along n (from origin) comes within the clearance of the path
        (of any side but ``skip_side``)."""
        rel = self._path_xy - origin
        s, d = rel @ np.asarray(u), rel @ np.asarray(n)
        m = self._path_half + _CLEARANCE
        hit = (s > s0 - m) & (s < s1 + m) & (d > d0 - m) & (d < d1 + m) & (self._path_side != skip_side)
        return bool(np.any(hit))

    def _box(self, builder, category, origin, u, n, s0, s1, d0, d1, height, z0=None, check=True) -> bool:
        if check and self._blocked(origin, u, n, s0, s1, d0, d1):
            return False
        builder.box(category, origin, u, n, s0, s1, d0, d1, height, z0=z0)
        return True

    def _tree(self, builder, xy, rng) -> None:
        """A tree at least 1 m off the path; its crown may overhang the path but starts above 2 m."""
        xy = np.asarray(xy, float)
        if np.min(np.linalg.norm(self._path_xy - xy, axis=1) - self._path_half) <= 1.0:
            return
        z = self.ground.height(xy[None])[0]
        trunk_h, trunk_r, crown_r = rng.uniform(3.0, 5.0), rng.uniform(0.15, 0.3), rng.uniform(1.5, 3.0)
        v, f = _CYLINDER
        builder.meshes.add("trunk", v * [trunk_r, trunk_r, trunk_h + 0.5] + [*xy, z + trunk_h / 2 - 0.25], f)
        v, f = _SPHERE
        scale = [crown_r, crown_r, crown_r * rng.uniform(0.8, 1.4)]
        builder.meshes.add("crown", v * scale + [*xy, z + trunk_h + scale[2] * 0.8], f)

    def _add_ground(self, builder: _Builder, lo: np.ndarray, hi: np.ndarray) -> None:
        gx = np.linspace(lo[0], hi[0], int(np.ceil(hi[0] - lo[0])) + 1)
        gy = np.linspace(lo[1], hi[1], int(np.ceil(hi[1] - lo[1])) + 1)
        xy = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
        idx = np.arange(len(xy)).reshape(len(gx), len(gy))
        a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
        triangles = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        builder.meshes.add("ground", np.concatenate([xy, self.ground.height(xy)[:, None]], 1), triangles)

    def _add_passage(self, builder: _Builder, rng: np.random.Generator) -> None:
        """Walls, ceiling and building mass over part of one side; pilasters (door frames) on the inner walls."""
        k = self.loop.passage_side
        if k < 0:
            return
        a, _, u, n, _, width = list(self.loop.sides())[k]
        s0, s1 = self.loop.passage_span
        hw, ceil = width / 2, self.config.campus.passage_height
        z_floor = self.ground.height((a + 0.5 * (s0 + s1) * u)[None])[0]
        top = rng.uniform(max(8.0, self.config.campus.building_height_min), self.config.campus.building_height_max)
        for sign in (1.0, -1.0):
            depth = rng.uniform(6.0, 12.0)
            for d in (depth, depth / 2, 1.0):  # beside the corridor, full height, clear of the loop's other sides
                if not self._blocked(a, u, sign * n, s0, s1, hw, hw + d, skip_side=k):
                    builder.box("building", a, u, sign * n, s0, s1, hw, hw + d, top)
                    break
            builder.box("wall", a, u, sign * n, s0, s1, hw, hw + 0.3, ceil + 0.5)  # the inner wall
            for s in np.arange(s0 + rng.uniform(1.0, 3.0), s1 - 0.5, rng.uniform(2.5, 4.5)):
                builder.box("building", a, u, sign * n, s, s + 0.4, hw - 0.25, hw, ceil, z0=z_floor)
        builder.box("building", a, u, n, s0, s1, -hw, hw, top - ceil, z0=z_floor + ceil)  # above the corridor

    def _add_frontage(self, builder: _Builder, k: int, side, sign: float, rng: np.random.Generator) -> None:
        """Runs of facades, walls, hedges, trees or lawn along one side of the path, and posts and benches."""
        a, _, u, n, length, width = side
        cc = self.config.campus
        origin, normal = a, sign * n
        edge = width / 2 + _CLEARANCE + 0.1  # objects start just beyond the path's clearance
        span = self.loop.passage_span if k == self.loop.passage_side else None
        s = rng.uniform(-3.0, 1.0)
        while s < length + 3.0:
            run = rng.uniform(6.0, 22.0)
            if span is not None and s < span[1] + 1.0 and s + run > span[0] - 1.0:  # the passage owns this stretch
                s = span[1] + 1.0
                continue
            kind = rng.choice(["building", "wall", "hedge", "trees", "lawn"], p=[0.38, 0.17, 0.15, 0.2, 0.1])
            if kind == "building":
                setback = edge + rng.uniform(0.5, 4.0)
                height = rng.uniform(cc.building_height_min, cc.building_height_max)
                depth = rng.uniform(8.0, 18.0)
                for d in (depth, depth / 2, 3.0):  # shallower where the loop's other side is near
                    if self._box(builder, "building", origin, u, normal, s, s + run, setback, setback + d, height):
                        for s_p in np.arange(s + 0.5, s + run - 0.5, rng.uniform(2.5, 5.0)):  # facade relief
                            builder.box("building", origin, u, normal, s_p, s_p + 0.4, setback - 0.35, setback, height)
                        break
            elif kind == "wall":
                setback = edge + rng.uniform(0.0, 1.5)
                self._box(builder, "wall", origin, u, normal, s, s + run, setback, setback + 0.3, rng.uniform(1.2, 2.6))
            elif kind == "hedge":
                setback = edge + rng.uniform(0.0, 1.0)
                self._box(builder, "crown", origin, u, normal, s, s + run, setback, setback + 1.0, rng.uniform(0.7, 1.3))
            elif kind == "trees":
                setback = edge + rng.uniform(1.0, 3.5)
                for s_t in np.arange(s + rng.uniform(0.0, 3.0), s + run, rng.uniform(4.0, 8.0)):
                    self._tree(builder, origin + s_t * u + (setback + rng.uniform(-0.5, 0.5)) * normal, rng)
            s += run + (rng.uniform(1.0, 6.0) if rng.random() < 0.4 else 0.0)
        for s_p in np.arange(rng.uniform(2.0, 10.0), length - 1.0, rng.uniform(10.0, 20.0)):  # lamp posts
            if span is None or not span[0] - 1.0 < s_p < span[1] + 1.0:
                xy = origin + s_p * u + (width / 2 + _CLEARANCE + 0.2) * normal
                builder.pole(xy, rng.uniform(3.5, 5.5))
        if rng.random() < 0.5:  # a bench
            s_b = rng.uniform(1.0, max(length - 3.0, 1.5))
            if span is None or not span[0] - 3.0 < s_b < span[1] + 1.0:
                self._box(builder, "wall", origin, u, normal, s_b, s_b + 1.8, edge, edge + 0.5, 0.45)

    def _add_margin(self, builder: _Builder, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator) -> None:
        """Far buildings and trees around and inside the loop (what a long-range sensor sees between facades)."""
        area = float(np.prod(hi - lo))
        for _ in range(int(area / 900)):
            c = rng.uniform(lo, hi)
            yaw = rng.uniform(0, np.pi)
            u, n = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
            w, d = rng.uniform(10.0, 35.0, 2)
            self._box(builder, "building", c, u, n, -w / 2, w / 2, -d / 2, d / 2,
                      rng.uniform(self.config.campus.building_height_min, self.config.campus.building_height_max))
        for xy in rng.uniform(lo, hi, (int(area / 250), 2)):
            self._tree(builder, xy, rng)

    def scan(self, pose: np.ndarray, rng: np.random.Generator, index: int) -> np.ndarray:
        """Scan ``index`` from ``pose`` (4x4 T_world_sensor) -> (N, 4) float32 x y z intensity, sensor frame."""
        return self.lidar.scan(self.scene, self._reflectivity, pose, rng, index)
