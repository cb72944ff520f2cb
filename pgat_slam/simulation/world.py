"""The procedural town: layout, ground, meshes, and the raycasting scene it is scanned in."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pgat_slam.simulation.config import LidarConfig, SimulationConfig, WorldConfig
from pgat_slam.simulation.lidar import Lidar

URBAN, FIELD, WALLED = 0, 1, 2

# Random streams, each derived from (seed, stream) so one part never shifts the draws of another.
_LAYOUT, _GROUND, _BUILDINGS, _TREES, _PARKING, _MARGIN = 1, 2, 3, 4, 5, 6
_SESSION = 1000  # + session number

# Diffuse reflectivity per category; the LiDAR intensity is reflectivity * |cos(incidence)|.
REFLECTIVITY = {"ground": 0.15, "building": 0.45, "wall": 0.35, "trunk": 0.3, "crown": 0.2, "pole": 0.6, "car": 0.7}


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, *stream])


class Ground:
    """The ground z = h(x, y): a tilted, gently undulating surface plus short-wave roughness (uneven asphalt and
    grass; without it the LiDAR's sensor-fixed rings on a perfect plane hold point-to-point ICP back)."""

    def __init__(self, seed: int, config: WorldConfig):
        rng = _rng(seed, _GROUND)
        self.grade = rng.uniform(-config.ground_grade, config.ground_grade, 2)  # (2,) dz/dx, dz/dy
        self.k, self.phase = self._waves(rng, config.ground_wavelength * rng.uniform(0.7, 1.3, 3) / [1.0, 1.7, 2.9])
        self.amp = config.ground_amplitude * np.array([1.0, 0.4, 0.15]) * rng.uniform(0.6, 1.0, 3)  # (3,)
        n_rough = 24
        scale = config.roughness_wavelength
        self.k_rough, self.phase_rough = self._waves(rng, rng.uniform(scale, 4 * scale, n_rough))
        self.amp_rough = np.full(n_rough, config.roughness * np.sqrt(2.0 / n_rough))  # RMS = config.roughness

    @staticmethod
    def _waves(rng: np.random.Generator, wavelengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plane waves of random direction and phase: wave vectors (K, 2), phases (K,)."""
        angles = rng.uniform(0.0, np.pi, len(wavelengths))
        k = np.stack([np.cos(angles), np.sin(angles)], 1) * (2 * np.pi / np.asarray(wavelengths))[:, None]
        return k, rng.uniform(0.0, 2 * np.pi, len(wavelengths))

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) height of the surface, roughness included."""
        return self.smooth_height(xy) + np.sin(xy @ self.k_rough.T + self.phase_rough) @ self.amp_rough

    def smooth_height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) height without roughness: what a car's wheelbase rides on."""
        return xy @ self.grade + np.sin(xy @ self.k.T + self.phase) @ self.amp

    def normal(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N, 3) unit upward normal of the smooth surface."""
        grad = self.grade + (np.cos(xy @ self.k.T + self.phase) * self.amp) @ self.k  # (N, 2)
        n = np.concatenate([-grad, np.ones((len(xy), 1))], 1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)


@dataclass(frozen=True)
class StreetGrid:
    """Street centre lines on a grid and what fills the blocks between them."""

    xs: np.ndarray  # (blocks_x + 1,) x of the streets running along y
    ys: np.ndarray  # (blocks_y + 1,) y of the streets running along x
    kind: np.ndarray  # (blocks_x, blocks_y) URBAN, FIELD or WALLED
    half_width: float  # street centre line to frontage line, m
    margin: float

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the modelled land."""
        return (
            self.xs[0] - self.margin,
            self.ys[0] - self.margin,
            self.xs[-1] + self.margin,
            self.ys[-1] + self.margin,
        )


def street_grid(seed: int, config: WorldConfig) -> StreetGrid:
    """The layout of the town of ``seed`` (cheap: no meshes)."""
    rng = _rng(seed, _LAYOUT)
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(config.block_min, config.block_max, config.blocks_x))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(config.block_min, config.block_max, config.blocks_y))])
    kind = np.where(rng.random((config.blocks_x, config.blocks_y)) < config.walled_fraction, WALLED, URBAN)
    if config.open_band:
        if rng.random() < 0.5:
            kind[rng.integers(config.blocks_x), :] = FIELD
        else:
            kind[:, rng.integers(config.blocks_y)] = FIELD
    return StreetGrid(xs - xs.mean(), ys - ys.mean(), kind, config.half_street_width, config.margin)


class _Meshes:
    """Accumulates triangles per category (vertices (V, 3), triangles (F, 3))."""

    def __init__(self):
        self.parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

    def add(self, category: str, vertices: np.ndarray, triangles: np.ndarray) -> None:
        self.parts.setdefault(category, []).append((vertices, triangles))

    def merged(self, category: str) -> tuple[np.ndarray, np.ndarray]:
        parts = self.parts.get(category, [])
        if not parts:
            return np.zeros((0, 3)), np.zeros((0, 3), int)
        offsets = np.cumsum([0] + [len(v) for v, _ in parts])
        return np.concatenate([v for v, _ in parts]), np.concatenate([f + o for (_, f), o in zip(parts, offsets)])


_BOX_CORNERS = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)  # (8, 3)
_BOX_TRIANGLES = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                           [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])  # fmt: skip


def _unit_mesh(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


_CYLINDER = _unit_mesh(o3d.geometry.TriangleMesh.create_cylinder(1.0, 1.0, resolution=8, split=1))  # z in +-0.5
_SPHERE = _unit_mesh(o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=4))


class _Builder:
    """Places objects on the ground; box footprints are given in a frame (origin, u along a street, n across)."""

    def __init__(self, ground: Ground):
        self.ground = ground
        self.meshes = _Meshes()

    def box(self, category: str, origin, u, n, s0, s1, d0, d1, height, z0=None) -> None:
        """A box over s0..s1 along u and d0..d1 along n: from below the ground to ``height`` above its highest
        footprint corner, or from z0 to z0 + height."""
        u, n = np.asarray(u, float), np.asarray(n, float)
        c = _BOX_CORNERS
        xy = origin + (s0 + c[:, :1] * (s1 - s0)) * u + (d0 + c[:, 1:2] * (d1 - d0)) * n  # (8, 2)
        if z0 is None:
            z = self.ground.height(xy[:4])
            bottom, top = z.min() - 0.5, z.max() + height
        else:
            bottom, top = z0, z0 + height
        self.meshes.add(category, np.concatenate([xy, (bottom + c[:, 2] * (top - bottom))[:, None]], 1), _BOX_TRIANGLES)

    def tree(self, xy: np.ndarray, rng: np.random.Generator) -> None:
        z = self.ground.height(xy[None])[0]
        trunk_h, trunk_r, crown_r = rng.uniform(2.0, 4.0), rng.uniform(0.15, 0.3), rng.uniform(1.5, 3.2)
        v, f = _CYLINDER
        self.meshes.add("trunk", v * [trunk_r, trunk_r, trunk_h + 0.5] + [*xy, z + trunk_h / 2 - 0.25], f)
        v, f = _SPHERE
        scale = [crown_r, crown_r, crown_r * rng.uniform(0.8, 1.4)]
        self.meshes.add("crown", v * scale + [*xy, z + trunk_h + scale[2] * 0.8], f)

    def pole(self, xy: np.ndarray, height: float) -> None:
        z = self.ground.height(xy[None])[0]
        v, f = _CYLINDER
        self.meshes.add("pole", v * [0.12, 0.12, height + 0.5] + [*xy, z + height / 2 - 0.25], f)


def _street_sides(grid: StreetGrid):
    """Each side of each street segment: (a, b, u, n, kind): a->b along the centre line, n pointing to the side,
    kind of the block on that side (the margin counts as FIELD)."""
    nx, ny = grid.kind.shape
    kind = np.pad(grid.kind, 1, constant_values=FIELD)  # block (i, j) is kind[i + 1, j + 1]
    for i in range(nx + 1):
        for j in range(ny):
            a, b = np.array([grid.xs[i], grid.ys[j]]), np.array([grid.xs[i], grid.ys[j + 1]])
            yield a, b, np.array([0.0, 1.0]), np.array([-1.0, 0.0]), kind[i, j + 1]
            yield a, b, np.array([0.0, 1.0]), np.array([1.0, 0.0]), kind[i + 1, j + 1]
    for j in range(ny + 1):
        for i in range(nx):
            a, b = np.array([grid.xs[i], grid.ys[j]]), np.array([grid.xs[i + 1], grid.ys[j]])
            yield a, b, np.array([1.0, 0.0]), np.array([0.0, -1.0]), kind[i + 1, j]
            yield a, b, np.array([1.0, 0.0]), np.array([0.0, 1.0]), kind[i + 1, j + 1]


def _build_block(builder: _Builder, grid: StreetGrid, i: int, j: int, rng: np.random.Generator, cfg: WorldConfig):
    """Buildings along the four frontages of an urban block, or a long uniform wall around a compound."""
    if grid.kind[i, j] == FIELD:
        return
    hw = grid.half_width
    x0, x1, y0, y1 = grid.xs[i] + hw, grid.xs[i + 1] - hw, grid.ys[j] + hw, grid.ys[j + 1] - hw
    sides = [  # (start corner, u along the frontage, n into the block, length)
        (np.array([x0, y0]), (1.0, 0.0), (0.0, 1.0), x1 - x0),
        (np.array([x1, y1]), (-1.0, 0.0), (0.0, -1.0), x1 - x0),
        (np.array([x1, y0]), (0.0, 1.0), (-1.0, 0.0), y1 - y0),
        (np.array([x0, y1]), (0.0, -1.0), (1.0, 0.0), y1 - y0),
    ]
    if grid.kind[i, j] == WALLED:
        height = rng.uniform(2.5, 3.5)
        for origin, u, n, length in sides:
            builder.box("wall", origin, u, n, 0.0, length, 0.5, 0.9, height)
        return
    depth_max = min(25.0, 0.5 * min(x1 - x0, y1 - y0))
    for k, (origin, u, n, length) in enumerate(sides):
        s = 0.0 if k < 2 else depth_max  # the x-running frontages own the block corners
        end = length - (0.0 if k < 2 else depth_max)
        _build_frontage(builder, origin, u, n, s, end, depth_max, rng, cfg)


def _build_frontage(builder: _Builder, origin, u, n, s: float, end: float, depth_max: float,
                    rng: np.random.Generator, cfg: WorldConfig) -> None:
    """A row of buildings from s to end along u, fronts on the frontage line (d = 0), depth along n."""
    while s < end - 6.0:
        width = min(rng.uniform(12.0, 40.0), end - s)
        depth = rng.uniform(min(10.0, depth_max), depth_max)
        setback = rng.uniform(0.0, 3.0) * (rng.random() < 0.6)
        height = rng.uniform(cfg.building_height_min, cfg.building_height_max)
        builder.box("building", origin, u, n, s, s + width, setback, setback + depth, height)
        for s_p in np.arange(s + 0.5, s + width - 0.5, rng.uniform(3.0, 6.0)):  # pilasters: facade relief
            builder.box("building", origin, u, n, s_p, s_p + 0.5, setback - 0.4, setback, height)
        shape = rng.random()
        if shape < 0.2 and width > 16.0:  # L-shape: a deeper, lower wing at one end
            wing = rng.uniform(6.0, 0.5 * width)
            s_w = s if rng.random() < 0.5 else s + width - wing
            builder.box("building", origin, u, n, s_w, s_w + wing, setback, setback + 1.6 * depth, 0.8 * height)
        elif shape < 0.4 and height > 10.0:  # setback upper storeys
            inset = rng.uniform(2.0, 4.0)
            roof = builder.ground.height((origin + (s + width / 2) * np.asarray(u))[None])[0] + height
            builder.box(
                "building",
                origin,
                u,
                n,
                s + inset,
                s + width - inset,
                setback + inset,
                setback + depth - inset / 2,
                rng.uniform(4.0, 12.0),
                z0=roof - 1.0,
            )
        s += width + (rng.uniform(2.0, 10.0) if rng.random() < 0.5 else 0.0)


def _build_margin_frontages(builder: _Builder, grid: StreetGrid, rng: np.random.Generator, cfg: WorldConfig) -> None:
    """Buildings on the outer side of the outer streets, as where a town goes on beyond the modelled blocks."""
    hw = grid.half_width
    depth_max = min(25.0, max(grid.margin - hw - 5.0, 0.0))
    if depth_max < 6.0:
        return
    for a, b, u, n, _ in _street_sides(grid):
        # outer sides only: the normal points out of the modelled land
        outside = (n[0] < 0 and a[0] == grid.xs[0]) or (n[0] > 0 and a[0] == grid.xs[-1]) or (
            n[1] < 0 and a[1] == grid.ys[0]) or (n[1] > 0 and a[1] == grid.ys[-1])
        if outside:
            origin = a + hw * n
            _build_frontage(builder, origin, u, n, hw, np.linalg.norm(b - a) - hw, depth_max, rng, cfg)


def _open_trees(builder: _Builder, area: tuple[float, float, float, float], rng: np.random.Generator, density: float):
    xmin, ymin, xmax, ymax = area
    count = rng.poisson(density * max(xmax - xmin, 0.0) * max(ymax - ymin, 0.0))
    for xy in rng.uniform([xmin, ymin], [xmax, ymax], (count, 2)):
        builder.tree(xy, rng)


def parked_cars(seed: int, session: int, grid: StreetGrid, config: WorldConfig) -> np.ndarray:
    """Parked cars of a session: (K, 6) x, y, yaw, length, width, height. Session 0 is the world's own draw;
    another session re-draws each slot (empty or not, where, what size) with probability session_change_rate."""
    slots = []  # (x, y, yaw, occupancy probability)
    kerb = config.lanes_per_direction * config.lane_width + config.parking_width / 2
    p_kind = {URBAN: config.parking_probability, WALLED: 0.5 * config.parking_probability, FIELD: 0.05}
    for a, b, u, n, kind in _street_sides(grid):
        length = np.linalg.norm(b - a)
        for s in np.arange(grid.half_width + 4.0, length - grid.half_width - 4.0, 6.5):
            slots.append((*(a + s * u + kerb * n), np.arctan2(u[1], u[0]), p_kind[kind]))
    slots = np.array(slots).reshape(-1, 4)
    n_slots = len(slots)

    def draw(rng: np.random.Generator) -> np.ndarray:  # (n_slots, 5) occupied, shift, length, width, height
        return np.stack(
            [
                rng.random(n_slots) < slots[:, 3],
                rng.uniform(-0.8, 0.8, n_slots),
                rng.uniform(3.8, 5.2, n_slots),
                rng.uniform(1.7, 2.0, n_slots),
                rng.uniform(1.4, 2.0, n_slots),
            ],
            1,
        )

    cars = draw(_rng(seed, _PARKING))
    if session > 0:
        rng = _rng(seed, _SESSION + session)
        changed = rng.random(n_slots) < config.session_change_rate
        cars = np.where(changed[:, None], draw(rng), cars)
    yaw = slots[:, 2]
    xy = slots[:, :2] + cars[:, 1:2] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    return np.concatenate([xy, yaw[:, None], cars[:, 2:]], 1)[cars[:, 0] > 0.5]


def raycasting_scene(meshes: _Meshes) -> tuple[o3d.t.geometry.RaycastingScene, np.ndarray, list[float], int]:
    """One RaycastingScene of all categories -> (scene, reflectivity per geometry id (G,), bounds xmin ymin zmin
    xmax ymax zmax, triangle count)."""
    scene = o3d.t.geometry.RaycastingScene()
    reflectivity, lo, hi, num_triangles = {}, np.full(3, np.inf), np.full(3, -np.inf), 0
    for category, value in REFLECTIVITY.items():
        vertices, triangles = meshes.merged(category)
        if len(triangles):
            lo, hi = np.minimum(lo, vertices.min(0)), np.maximum(hi, vertices.max(0))
            num_triangles += len(triangles)
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(vertices.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(triangles.astype(np.int32))
            reflectivity[scene.add_triangles(mesh)] = value
    table = np.zeros(max(reflectivity) + 1, np.float32)  # geometry id -> reflectivity
    table[list(reflectivity)] = list(reflectivity.values())
    return scene, table, [*lo.tolist(), *hi.tolist()], num_triangles


class World:
    """The town of ``seed`` in ``session`` as one open3d RaycastingScene, scanned by a simulated LiDAR."""

    def __init__(
        self, config: WorldConfig | None = None, seed: int = 0, session: int = 0, lidar: LidarConfig | None = None
    ):
        self.config = config or WorldConfig()
        self.seed, self.session = seed, session
        self.grid = street_grid(seed, self.config)
        self.ground = Ground(seed, self.config)
        self.lidar = Lidar(lidar or LidarConfig())
        self._rng = _rng(seed, _SESSION + session, 1)  # sensor noise of scan() calls without their own rng
        self.cars = parked_cars(seed, session, self.grid, self.config)  # (K, 6)

        builder = _Builder(self.ground)
        self._add_static(builder)
        for x, y, yaw, length, width, height in self.cars:  # body and cabin
            u, n, origin = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)]), np.array([x, y])
            z, body = self.ground.height(origin[None])[0] + 0.25, 0.5 * height
            builder.box("car", origin, u, n, -length / 2, length / 2, -width / 2, width / 2, body, z0=z)
            builder.box(
                "car",
                origin,
                u,
                n,
                -0.25 * length,
                0.2 * length,
                -0.45 * width,
                0.45 * width,
                height - body - 0.25,
                z0=z + body,
            )

        self.scene, self._reflectivity, self.bounds, self.num_triangles = raycasting_scene(builder.meshes)

    @classmethod
    def from_config(cls, config: SimulationConfig) -> World:
        """The world, session and LiDAR of a simulation config."""
        return cls(config.world, config.seed, config.session, config.lidar)

    def _add_static(self, builder: _Builder) -> None:
        """Ground, buildings, walls, trees and poles: these depend on the seed only."""
        cfg, grid = self.config, self.grid
        xmin, ymin, xmax, ymax = grid.bounds
        gx = np.linspace(xmin, xmax, int(np.ceil((xmax - xmin) / cfg.ground_resolution)) + 1)
        gy = np.linspace(ymin, ymax, int(np.ceil((ymax - ymin) / cfg.ground_resolution)) + 1)
        xy = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
        idx = np.arange(len(xy)).reshape(len(gx), len(gy))
        a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
        triangles = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        builder.meshes.add("ground", np.concatenate([xy, self.ground.height(xy)[:, None]], 1), triangles)

        rng = _rng(self.seed, _BUILDINGS)
        for i, j in np.ndindex(*grid.kind.shape):
            _build_block(builder, grid, i, j, rng, cfg)
        if cfg.margin_frontage:
            _build_margin_frontages(builder, grid, _rng(self.seed, _MARGIN), cfg)

        rng = _rng(self.seed, _TREES)
        hw = grid.half_width
        for i, j in np.ndindex(*grid.kind.shape):
            if grid.kind[i, j] == FIELD:
                area = (grid.xs[i] + hw, grid.ys[j] + hw, grid.xs[i + 1] - hw, grid.ys[j + 1] - hw)
                _open_trees(builder, area, rng, cfg.open_tree_density)
        x0, x1, y0, y1 = grid.xs[0] - hw, grid.xs[-1] + hw, grid.ys[0] - hw, grid.ys[-1] + hw
        for area in ((xmin, ymin, xmax, y0), (xmin, y1, xmax, ymax), (xmin, y0, x0, y1), (x1, y0, xmax, y1)):
            _open_trees(builder, area, rng, cfg.open_tree_density)  # the margin around the outer streets
        kerb = cfg.lanes_per_direction * cfg.lane_width + cfg.parking_width
        for a, b, u, n, kind in _street_sides(grid):
            if kind != URBAN:
                continue
            length = np.linalg.norm(b - a)
            if rng.random() < cfg.street_tree_probability:
                for s in np.arange(hw + rng.uniform(2.0, 8.0), length - hw, rng.uniform(8.0, 14.0)):
                    builder.tree(a + s * u + (kerb + 1.0) * n, rng)
            if rng.random() < 0.5:  # street lights on this side
                height = rng.uniform(6.0, 9.0)
                for s in np.arange(hw + rng.uniform(0.0, 10.0), length - hw, rng.uniform(28.0, 40.0)):
                    builder.pole(a + s * u + (kerb + 0.4) * n, height)

    def scan(self, pose: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Scan from ``pose`` (4x4 T_world_sensor) -> (N, 4) float32 x y z intensity in the sensor frame."""
        return self.lidar.scan(self.scene, self._reflectivity, pose, self._rng if rng is None else rng)
