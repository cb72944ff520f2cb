"""`train --kitti-bev` and `eval --kitti-bev --json` on a tiny KITTI-BEV-format folder made on the fly."""

import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from pgat_slam.learning.bev import KittiAugmentConfig, kitti_training_runs
from pgat_slam.learning.settings import KITTI_ENCODER
from pipelines.cli import app

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def fake_kitti(folder, frames: int = 160, radius: float = 40.0):
    """Two laps of a circle (revisits), 1.7 m per frame; each image: blobs fixed in the world, seen from the pose."""
    (folder / "imgs").mkdir(parents=True)
    rng = np.random.default_rng(0)
    blobs = rng.uniform(-90, 90, (60, 2))  # world xy of landmarks
    lines = []
    for i in range(frames):
        a = 2 * np.pi * 2 * i / frames
        x, y, yaw = radius * np.cos(a), radius * np.sin(a), a + np.pi / 2
        c, s = np.cos(yaw), np.sin(yaw)
        lines.append(" ".join(f"{v:.6f}" for v in (c, -s, 0, x, s, c, 0, y, 0, 0, 1, 0)))
        rel = (blobs - [x, y]) @ np.array([[c, -s], [s, c]])  # sensor frame
        img = np.zeros((151, 151), np.uint8)
        px = np.round(rel / 0.4 + 75).astype(int)
        ok = (px >= 1) & (px < 150)
        ok = ok.all(1)
        for r, col in px[ok]:
            img[r - 1 : r + 2, col - 1 : col + 2] = 200
        Image.fromarray(img).save(folder / "imgs" / f"{i:06d}.png")
    (folder / "pose.txt").write_text("\n".join(lines) + "\n")
    return folder


def test_augmented_runs_differ_in_spacing_drops_and_drift(tmp_path):
    from pgat_slam.place.descriptors import DescriptorConfig, make_encoder

    seq = fake_kitti(tmp_path / "00")
    enc = make_encoder(DescriptorConfig(encoder="bev-polar"))
    runs = kitti_training_runs([seq], enc, KittiAugmentConfig(copies=3, seed=1))
    assert [r.name for r in runs] == ["kitti-00-aug0", "kitti-00-aug1", "kitti-00-aug2"]
    assert len({len(r) for r in runs}) > 1  # own spacing / drops per run
    gt = np.array([[float(v) for v in line.split()] for line in (seq / "pose.txt").read_text().splitlines()])
    frames = np.round(runs[0].timestamps * 10).astype(int)
    err = np.linalg.norm(runs[0].positions[:, :2] - gt[frames][:, [3, 7]], axis=1)
    assert 0.05 < err.mean() < 5.0  # drift-shaped error, metres, bounded


def test_validation_copies_are_drawn_like_the_evaluation(tmp_path):
    """The held-out copies come last and take keynodes as ``eval --kitti-bev`` does: every 5 m of
    travel, none dropped, ground-truth positions."""
    from pgat_slam.place.descriptors import DescriptorConfig, make_encoder
    from pgat_slam.learning.bev import load_kitti_bev
    from pgat_slam.learning.sim_keynodes import keynode_indices

    seq = fake_kitti(tmp_path / "00")
    enc = make_encoder(DescriptorConfig(encoder="bev-polar"))
    runs = kitti_training_runs([seq], enc, KittiAugmentConfig(copies=3, val_copies=2, seed=1))
    assert [r.name for r in runs] == ["kitti-00-aug0", "kitti-00-aug1", "kitti-00-aug2", "kitti-00-val0", "kitti-00-val1"]
    assert [r.name for r in kitti_training_runs([seq], enc, KittiAugmentConfig(copies=3, seed=1))] == [r.name for r in runs[:3]]
    _, poses = load_kitti_bev(seq)
    every_5m = len(keynode_indices(poses, 5.0))
    for run in runs[3:]:
        frames = np.round(run.timestamps * 10).astype(int)
        np.testing.assert_allclose(run.positions, poses[frames, :3, 3])  # no drift
        assert abs(len(run) - every_5m) <= 1  # none dropped, the evaluation's spacing
    assert any(abs(len(r) - every_5m) > 1 for r in runs[:3])  # the augmented ones are thinned or spaced apart


def test_train_and_eval_from_kitti_bev_folders(tmp_path):
    seq = fake_kitti(tmp_path / "00")
    cfg = tmp_path / "learn.yaml"
    cfg.write_text("train:\n  pairs_per_epoch: 32\n  batch_size: 16\n  val_pairs: 16\n  select_every: 1\n")
    ckpt = tmp_path / "k.pt"
    r = CliRunner().invoke(app, ["train", "--kitti-bev", str(seq), "--kitti-copies", "2", "--epochs", "1",
                                 "--config", str(cfg), "--device", "cpu", "--out", str(ckpt)])
    assert r.exit_code == 0, r.output
    info = json.loads(ckpt.with_suffix(".json").read_text())
    assert info["encoder"] == KITTI_ENCODER and info["data"]["kind"] == "kitti-bev"  # the route's default
    assert info["train_config"]["cross_run"] is False and info["selection"]["base"] >= 0
    assert info["train_config"]["calibrate_head"] is True
    assert info["train_config"]["select_protocols"] == "single-session"  # copies of one drive share their scans
    assert all("multi-session" not in e for e in info["selection"]["epochs"])
    names = [s["name"] for s in info["sequences"]]  # two augmented copies, then the held-out evaluation-like ones
    assert names == ["kitti-00-aug0", "kitti-00-aug1", "kitti-00-val0", "kitti-00-val1"]
    assert round(info["train_config"]["val_fraction"] * len(names)) == 2
    out = tmp_path / "report.json"
    r = CliRunner().invoke(app, ["eval", str(ckpt), "--kitti-bev", str(seq), "--protocol", "single-session",
                                 "--json", str(out), "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert rep["protocol"] == "single-session" and rep["base"]["num_queries"] > 0
    assert {"ar1", "ar1_percent", "num_queries"} <= set(rep["pgat"]) and rep["eval_config"]["radius"] == 25.0
    r = CliRunner().invoke(app, ["eval", str(ckpt), "--kitti-bev", str(tmp_path / "missing")])
    assert r.exit_code != 0 and "not a KITTI BEV folder" in r.output
    r = CliRunner().invoke(app, ["eval", str(ckpt), "--kitti-bev", str(seq), "--encoder", "scancontext"])
    assert r.exit_code != 0 and "encoder" in r.output


def test_kitti_training_with_simulated_drives_validates_on_the_last_simulated_runs(tmp_path, monkeypatch):
    """``--kitti-sim``: the simulated drives follow the KITTI copies, so whole-run validation holds out
    simulated runs (never a keynode draw of the training drive)."""
    import pipelines.train as train_mod
    from pgat_slam.place.descriptors import encoder_config, make_encoder

    asked = {}
    sim_folder = fake_kitti(tmp_path / "sim")  # stands in for simulated drives (they too hold revisits)

    def fake_simulated_data(worlds, sessions, variants, encoder, **kw):
        asked.update(worlds=list(worlds), sessions=sessions, variants=variants, encoder=encoder)
        runs = kitti_training_runs([sim_folder], make_encoder(encoder_config(encoder)), KittiAugmentConfig(copies=3, seed=5))
        for k, run in enumerate(runs):
            run.name = run.run_id = f"sim-seed{worlds[-1]}-session0-variant{k}"
        return runs

    monkeypatch.setattr(train_mod, "simulated_data", fake_simulated_data)
    seq = fake_kitti(tmp_path / "00")
    cfg = tmp_path / "learn.yaml"
    cfg.write_text("train:\n  pairs_per_epoch: 32\n  batch_size: 16\n  val_pairs: 16\n  select_every: 1\n")
    ckpt = tmp_path / "k.pt"
    r = CliRunner().invoke(app, ["train", "--kitti-bev", str(seq), "--kitti-copies", "2", "--kitti-sim", "--worlds", "3,4",
                                 "--sessions", "1", "--variants", "1", "--epochs", "1", "--config", str(cfg),
                                 "--device", "cpu", "--out", str(ckpt)])
    assert r.exit_code == 0, r.output
    assert asked == {"worlds": [3, 4], "sessions": 1, "variants": 1, "encoder": KITTI_ENCODER}
    info = json.loads(ckpt.with_suffix(".json").read_text())
    names = [s["name"] for s in info["sequences"]]
    assert names[:2] == ["kitti-00-aug0", "kitti-00-aug1"] and not names[-1].startswith("kitti")
    assert info["data"]["simulation"]["worlds"] == [3, 4] and info["train_config"]["val_split"] == "run"
    r = CliRunner().invoke(app, ["train", "--kitti-sim", "--epochs", "1", "--out", str(tmp_path / "x.pt")])
    assert r.exit_code != 0 and "--kitti-sim needs --kitti-bev" in r.output


def test_revisit_table_splits_queries_by_direction_and_distance():
    """Two laps of a circle, the second one driven backwards on a lane 15 m outside: every query of the
    second lap has its nearest true match in the opposite direction, 15 m away."""
    from benchmarks.kitti_revisits import revisit_table
    from pgat_slam.metrics import path_distances

    a = np.linspace(0, 2 * np.pi, 80, endpoint=False)
    first = np.stack([40 * np.cos(a), 40 * np.sin(a), 0 * a], 1)
    second = np.stack([55 * np.cos(a[::-1]), 55 * np.sin(a[::-1]), 0 * a], 1)
    pos = np.concatenate([first, second])
    yaw = np.concatenate([a + np.pi / 2, a[::-1] - np.pi / 2])
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(160, 8))
    rep = revisit_table(pos, yaw, desc, path_distances(pos), radius=25.0, gap_m=100.0, context=(1,))
    opp = rep["by_match"]["opposite direction"]
    assert opp["queries"] >= 70 and abs(opp["mean_nearest_m"] - 15.0) < 1.0
    assert rep["queries"] == sum(rep["by_match"][k]["queries"] for k in ("same direction", "opposite direction"))
    assert rep["base_recall_at"]["1"] == rep["base_ar1"] and set(rep["sequence_context_ar1"]) == {"L=1"}
    lo, mid, hi = rep["cosine_percentiles_5_50_95"]
    assert -1 <= lo < mid < hi <= 1 and abs(mid) < 0.3  # random 8-d descriptors: cosines spread around 0
    # random descriptors: almost every query fails, and its first retrieval lies far away on either lap
    assert opp["failed_top1_m_quartiles"][1] > 25.0 and 0.0 <= opp["failed_top1_driven_as_match"] <= 100.0
    # descriptors equal along each lap's position: the opposite lap's nearest node is found, driven as the match
    angle = np.concatenate([a, a[::-1]])
    same_place = np.stack([np.cos(angle), np.sin(angle), np.cos(3 * angle), np.sin(3 * angle)], 1)
    rep = revisit_table(pos, yaw, same_place, path_distances(pos), radius=25.0, gap_m=100.0, context=(1,))
    assert rep["by_match"]["opposite direction"]["base_ar1"] > 90.0


def test_revisit_table_reports_the_best_view_of_multi_view_descriptors():
    """Two views per keynode: the first is noise, the second marks the place. The views' mean (the plain
    cosine) is diluted by the noise view; their max finds every revisit."""
    from benchmarks.kitti_revisits import revisit_table
    from pgat_slam.metrics import path_distances

    a = np.linspace(0, 2 * np.pi, 80, endpoint=False)
    pos = np.concatenate([np.stack([40 * np.cos(a), 40 * np.sin(a), 0 * a], 1)] * 2)
    yaw = np.concatenate([a + np.pi / 2] * 2)
    angle = np.concatenate([a, a])
    place = np.stack([np.cos(angle), np.sin(angle), np.cos(5 * angle), np.sin(5 * angle)], 1)
    noise = np.random.default_rng(1).normal(size=(160, 4)) * 3
    desc = np.concatenate([noise, place], 1)
    rep = revisit_table(pos, yaw, desc, path_distances(pos), radius=25.0, gap_m=100.0, context=(1,), views=2)
    assert rep["views_max_ar1"] > 90.0 and rep["base_ar1"] < rep["views_max_ar1"] - 20, rep
    assert set(rep["views_max_context_ar1"]) == {"L=1"}
    assert "views_max_ar1" not in revisit_table(pos, yaw, desc, path_distances(pos), context=(1,))
