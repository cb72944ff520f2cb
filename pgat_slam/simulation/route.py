"""The driven route: a fixed figure on a 2x2-block part of the street grid, placed and oriented by a route seed."""

from __future__ import annotations

import numpy as np

from pgat_slam.simulation.config import SimulationConfig
from pgat_slam.simulation.world import URBAN, Ground, StreetGrid, street_grid

# One cycle of the route over the nodes (i, j) of 2x2 blocks, with the lane of each edge (0 = kerb side).
# Right-hand traffic, no U-turns. Edges 0-7 are a lap around the outside; then it drives (0,0)->(1,0) again
# (same direction, same lane), the middle streets (new), (1,2)->(2,2)->(2,1) (opposite direction) and
# (0,1)->(0,0) again in the inner lane (same direction, lateral offset). The cycle repeats if the length asks.
_NODES = [(0, 0), (1, 0), (2, 0), (2, 1), (2, 2), (1, 2), (0, 2), (0, 1),
          (0, 0), (1, 0), (1, 1), (1, 2), (2, 2), (2, 1), (1, 1), (0, 1), (0, 0)]  # fmt: skip
_LANES = [0] * 15 + [1]  # lane of the edge _NODES[k] -> _NODES[k + 1]
# The "block" figure: one lap around a single block in the kerb lane, repeated. Its first revisit comes after
# one block's perimeter, so a short drive holds a loop closure early and then keeps driving known streets.
_BLOCK_NODES = [(0, 0), (1, 0), (1, 1), (0, 1), (0, 0)]
_BLOCK_LANES = [0] * 4
_FIGURES = {"town": (_NODES, _LANES), "block": (_BLOCK_NODES, _BLOCK_LANES)}
_ROUTE_STREAM = 77
_DETOUR_STREAM = 5


def _urban_sides(grid: StreetGrid, a: np.ndarray, b: np.ndarray) -> int:
    """How many of the two blocks beside the street a -> b (node indices) are URBAN."""
    lo = np.minimum(a, b)
    beside = [lo - [0, 1], lo] if a[1] == b[1] else [lo - [1, 0], lo]  # (i, j) of the blocks on either side
    nx, ny = grid.kind.shape
    return sum(0 <= i < nx and 0 <= j < ny and grid.kind[i, j] == URBAN for i, j in beside)


def _placements(grid: StreetGrid, figure: list[tuple[int, int]]) -> list[np.ndarray]:
    """Every placement of the figure on the grid: the node indices (K, 2) of each of its 8 symmetries (4 turns,
    mirrored or not) at each shift that fits."""
    size = int(np.max(figure))  # the figure spans size x size blocks
    out = []
    for turns in range(4):
        for mirror in (False, True):
            c = np.array(figure, float) - 0.5 * size  # (K, 2) centred on the figure's middle
            if mirror:
                c[:, 1] *= -1
            for _ in range(turns):
                c = np.stack([-c[:, 1], c[:, 0]], 1)
            for ox in range(len(grid.xs) - size):
                for oy in range(len(grid.ys) - size):
                    out.append(np.rint(c + 0.5 * size).astype(int) + [ox, oy])
    return out


def _streets(grid: StreetGrid, ij: np.ndarray, length: float) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """The directed streets (node a, node b) of a placement that a route of ``length`` m drives: from the middle of
    the first edge on, the cycle repeated as often as needed."""
    xy = np.stack([grid.xs[ij[:, 0]], grid.ys[ij[:, 1]]], 1)
    edge = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    out, driven, k = [], -0.5 * edge[0], 0
    while driven < length:
        out.append((tuple(ij[k].tolist()), tuple(ij[k + 1].tolist())))
        driven += edge[k]
        k = (k + 1) % len(edge)
    return out


def _detour_kind(base: list, other: list) -> tuple[float, int]:
    """Share of ``other``'s streets (undirected) that ``base`` drives too, and how they are driven: 2 = some the
    same way and some the other way, 1 = all the other way, 0 = all the same way."""
    undirected = {frozenset(e) for e in base}
    shared = {frozenset(e): e in base for e in other if frozenset(e) in undirected}
    same, opposite = any(shared.values()), not all(shared.values())
    return len(shared) / len({frozenset(e) for e in other}), 2 if same and opposite else int(opposite)


def _placed_nodes(
    grid: StreetGrid, variant: int, seed: int, figure: list[tuple[int, int]] = _NODES, detour: int = 0,
    length: float = np.inf,
) -> np.ndarray:
    """The cycle's nodes as world xy (K, 2): one of 8 symmetries of the figure at some place on the grid, drawn
    by the route seed among those whose first street is most built-up (odometry starts from rest there).

    A detour k >= 1 is drawn by k among the placements whose first ``length`` m share 25-75 % of the streets
    of the variant's first ``length`` m: first those that drive some shared streets the same way and some the
    other way, then those that drive them all the other way, then the rest; the most built-up first street first."""
    places = _placements(grid, figure)
    rng = np.random.default_rng([seed, _ROUTE_STREAM, variant])
    best, best_score = None, -1
    for k in rng.permutation(len(places)):
        if (score := _urban_sides(grid, places[k][0], places[k][1])) > best_score:
            best, best_score = places[k], score
    if detour:
        base = _streets(grid, best, length)
        kinds = [_detour_kind(base, _streets(grid, ij, length)) for ij in places]
        others = [(ij, kind) for ij, (share, kind) in zip(places, kinds) if 0.25 <= share <= 0.75]
        if not others:
            raise ValueError(f"route variant {variant} of world {seed}: no other placement of the figure shares "
                             f"25-75 % of the streets of its first {length:g} m")
        rng = np.random.default_rng([seed, _ROUTE_STREAM, variant, _DETOUR_STREAM, detour])
        best, best_score = None, (-1, -1)
        for k in rng.permutation(len(others)):
            ij, kind = others[k]
            if (score := (kind, _urban_sides(grid, ij[0], ij[1]))) > best_score:
                best, best_score = ij, score
    return np.stack([grid.xs[best[:, 0]], grid.ys[best[:, 1]]], 1)


def _lane_polyline(nodes: np.ndarray, lanes: list[int], offsets: list[float]) -> np.ndarray:
    """Vertices (M, 2) of the lane centre line: starts mid first edge, one vertex per turn."""
    u = np.diff(nodes, axis=0)
    u /= np.linalg.norm(u, axis=1, keepdims=True)  # (E, 2) edge directions
    right = np.stack([u[:, 1], -u[:, 0]], 1)
    d = np.array([offsets[lane] for lane in lanes])  # (E,) offset of each edge to the right of its direction
    vertices = [0.5 * (nodes[0] + nodes[1]) + d[0] * right[0]]
    for e in range(len(u) - 1):
        if np.dot(u[e], u[e + 1]) > 0.5:  # straight on (the figure changes lanes only at turns)
            continue
        vertices.append(nodes[e + 1] + d[e] * right[e] + d[e + 1] * right[e + 1])
    vertices.append(nodes[-1] + d[-1] * right[-1])
    return np.array(vertices)


def _corner(turn: float, radius: float, transition: float, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One corner that turns by ``turn`` (rad, left positive) along clothoid-arc-clothoid, in the frame where it
    starts at the origin heading along +x: the curvature ramps linearly from 0 to 1 / ``radius`` over
    ``transition`` m, stays there, and ramps back (turns too small for two full ramps are two shorter ramps).
    Returns dense (xy (M, 2), heading (M,), curvature (M,)), without the end point, and the tangent length: how
    far before the vertex (where the two straight roads meet) it starts, and after it ends."""
    a = abs(turn)
    ramp = min(transition, a * radius)  # each ramp turns by ramp / (2 radius)
    arc = radius * a - ramp  # length of the constant-curvature part
    total = 2 * ramp + arc
    n = max(int(np.ceil(total / step)), 2)
    ds = total / n
    s = (np.arange(n) + 0.5) * ds  # (n,) midpoints
    k = np.minimum(np.minimum(s, total - s) / max(ramp, 1e-12), 1.0) / radius if ramp > 0 else np.full(n, 1 / radius)
    h = np.concatenate([[0.0], np.cumsum(k * ds)])  # (n + 1,) heading at the sample points
    h *= a / h[-1]  # exact total turn despite the discretisation
    hm = 0.5 * (h[:-1] + h[1:])
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(ds * np.stack([np.cos(hm), np.sin(hm)], 1), axis=0)])  # (n + 1, 2)
    # the straight roads are y = 0 and the line through the end point along the end heading: they meet at x = T
    end, he = xy[-1], h[-1]
    tangent = end[0] - end[1] * np.cos(he) / np.sin(he)
    sign = np.sign(turn)
    curv = np.concatenate([[0.0], 0.5 * (k[:-1] + k[1:])]) * sign  # curvature at the sample points 0..n-1
    return xy[:-1] * [1.0, sign], h[:-1] * sign, curv, float(tangent)


def _arc_corner(turn: float, radius: float, room: float, step: float):
    """A circular fillet of ``radius`` (smaller where the roads beside it leave less than ``room`` m for it):
    (tangent length, place) where place(end, h0, u) gives its dense (xy, heading, curvature) in the world, from
    ``end`` (where it leaves the first road) along heading h0 = direction u (2,)."""
    r = min(radius, room / np.tan(abs(turn) / 2))
    trim = r * np.tan(abs(turn) / 2)

    def place(end: np.ndarray, h0: float, u: np.ndarray):
        left = np.array([-u[1], u[0]])
        centre = end + np.sign(turn) * r * left
        m = max(int(r * abs(turn) / step), 2)
        h = h0 + turn * np.arange(m) / m
        return centre + np.sign(turn) * r * np.stack([np.sin(h), -np.cos(h)], 1), h, np.full(m, np.sign(turn) / r)

    return trim, place


def _clothoid_corner(turn: float, radius: float, transition: float, room: float, step: float):
    """:func:`_corner` placed like :func:`_arc_corner`; a corner that needs more than ``room`` m of either road is
    scaled down as a whole (radius and transition alike: lengths scale, curvatures scale inversely)."""
    c_xy, c_h, c_k, tangent = _corner(turn, radius, transition, step)
    if tangent > room:
        f = room / tangent
        c_xy, c_h, c_k, tangent = _corner(turn, f * radius, f * transition, step)

    def place(end: np.ndarray, h0: float, u: np.ndarray):
        rot = np.array([[np.cos(h0), -np.sin(h0)], [np.sin(h0), np.cos(h0)]])
        return end + c_xy @ rot.T, h0 + c_h, c_k

    return tangent, place


def _smooth_path(vertices: np.ndarray, radius: float, step: float = 0.2,
                 transition: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Round each vertex -> dense (xy (P, 2), heading (P,), curvature (P,)): with a circular arc (``transition``
    0), or with clothoid-arc-clothoid corners whose curvature ramps over ``transition`` m (:func:`_corner`). A
    corner takes at most 45 % of either road beside it."""
    seg = np.diff(vertices, axis=0)
    length = np.linalg.norm(seg, axis=1)
    u = seg / length[:, None]
    xy, heading, curv = [], [], []
    start = vertices[0]
    for k in range(len(u)):
        h0 = np.arctan2(u[k, 1], u[k, 0])
        end, tangent, place = vertices[k + 1], 0.0, None
        if k + 1 < len(u):
            a, b = u[k], u[k + 1]
            turn = np.arctan2(a[0] * b[1] - a[1] * b[0], np.dot(a, b))  # signed, left positive
            room = 0.45 * min(length[k], length[k + 1])
            tangent, place = (_clothoid_corner(turn, radius, transition, room, step) if transition > 0
                              else _arc_corner(turn, radius, room, step))
            end = vertices[k + 1] - tangent * a
        n = max(int(np.linalg.norm(end - start) / step), 1)
        t = np.arange(n)[:, None] / n
        xy.append(start + t * (end - start))
        heading.append(np.full(n, h0))
        curv.append(np.zeros(n))
        if place is not None:
            c_xy, c_h, c_k = place(end, h0, u[k])
            xy.append(c_xy)
            heading.append(c_h)
            curv.append(c_k)
            start = vertices[k + 1] + tangent * u[k + 1]
    xy.append(vertices[-1][None])
    heading.append(np.array([np.arctan2(u[-1, 1], u[-1, 0])]))
    curv.append(np.zeros(1))
    return np.concatenate(xy), np.unwrap(np.concatenate(heading)), np.concatenate(curv)


def _speed_profile(s: np.ndarray, curvature: np.ndarray, config: SimulationConfig) -> np.ndarray:
    """Speed (P,) along the dense path: from 1 m/s up to cruise with smooth random slow-downs, slower in turns."""
    rc = config.route
    stream = [config.seed, _ROUTE_STREAM, rc.variant, 1] + ([rc.traffic] if rc.traffic else [])
    stream += [_DETOUR_STREAM, rc.detour] if rc.detour else []
    rng = np.random.default_rng(stream)
    lam, phase = rng.uniform([150.0, 50.0], [300.0, 110.0]), rng.uniform(0, 2 * np.pi, 2)
    slow = np.clip(
        0.5 + 0.35 * np.sin(2 * np.pi * s / lam[0] + phase[0]) + 0.25 * np.sin(2 * np.pi * s / lam[1] + phase[1]), 0, 1
    )
    v = rc.cruise_speed * (1.0 - rc.speed_variation * slow)
    v = np.minimum(v, np.sqrt(rc.lateral_accel / np.maximum(np.abs(curvature), 1e-9)))
    if rc.max_yaw_accel_dps2 is not None:  # yaw acceleration v^2 dk/ds: a driver steers slower the faster they go
        dk = np.abs(np.gradient(curvature, s))
        v = np.minimum(v, np.sqrt(np.deg2rad(rc.max_yaw_accel_dps2) / np.maximum(dk, 1e-12)))
    v[0] = min(v[0], 1.0)  # the car drives off from (almost) standstill
    ds = np.diff(s)
    for i in range(1, len(v)):  # accelerate at most rc.accel
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * rc.accel * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):  # brake at most rc.accel
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * rc.accel * ds[i]))
    return v


def poses_on_ground(xy: np.ndarray, heading: np.ndarray, ground: Ground, height: float) -> np.ndarray:
    """Sensor poses (N, 4, 4) T_world_sensor of a car at xy (N, 2) with heading (N,), tilted with the ground."""
    z_axis = ground.normal(xy)  # (N, 3)
    forward = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], 1)
    x_axis = forward - np.sum(forward * z_axis, 1, keepdims=True) * z_axis
    x_axis /= np.linalg.norm(x_axis, axis=1, keepdims=True)
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    poses[:, :3, :3] = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], 2)
    poses[:, :3, 3] = np.concatenate([xy, ground.smooth_height(xy)[:, None]], 1) + height * z_axis
    return poses


def route_poses(config: SimulationConfig) -> np.ndarray:
    """Ground-truth sensor poses (N, 4, 4) of the route, one per scan at config.route.rate_hz (no meshes built)."""
    wc, rc = config.world, config.route
    grid = street_grid(config.seed, wc)
    figure, lanes = _FIGURES[rc.figure]
    cycle = _placed_nodes(grid, rc.variant, config.seed, figure, rc.detour, rc.length)
    cycle_length = np.sum(np.linalg.norm(np.diff(cycle, axis=0), axis=1))
    repeats = int(np.ceil(rc.length / cycle_length)) + 1
    nodes = np.concatenate([cycle[:-1]] * repeats + [cycle[-1:]])
    offsets = [(wc.lanes_per_direction - 0.5 - min(k, wc.lanes_per_direction - 1)) * wc.lane_width for k in range(2)]
    vertices = _lane_polyline(nodes, lanes * repeats, offsets)
    xy, heading, curvature = _smooth_path(vertices, rc.turn_radius, transition=rc.transition_length)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    v = _speed_profile(s, curvature, config)

    dt, s_scan = 1.0 / rc.rate_hz, [0.0]  # arc length at each scan: midpoint integration of ds/dt = v(s)
    while (nxt := s_scan[-1] + dt * np.interp(s_scan[-1] + 0.5 * dt * np.interp(s_scan[-1], s, v), s, v)) <= rc.length:
        s_scan.append(nxt)
    s_scan = np.array(s_scan)
    xy_scan = np.stack([np.interp(s_scan, s, xy[:, 0]), np.interp(s_scan, s, xy[:, 1])], 1)
    return poses_on_ground(xy_scan, np.interp(s_scan, s, heading), Ground(config.seed, wc), config.lidar.mount_height)
