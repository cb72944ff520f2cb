"""Rerun recording and static plots, checked by reading the outputs back."""

import os
import re
import subprocess
import sys

import numpy as np
import pytest
from matplotlib.image import imread

from pgat_slam.io.plots import plot_loss, plot_recall_curves, plot_trajectories
from conftest import chunks
from pgat_slam.io.visualization import GREEN, RED, RerunConfig, RerunLogger, dense_to_edges

def packed(rgb) -> str:
    """Rerun stores colours as one u32 RGBA."""
    r, g, b = rgb
    return str((r << 24) | (g << 16) | (b << 8) | 255)


def log_session(logger: RerunLogger, frames: int = 3) -> None:
    rng = np.random.default_rng(0)
    traj = np.tile(np.eye(4), (frames, 1, 1))
    traj[:, 0, 3] = np.arange(frames) * 2.0
    for f in range(frames):
        logger.set_frame(f)
        logger.log_pose(traj[f])
        logger.log_scan(traj[f], rng.normal(size=(500, 3)))
        logger.log_trajectory("odometry", traj[: f + 1], color=(255, 0, 0))
        logger.log_trajectory("reference", traj[: f + 1, :3, 3], color=(200, 200, 200))
        logger.log_keynodes(traj[: f + 1, :3, 3])
        logger.log_loop_edges(accepted=[(np.zeros(3), np.ones(3))], rejected=[(np.zeros(3), np.full(3, 5.0))])
        q, m = rng.normal(size=(6, 3)), rng.normal(size=(5, 3))
        logger.log_pgat_decision(
            q,
            m,
            dense_to_edges(rng.random((6, 6))),
            dense_to_edges(rng.random((5, 5))),
            dense_to_edges(rng.random((6, 5))),
            similarity=rng.random((6, 5)),
            best_prob=0.9,
        )


def test_recording_reads_back(tmp_path, rerun_cli):
    rrd = tmp_path / "run.rrd"
    cfg = RerunConfig(max_scan_points=100, top_k_edges=4)
    with RerunLogger(rrd, config=cfg) as logger:
        log_session(logger, frames=3)
        assert logger.writing_path.exists() and not rrd.exists()  # not final until closed
    assert rrd.exists() and not logger.writing_path.exists() and not logger.partial_path.exists()
    rerun_cli("rrd", "verify", str(rrd))

    found = chunks(rerun_cli("rrd", "print", "-vvv", str(rrd)))
    for entity in [
        "/world/trajectory/odometry",
        "/world/trajectory/reference",
        "/world/loops/accepted",
        "/world/loops/rejected",
        "/world/pgat/attention/intra_a",
        "/world/pgat/attention/intra_b",
        "/world/pgat/attention/inter",
        "/world/pgat/query",
        "/world/pgat/match",
        "/world/scan",
        "/world/sensor",
        "/world/keynodes",
        "/pgat/graph",
        "/pgat/similarity",
        "/scores/best_prob",
    ]:
        assert entity in found, f"{entity} missing from the recording"
    assert any(
        "ViewBlueprint:class_identifier" in c for e, cs in found.items() if e.startswith("/view") for c in cs
    )

    accepted, rejected = "".join(found["/world/loops/accepted"]), "".join(found["/world/loops/rejected"])
    assert packed(GREEN) in accepted and packed(RED) not in accepted
    assert packed(RED) in rejected and "[5.0, 5.0, 5.0]" in rejected
    assert "GraphEdges:edges" in found["/pgat/graph"][0] and "Image:buffer" in found["/pgat/similarity"][0]


def test_strongest_attention_edges_only(tmp_path, rerun_cli):
    rrd = tmp_path / "k.rrd"
    q = np.stack([np.arange(4.0), np.zeros(4), np.zeros(4)], 1)  # query node i at (i, 0, 0)
    m = q + [0.0, 10.0, 0.0]
    intra_a = np.ones((4, 4)) + 9 * np.eye(4)  # self-attention strongest: must be skipped
    intra_a[1, 2] = 5.0
    inter = np.ones((4, 4))
    inter[3, 0] = 2.0
    with RerunLogger(rrd, config=RerunConfig(top_k_edges=1)) as logger:
        logger.set_frame(0)
        logger.log_pgat_decision(
            q, m, dense_to_edges(intra_a), dense_to_edges(np.eye(4)), dense_to_edges(inter), np.eye(4), 1.0
        )
    found = chunks(rerun_cli("rrd", "print", "-vvv", str(rrd)))
    assert "[[[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]]" in found["/world/pgat/attention/intra_a"][0]
    assert "[[[3.0, 0.0, 0.0], [0.0, 10.0, 0.0]]]" in found["/world/pgat/attention/inter"][0]


def test_interrupted_run_leaves_only_partial(tmp_path, rerun_cli):
    rrd = tmp_path / "run.rrd"
    with pytest.raises(RuntimeError):
        with RerunLogger(rrd) as logger:
            log_session(logger, frames=1)
            raise RuntimeError("interrupted")
    assert not rrd.exists() and logger.partial_path.exists() and logger.partial_path.name == "run.partial.rrd"
    assert "/world/loops/accepted" in chunks(rerun_cli("rrd", "print", str(logger.partial_path)))


def test_bad_input():
    with pytest.raises(ValueError, match="rrd_path"):
        RerunLogger(None, spawn=False)


def test_bad_logger_input(tmp_path):
    with RerunLogger(tmp_path / "x.rrd") as logger:
        with pytest.raises(ValueError, match="similarity must have shape"):
            logger.log_pgat_decision(
                np.zeros((3, 3)), np.zeros((2, 3)), dense_to_edges(np.ones((3, 3))),
                dense_to_edges(np.ones((2, 2))), dense_to_edges(np.ones((3, 2))), np.ones((2, 3)), 0.5,
            )  # fmt: skip
        with pytest.raises(ValueError, match="outside"):
            logger.log_pgat_decision(
                np.zeros((3, 3)), np.zeros((2, 3)), (np.array([[0, 5]]), np.array([1.0])),
                dense_to_edges(np.ones((2, 2))), dense_to_edges(np.ones((3, 2))), np.ones((3, 2)), 0.5,
            )  # fmt: skip
        with pytest.raises(ValueError, match="trajectory name"):
            logger.log_trajectory("has space", np.zeros((2, 3)))


def colour_fraction(png, rgb, tol=0.08) -> float:
    img = imread(png)[..., :3]
    return float(np.mean(np.all(np.abs(img - np.asarray(rgb)) < tol, axis=-1)))


def test_plot_trajectories_draws_loop_colours(tmp_path):
    t = np.linspace(0, 2 * np.pi, 100)
    ref = np.stack([20 * np.cos(t), 20 * np.sin(t), np.zeros_like(t)], 1)
    est = np.tile(np.eye(4), (100, 1, 1))
    est[:, :3, 3] = ref * 1.05
    png = tmp_path / "traj.png"
    accepted = [(ref[i], ref[i + 50], True) for i in range(0, 50, 5)]
    rejected = [(ref[i], ref[(i + 25) % 100], False) for i in range(0, 100, 10)]
    plot_trajectories(png, {"odometry": est}, reference=ref, loops=accepted + rejected, title="t")
    green = colour_fraction(png, (0.173, 0.627, 0.173))  # tab:green
    red = colour_fraction(png, (0.839, 0.153, 0.157))  # tab:red
    assert green > 1e-3 and red > 1e-4
    plot_trajectories(png, {"odometry": est}, loops=rejected)
    assert colour_fraction(png, (0.173, 0.627, 0.173)) == 0.0
    assert [p.name for p in tmp_path.iterdir()] == ["traj.png"]  # no temp files left
    with pytest.raises(ValueError, match="odometry"):
        plot_trajectories(png, {"odometry": np.zeros((5, 2))})


def test_recall_and_loss_plots(tmp_path):
    plot_recall_curves(
        tmp_path / "recall.pdf", {"pgat": ([1, 5, 10], [0.5, 0.8, 0.9]), "sc": ([1, 5], [0.3, 0.6])}
    )
    assert (tmp_path / "recall.pdf").read_bytes()[:4] == b"%PDF"
    plot_loss(tmp_path / "loss.png", {"train": [1.0, 0.5, 0.3], "val": [1.1, 0.7, 0.6]})
    assert imread(tmp_path / "loss.png").shape[0] > 100
    with pytest.raises(ValueError, match="Ns and recalls"):
        plot_recall_curves(tmp_path / "r.png", {"x": ([1, 2], [0.5])})
    with pytest.raises(ValueError, match="non-empty"):
        plot_loss(tmp_path / "l.png", {"train": []})


def test_pipeline_logger_decimates_scans(tmp_path, monkeypatch):
    """Keynode scans at their own resolution (world/keynode_scan), every n-th other scan subsampled
    (world/scan), and ``rerun_everything`` logging every scan with every point."""
    from types import SimpleNamespace

    import pgat_slam.io.visualization as vis
    from pgat_slam.config import Config
    from pipelines.rerun_log import PipelineRerunLogger

    logged: list[tuple[int, str, int]] = []  # (frame, entity, points)
    frame = {"i": -1}
    real_points = vis.rr.Points3D

    def spy(positions, **kwargs):
        frame["n"] = len(positions)
        return real_points(positions, **kwargs)

    monkeypatch.setattr(vis.rr, "Points3D", spy)

    def replay(cfg, name):
        logger = PipelineRerunLogger(tmp_path / f"{name}.rrd", spawn=False, config=cfg)
        real_log = logger.rr.rec.log

        def log(entity, *args, **kwargs):
            if entity in ("world/scan", "world/keynode_scan"):
                logged.append((frame["i"], entity, frame["n"]))
            return real_log(entity, *args, **kwargs)

        logger.rr.rec.log = log
        front = SimpleNamespace(odom_poses=[], keynode_scans=[])
        pipe = SimpleNamespace(front=front, backends=[])
        rng = np.random.default_rng(0)
        for i in range(30):
            frame["i"] = i
            pose = np.eye(4)
            pose[0, 3] = i
            front.odom_poses.append(pose)
            if i % 7 == 0:
                front.keynode_scans.append(i)
            logger.log_scan_step(pipe, i, pose, rng.normal(size=(5000, 3)), i % 7 == 0)
        logger.close()

    cfg = Config()
    cfg.output.rerun_scan_every, cfg.output.rerun_scan_points, cfg.output.rerun_keynode_points = 4, 300, 0
    replay(cfg, "default")
    keynodes = [(i, n) for i, e, n in logged if e == "world/keynode_scan"]
    scans = [(i, n) for i, e, n in logged if e == "world/scan"]
    assert keynodes == [(i, 5000) for i in range(0, 30, 7)]
    assert scans == [(i, 300) for i in range(30) if i % 4 == 0 and i % 7]
    logged.clear()
    cfg.output.rerun_everything = True
    replay(cfg, "everything")
    assert sorted(i for i, _, _ in logged) == list(range(30)) and {n for _, _, n in logged} == {5000}
    assert (tmp_path / "everything.rrd").stat().st_size > 3 * (tmp_path / "default.rrd").stat().st_size
