"""Rerun recording of a SLAM run: scans, trajectories, loop edges and P-GAT decisions.

Entity layout (timeline "frame"):
- ``world/scan``, ``world/sensor``, ``world/keynodes``, ``world/trajectory/<name>``
- ``world/loops/accepted`` (green), ``world/loops/rejected`` (red)
- ``world/pgat/query``, ``world/pgat/match``: the two subgraphs' nodes at their poses
- ``world/pgat/attention/{intra_a,intra_b,inter}``: the strongest attention edges, intra grey, inter blue,
  darker = stronger (as in the P-GAT paper's Fig. 6)
- ``pgat/graph``: the same subgraphs side by side as a 2-D graph; ``pgat/similarity``: the (N, M) similarity
  image; ``scores/best_prob``: the best pair probability per decision.

A recording is written under a hidden name beside ``rrd_path`` and renamed by ``close()``: to ``rrd_path``
when complete, else to ``<stem>.partial.rrd`` (``pgat_slam.io.output_files.partial_file``), so an interrupted
run never leaves, nor replaces, an .rrd that looks complete.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from matplotlib import colormaps
from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger(__name__)

APP_ID = "pgat-slam"
GREEN, RED = (40, 200, 60), (230, 40, 40)
QUERY_COLOR, MATCH_COLOR = (30, 120, 255), (255, 140, 0)
SCAN_COLOR, KEYNODE_COLOR = (170, 170, 170), (255, 215, 0)


class RerunConfig(BaseModel):
    """What the Rerun recording shows."""

    model_config = ConfigDict(extra="forbid")

    max_scan_points: int = Field(20_000, ge=0, description="scan points logged per frame (random subsample; 0 = all)")
    top_k_edges: int = Field(
        30, ge=1, description="strongest attention edges logged per type (intra a/b, inter)"
    )
    point_radius: float = Field(0.05, gt=0, description="m, radius of scan points")
    node_radius: float = Field(0.6, gt=0, description="m, radius of keynode and subgraph node markers")
    edge_radius: float = Field(0.15, gt=0, description="m, line radius of loop and strongest attention edges")


Edges = tuple[np.ndarray, np.ndarray]  # (E, 2) int node indices, (E,) float weights


def dense_to_edges(attention: np.ndarray) -> Edges:
    """(N, M) attention matrix -> all (row, col) edges and their weights."""
    attention = np.asarray(attention, dtype=np.float64)
    if attention.ndim != 2:
        raise ValueError(f"attention must be a 2-D matrix, got shape {attention.shape}")
    rows, cols = np.indices(attention.shape)
    return np.stack([rows.ravel(), cols.ravel()], 1), attention.ravel()


def _positions(name: str, x: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses or (N, 3) positions -> (N, 3) float32."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 3 and x.shape[1:] == (4, 4):
        x = x[:, :3, 3]
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 4, 4) poses or (N, 3) positions, got shape {x.shape}")
    return x.astype(np.float32)


def _pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"pose must be 4x4, got shape {pose.shape}")
    return pose


def _segments(name: str, pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """[(p_i (3,), p_j (3,)), ...] -> (E, 2, 3) line segments."""
    seg = (
        np.asarray(pairs, dtype=np.float32).reshape(-1, 2, 3)
        if len(pairs)
        else np.zeros((0, 2, 3), np.float32)
    )
    if seg.shape[0] != len(pairs):
        raise ValueError(f"{name} must be a list of (position_i (3,), position_j (3,)) pairs")
    return seg


def _shades(weights: np.ndarray, light: tuple[int, int, int], dark: tuple[int, int, int]) -> np.ndarray:
    """(E,) weights -> (E, 3) uint8 colours from light (weakest) to dark (strongest)."""
    span = weights.max() - weights.min() if weights.size else 0.0
    w = (weights - weights.min()) / span if span > 0 else np.ones_like(weights)
    light_, dark_ = np.asarray(light, np.float64), np.asarray(dark, np.float64)
    return (light_ + w[:, None] * (dark_ - light_)).round().astype(np.uint8)


def _top_k(
    edges: Edges, n_from: int, n_to: int, k: int, name: str, drop_self: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The k strongest edges -> ((k, 2) indices, (k,) weights), strongest first."""
    idx, w = np.asarray(edges[0]), np.asarray(edges[1], dtype=np.float64)
    idx = idx.reshape(-1, 2) if idx.size else np.zeros((0, 2), np.int64)
    if len(idx) != len(w):
        raise ValueError(f"{name}: {len(idx)} edges but {len(w)} weights")
    if len(idx) and (idx.min() < 0 or idx[:, 0].max() >= n_from or idx[:, 1].max() >= n_to):
        raise ValueError(f"{name}: edge index outside the {n_from} x {n_to} nodes")
    if drop_self:  # a node attending to itself draws no line
        keep = idx[:, 0] != idx[:, 1]
        idx, w = idx[keep], w[keep]
    order = np.argsort(-w, kind="stable")[:k]
    return idx[order].astype(np.int64), w[order]


class RerunLogger:
    """Logs a run to an .rrd file and/or a spawned viewer (app id "pgat-slam").

    Use as a context manager, or call ``close()``; ``close(complete=False)`` (or an exception inside the
    ``with``) keeps the recording only as ``<stem>.partial.rrd``.
    """

    def __init__(
        self,
        rrd_path: str | os.PathLike | None = None,
        spawn: bool = False,
        config: RerunConfig | None = None,
    ):
        if rrd_path is None and not spawn:
            raise ValueError("RerunLogger needs an rrd_path, spawn=True, or both")
        self.cfg = config or RerunConfig()
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        self._rng = np.random.default_rng(0)
        self._closed = False
        self.rec = rr.RecordingStream(APP_ID)
        sinks: list = []
        if spawn:
            self.rec.spawn(connect=False)  # start a viewer; the GrpcSink below connects to it
            sinks.append(rr.GrpcSink())
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.writing_path)))
        self.rec.set_sinks(*sinks)
        self.rec.send_blueprint(self.blueprint())

    @property
    def writing_path(self) -> Path:
        """Where the recording is written until ``close()``."""
        assert self.rrd_path is not None
        return self.rrd_path.with_name(f".{self.rrd_path.name}.writing-{os.getpid()}")

    @property
    def partial_path(self) -> Path:
        """Where an incomplete recording is left."""
        from pgat_slam.io.output_files import partial_file

        assert self.rrd_path is not None
        return partial_file(self.rrd_path)

    @staticmethod
    def blueprint() -> rrb.Blueprint:
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="World"),
                rrb.Vertical(
                    rrb.GraphView(origin="pgat/graph", name="P-GAT subgraphs"),
                    rrb.Spatial2DView(origin="pgat/similarity", name="P-GAT similarity (query x match)"),
                    rrb.TimeSeriesView(origin="scores", name="Scores"),
                ),
                column_shares=[2, 1],
            ),
            collapse_panels=True,
        )

    # -- time and world ------------------------------------------------------------------------------------

    def set_frame(self, i: int) -> None:
        self.rec.set_time("frame", sequence=int(i))

    def log_scan(self, pose: np.ndarray, points: np.ndarray, max_points: int | None = None,
                 entity: str = "world/scan") -> None:
        """A scan (N, 3) in the sensor frame, drawn in the world frame at ``entity``.

        At most ``max_points`` points (random subsample; None = ``max_scan_points``, 0 = every point). The
        points are most of a recording's bytes: 12 per point.
        """
        pose, points = _pose(pose), np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {points.shape}")
        limit = self.cfg.max_scan_points if max_points is None else max_points
        if 0 < limit < len(points):
            points = points[self._rng.choice(len(points), limit, replace=False)]
        world = points @ pose[:3, :3].T + pose[:3, 3]
        self.rec.log(
            entity,
            rr.Points3D(world.astype(np.float32), colors=SCAN_COLOR, radii=self.cfg.point_radius),
        )

    def log_pose(self, pose: np.ndarray) -> None:
        """Current sensor pose as a transform with axes at ``world/sensor``."""
        pose = _pose(pose)
        self.rec.log(
            "world/sensor",
            rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]),
            rr.TransformAxes3D(axis_length=2.0),
        )

    def log_trajectory(
        self, name: str, poses: np.ndarray, color: tuple[int, int, int] = (255, 255, 255)
    ) -> None:
        """A whole trajectory (N, 4, 4) or (N, 3) as one line at ``world/trajectory/<name>``.

        Each call stores the full line: log growing trajectories every few frames, not every frame.
        """
        if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
            raise ValueError(f"trajectory name {name!r} must be letters, digits, '_' or '-'")
        self.rec.log(
            f"world/trajectory/{name}", rr.LineStrips3D([_positions(name, poses)], colors=color, radii=0.1)
        )

    def log_keynodes(self, positions: np.ndarray) -> None:
        self.rec.log(
            "world/keynodes",
            rr.Points3D(
                _positions("keynode positions", positions), colors=KEYNODE_COLOR, radii=self.cfg.node_radius
            ),
        )

    def log_loop_edges(
        self, accepted: list[tuple[np.ndarray, np.ndarray]], rejected: list[tuple[np.ndarray, np.ndarray]]
    ) -> None:
        """All loop edges so far as (p_i (3,), p_j (3,)) pairs: accepted green, rejected red."""
        r = self.cfg.edge_radius
        self.rec.log(
            "world/loops/accepted", rr.LineStrips3D(_segments("accepted", accepted), colors=GREEN, radii=r)
        )
        self.rec.log(
            "world/loops/rejected", rr.LineStrips3D(_segments("rejected", rejected), colors=RED, radii=r)
        )

    # -- P-GAT ---------------------------------------------------------------------------------------------

    def log_pgat_decision(
        self,
        query_positions: np.ndarray,
        match_positions: np.ndarray,
        intra_a: Edges,
        intra_b: Edges,
        inter: Edges,
        similarity: np.ndarray,
        best_prob: float,
    ) -> None:
        """One P-GAT comparison of a query subgraph (N nodes) with a match subgraph (M nodes).

        query_positions (N, 3) / match_positions (M, 3) in the world frame; intra_a edges index query nodes,
        intra_b match nodes, inter (query, match) pairs, each with attention weights (see ``dense_to_edges``);
        similarity (N, M) pair probabilities in [0, 1] (or any scores: then min-max scaled).
        """
        qa, mb = (
            _positions("query_positions", query_positions),
            _positions("match_positions", match_positions),
        )
        n, m = len(qa), len(mb)
        sim = np.asarray(similarity, dtype=np.float64)
        if sim.shape != (n, m):
            raise ValueError(
                f"similarity must have shape ({n}, {m}) for {n} query and {m} match nodes, got {sim.shape}"
            )
        k = self.cfg.top_k_edges
        ia, wa = _top_k(intra_a, n, n, k, "intra_a", drop_self=True)
        ib, wb = _top_k(intra_b, m, m, k, "intra_b", drop_self=True)
        ix, wx = _top_k(inter, n, m, k, "inter", drop_self=False)

        self.rec.log("world/pgat/query", rr.Points3D(qa, colors=QUERY_COLOR, radii=self.cfg.node_radius))
        self.rec.log("world/pgat/match", rr.Points3D(mb, colors=MATCH_COLOR, radii=self.cfg.node_radius))
        grey = ((200, 200, 200), (40, 40, 40))
        blue = ((170, 200, 255), (0, 40, 200))
        for name, idx, w, a, b, shades in [
            ("intra_a", ia, wa, qa, qa, grey),
            ("intra_b", ib, wb, mb, mb, grey),
            ("inter", ix, wx, qa, mb, blue),
        ]:
            strips = np.stack([a[idx[:, 0]], b[idx[:, 1]]], 1)  # (k, 2, 3)
            self.rec.log(
                f"world/pgat/attention/{name}",
                rr.LineStrips3D(strips, colors=_shades(w, *shades), radii=self.cfg.edge_radius),
            )

        # 2-D graph: subgraphs side by side, each centred, match to the right of the query.
        q2, m2 = qa[:, :2] - qa[:, :2].mean(0), mb[:, :2] - mb[:, :2].mean(0)
        gap = float(np.ptp(q2[:, 0]) / 2 + np.ptp(m2[:, 0]) / 2) * 1.3 + 10.0
        ids = [f"q{i}" for i in range(n)] + [f"m{j}" for j in range(m)]
        self.rec.log(
            "pgat/graph",
            rr.GraphNodes(
                ids,
                positions=np.concatenate([q2, m2 + [gap, 0.0]]),
                colors=[QUERY_COLOR] * n + [MATCH_COLOR] * m,
                labels=ids,
            ),
            rr.GraphEdges(
                [(f"q{i}", f"q{j}") for i, j in ia]
                + [(f"m{i}", f"m{j}") for i, j in ib]
                + [(f"q{i}", f"m{j}") for i, j in ix],
                graph_type="undirected",
            ),
        )

        lo, hi = (
            (0.0, 1.0) if sim.size and sim.min() >= 0 and sim.max() <= 1 else (np.nanmin(sim), np.nanmax(sim))
        )
        scaled = np.clip((sim - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
        image = (colormaps["viridis"](scaled)[..., :3] * 255).round().astype(np.uint8)  # (N, M, 3)
        self.rec.log("pgat/similarity", rr.Image(image, magnification_filter="Nearest"))
        self.rec.log("scores/best_prob", rr.Scalars(float(best_prob)))

    # -- end -----------------------------------------------------------------------------------------------

    def close(self, complete: bool = True) -> None:
        """Flush and close the sinks; the recording becomes ``rrd_path`` when ``complete``, else ``partial_path``."""
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.flush(timeout_sec=30.0)
        except RuntimeError as e:  # e.g. the spawned viewer was closed; the file sink is still flushed below
            log.warning("Rerun flush failed: %s", e)
        self.rec.disconnect()
        if self.rrd_path is not None and self.writing_path.exists():
            os.replace(self.writing_path, self.rrd_path if complete else self.partial_path)

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(complete=exc_type is None)
