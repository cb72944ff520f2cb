"""train_command / eval_command end to end on tiny toy data: checkpoint, loss curve, JSON, recall report."""

import json

import numpy as np
import pytest

from pgat_slam.learning.evaluation import pool
from pgat_slam.learning.keynode_data import KeynodeSequence, make_synthetic_runs, save_npz
from pgat_slam.model import load_checkpoint
from pipelines.evaluate import eval_command
from pipelines.train import train_command

TINY_MODEL = {"hidden_dim": 32, "num_layers": 1, "num_heads": 2, "pos_mlp_hidden": [16]}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    runs = make_synthetic_runs(num_runs=2, length_m=400.0, descriptor_dim=32, seed=0)
    data = tmp / "toy.npz"
    save_npz(data, runs)
    out = tmp / "model.pt"
    history = train_command(
        out, data=[data], epochs=2, pairs_per_epoch=32, batch_size=16, max_travel=60.0, device="cpu",
        encoder="toy", model_overrides=TINY_MODEL, progress=False, command="pgat-slam train --test", threads=1,
    )  # fmt: skip
    return out, history, runs


def test_train_command_writes_checkpoint_curve_and_provenance(trained):
    out, history, runs = trained
    assert history["epoch"] == [1, 2] and all(np.isfinite(history["train_loss"]))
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
    with pytest.raises(ValueError, match="unknown preset"):
        train_command(out.parent / "x.pt", sequences=runs, preset="huge", progress=False)


@pytest.mark.parametrize("protocol", ["multi-session", "single-session"])
def test_eval_command_writes_report_and_curve(trained, tmp_path, protocol):
    out, _, runs = trained
    if protocol == "single-session":  # one run driving the path twice: revisits within the run
        runs = [KeynodeSequence("loop", np.concatenate([r.positions for r in runs]), np.concatenate([r.descriptors for r in runs]))]
    report = eval_command(out, tmp_path, sequences=runs, protocol=protocol, calibrate=protocol == "single-session",
                          eval_overrides={"device": "cpu"}, progress=False)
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
