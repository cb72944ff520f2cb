"""train_command / eval_command end to end on tiny toy data: checkpoint, loss curve, JSON, recall report."""

import json

import numpy as np
import pytest

from pgat_slam.learning.evaluation import pool
from pgat_slam.learning.keynode_data import KeynodeSequence, make_synthetic_runs, save_npz
from pgat_slam.config import ConfigError
from pgat_slam.learning.settings import LearningConfig, TrainConfig, load_learning_config, set_options
from pgat_slam.place.model import PGATConfig, load_checkpoint
from pipelines.evaluate import eval_command
from pipelines.train import train_command

TINY_MODEL = PGATConfig.small(descriptor_dim=32, hidden_dim=32, num_layers=1, num_heads=2, pos_mlp_hidden=[16])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    runs = make_synthetic_runs(num_runs=2, length_m=400.0, descriptor_dim=32, seed=0)
    data = tmp / "toy.npz"
    save_npz(data, runs)
    out = tmp / "model.pt"
    settings = LearningConfig()
    settings.data.encoder = "toy"
    settings.train = TrainConfig(epochs=2, pairs_per_epoch=32, batch_size=16, max_travel=60.0, device="cpu", threads=1)
    history = train_command(out, settings, data=[data], model=TINY_MODEL, progress=False, command="pgat-slam train --test")
    return out, history, runs


def test_train_command_writes_checkpoint_curve_and_provenance(trained):
    out, history, runs = trained
    assert history.epoch == [1, 2] and all(np.isfinite(history.train_loss))
    assert out.is_file() and out.with_suffix(".png").stat().st_size > 1000
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["command"] == "pgat-slam train --test"
    assert info["data"] == {"kind": "files", "files": [str(out.parent / "toy.npz")]}
    assert [s["keynodes"] for s in info["sequences"]] == [len(r) for r in runs]
    assert info["train_config"]["max_travel"] == 60.0 and info["recommended_window_m"] == 60.0
    model, meta = load_checkpoint(out, descriptor_dim=32, encoder="toy")
    assert meta["epoch"] == 2 and model.cfg.num_layers == 1
    with pytest.raises(ValueError, match=r"\.pt"):
        train_command(out.with_suffix(".ckpt"), sequences=runs, progress=False)
    with pytest.raises(ConfigError, match="'model.preset'"):
        set_options(LearningConfig().model, "model", preset="huge")


@pytest.mark.parametrize("protocol", ["multi-session", "single-session"])
def test_eval_command_writes_report_and_curve(trained, tmp_path, protocol):
    out, _, runs = trained
    if protocol == "single-session":  # one run driving the path twice: revisits within the run
        runs = [KeynodeSequence("loop", np.concatenate([r.positions for r in runs]), np.concatenate([r.descriptors for r in runs]))]
    settings = LearningConfig()
    settings.eval.device = "cpu"
    report = eval_command(out, tmp_path, settings, sequences=runs, protocol=protocol,
                          calibrate=protocol == "single-session", progress=False)
    assert (tmp_path / f"recall_{protocol}.png").is_file()
    saved = json.loads((tmp_path / f"report_{protocol}.json").read_text())
    assert saved["protocol"] == protocol and saved["eval_config"]["max_travel"] == 60.0  # the training window
    for method in ("base", "pgat"):
        assert 0 <= saved[method]["ar1"] <= saved[method]["ar1_percent"] <= 100
        assert saved[method]["num_queries"] > 0 and len(saved[method]["recall_at_n"]) == 25
    assert report["base"] == saved["base"]
    if protocol == "single-session":
        cal = saved["detector_calibration"]
        assert cal["candidates"] > 0 and len(cal["table"]) == 25
        assert all(r["false"] <= r["candidates"] for r in cal["table"])
    with pytest.raises(ValueError, match="protocol"):
        eval_command(out, tmp_path, sequences=runs, protocol="cross", progress=False)


def test_pool_weights_by_queries():
    from pgat_slam.learning.recall import RecallResult

    a = RecallResult(np.array([0.5, 1.0]), 0.5, 1.0, 1, 10)
    b = RecallResult(np.array([1.0, 1.0]), 1.0, 1.0, 3, 30)
    p = pool([a, b])
    assert p.num_queries == 40 and p.ar1 == pytest.approx(0.875) and p.recall_at_n[0] == pytest.approx(0.875)


def test_cli_eval_calibrate_prints_a_suggested_threshold(trained, tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app

    out, _, runs = trained
    loop = KeynodeSequence("loop", np.concatenate([r.positions for r in runs]), np.concatenate([r.descriptors for r in runs]))
    save_npz(tmp_path / "loop.npz", [loop])
    res = CliRunner().invoke(app, ["eval", str(out), "--data", str(tmp_path / "loop.npz"), "--out", str(tmp_path / "ev"),
                                   "--protocol", "single-session", "--calibrate"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "suggested detector.pgat.min_probability" in res.output
    assert "detector_calibration" in json.loads((tmp_path / "ev" / "report_single-session.json").read_text())


def test_learning_config_file_sets_train_and_eval_sections(tmp_path):
    (tmp_path / "l.yaml").write_text("train:\n  epochs: 3\n  balanced_loss: false\neval:\n  radius: 20\ndata:\n  encoder: bev-polar\n")
    cfg = load_learning_config(tmp_path / "l.yaml")
    assert (cfg.train.epochs, cfg.train.balanced_loss, cfg.eval.radius, cfg.data.encoder) == (3, False, 20.0, "bev-polar")
    assert cfg.train.lr == TrainConfig().lr and "max_travel" not in cfg.eval.model_fields_set  # the rest: defaults
    (tmp_path / "bad.yaml").write_text("train:\n  epoch: 3\n")
    with pytest.raises(ConfigError, match="unknown configuration key 'train.epoch'"):
        load_learning_config(tmp_path / "bad.yaml")


def test_cli_train_reads_the_config_file_and_its_options_override_it(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import pipelines.train
    from pgat_slam.learning.training import TrainingHistory
    from pipelines.cli import app

    seen = {}
    monkeypatch.setattr(pipelines.train, "train_command",
                        lambda out, settings, data=None, **kw: seen.update(settings=settings) or TrainingHistory(train_loss=[0.0]))
    (tmp_path / "l.yaml").write_text("train:\n  epochs: 3\n  lr: 0.001\n")
    res = CliRunner().invoke(app, ["train", "-o", str(tmp_path / "m.pt"), "-c", str(tmp_path / "l.yaml"), "--lr", "0.002",
                                   "--encoder", "bev-polar", "--no-balanced-loss"])
    assert res.exit_code == 0, res.output
    s = seen["settings"]
    assert (s.train.epochs, s.train.lr, s.train.balanced_loss, s.data.encoder) == (3, 0.002, False, "bev-polar")
    assert s.train.max_travel == TrainConfig().max_travel  # not given anywhere: the typed default



def test_the_paper_recipe_file_gives_the_papers_model_and_training_settings(tmp_path):
    from pathlib import Path

    from pipelines.train import model_preset

    cfg = load_learning_config(Path(__file__).parents[1] / "configs" / "training" / "paper.yaml")
    t = cfg.train
    assert (t.positive_rate, t.lr, t.batch_size, t.max_travel, t.balanced_loss, t.selection) == (0.3, 1e-4, 256, 200.0, False, "last")
    m = model_preset(cfg.model.preset, 256, score_head=cfg.model.score_head, yaw_invariant=cfg.model.yaw_invariant)
    assert (m.num_layers, m.num_heads, m.width, m.score_head, m.yaw_invariant) == (9, 4, 256, "cosine", False)
    # train_command builds its model with the choice's yaw_invariant (the paper's features: centred and scaled only)
    runs = make_synthetic_runs(num_runs=2, length_m=200.0, descriptor_dim=32, seed=1)
    settings = LearningConfig()
    settings.data.encoder = "toy"
    settings.model.yaw_invariant = False
    settings.train = TrainConfig(epochs=1, pairs_per_epoch=8, batch_size=8, max_travel=60.0, device="cpu", threads=1,
                                 val_fraction=0.0, selection="last")
    train_command(tmp_path / "m.pt", settings, sequences=runs, progress=False)
    model, _ = load_checkpoint(tmp_path / "m.pt", descriptor_dim=32, encoder="toy")
    assert model.cfg.yaw_invariant is False
