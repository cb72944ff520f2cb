"""Static figures: top-down trajectories with loop edges, recall curves, training loss.

Figures are built with ``matplotlib.figure.Figure`` (no pyplot, no display, no global state) and rendered
by Agg; the format follows the file suffix (.png, .pdf, .svg). Files are written atomically.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from pgat_slam.io.poses import atomic_write

ACCEPTED_COLOR = "tab:green"
REJECTED_COLOR = "tab:red"
REFERENCE_COLOR = "0.35"


def _xyz(name: str, x: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses or (N, 3) positions -> (N, 3)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 3 and x.shape[1:] == (4, 4):
        return x[:, :3, 3]
    if x.ndim == 2 and x.shape[1] == 3:
        return x
    raise ValueError(f"trajectory {name!r} must be (N, 4, 4) poses or (N, 3) positions, got shape {x.shape}")


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 150, **kwargs) -> None:
    """Write ``fig`` atomically; a PNG carries pgat-slam's Software text, by which a later ``--overwrite``
    recognises it as a file pgat-slam wrote (``pgat_slam.io.output_files``)."""
    from pgat_slam.io.output_files import PNG_SOFTWARE

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {"Software": PNG_SOFTWARE} if fmt == "png" else None
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format=fmt, dpi=dpi, metadata=metadata, **kwargs)


def _save(fig: Figure, path: str | os.PathLike) -> None:
    save_figure(fig, path, dpi=150, bbox_inches="tight")


def plot_trajectories(
    path: str | os.PathLike,
    trajectories: Mapping[str, np.ndarray],
    reference: np.ndarray | None = None,
    loops: Sequence[tuple] = (),
    title: str = "",
) -> Figure:
    """Top-down (x-y, equal aspect) plot of named trajectories, an optional reference (dashed grey) and loop
    edges ``(position_i (3,), position_j (3,), kept[, group])``: kept solid, rejected dotted. Edges with a
    group (a back end's name) take the colour of the trajectory of that name and get one legend entry per
    group and kind; edges without one are drawn green (kept) and red (rejected). Returns the figure."""
    if not trajectories and reference is None:
        raise ValueError("plot_trajectories needs at least one trajectory or a reference")
    fig = Figure(figsize=(7, 7))
    ax = fig.add_subplot()
    if reference is not None:
        ref = _xyz("reference", reference)
        ax.plot(ref[:, 0], ref[:, 1], "--", color=REFERENCE_COLOR, lw=1.2, label="reference")
    colors = {}
    for name, traj in trajectories.items():
        xyz = _xyz(name, traj)
        (line,) = ax.plot(xyz[:, 0], xyz[:, 1], lw=1.2, label=name)
        colors[name] = line.get_color()
    groups = list(dict.fromkeys(edge[3] if len(edge) > 3 else None for edge in loops))
    for group in groups:
        for kept, style, kind in [(True, "-", "kept loops"), (False, ":", "rejected loops")]:
            segments = [(np.asarray(e[0])[:2], np.asarray(e[1])[:2]) for e in loops
                        if bool(e[2]) == kept and (e[3] if len(e) > 3 else None) == group]
            if not segments:
                continue
            color = colors.get(group, "0.2") if group is not None else (ACCEPTED_COLOR if kept else REJECTED_COLOR)
            label = f"{group}: {kind} ({len(segments)})" if group is not None else f"{kind} ({len(segments)})"
            ax.add_collection(LineCollection(segments, colors=color, linestyles=style, lw=1.0, label=label))
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    _save(fig, path)
    return fig


def plot_recall_curves(
    path: str | os.PathLike,
    curves: Mapping[str, tuple[Sequence[int], Sequence[float]]],
    title: str = "Recall@N",
) -> None:
    """Recall@N curves: ``curves[name] = (Ns, recalls in [0, 1])``."""
    if not curves:
        raise ValueError("plot_recall_curves needs at least one curve")
    fig = Figure(figsize=(6, 4.5))
    ax = fig.add_subplot()
    for name, (ns, recalls) in curves.items():
        ns, recalls = np.asarray(ns), np.asarray(recalls, dtype=np.float64)
        if ns.shape != recalls.shape or ns.ndim != 1:
            raise ValueError(
                f"curve {name!r}: Ns and recalls must be 1-D of equal length, got {ns.shape}, {recalls.shape}"
            )
        ax.plot(ns, recalls, marker="o", ms=3, label=name)
    ax.set_xlabel("N (top-N candidates)")
    ax.set_ylabel("recall")
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, lw=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title)
    _save(fig, path)


def plot_loss(
    path: str | os.PathLike, history: Mapping[str, Sequence[float]], title: str = "Training loss"
) -> None:
    """Loss per epoch: ``history[name] = values``, e.g. {"train": [...], "val": [...]}."""
    series = {name: np.asarray(v, dtype=np.float64) for name, v in history.items() if len(v)}
    if not series:
        raise ValueError("plot_loss needs a non-empty history")
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot()
    for name, values in series.items():
        ax.plot(np.arange(1, len(values) + 1), values, marker="o", ms=2, label=name)
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    _save(fig, path)
