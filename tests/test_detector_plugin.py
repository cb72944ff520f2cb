"""A detector is a plug-in: registered in a few lines (here, in this file only), it runs through
`pgat-slam run --detector NAME` and `--compare` with its own trajectory, metrics and decisions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pgat_slam.place.detectors import KeynodeDatabase, LoopDetector, available_detectors, register_detector
from pgat_slam.types import LoopCandidate
from pipelines.cli import app

from conftest import sim_config, write_config, write_subsequence


class ToyDetector(LoopDetector):
    """The most descriptor-similar keynode outside the recent band (brute force)."""

    name = "toy"

    def __init__(self, exclude_recent_m: float):
        self.exclude_recent_m = exclude_recent_m

    def detect(self, db: KeynodeDatabase, query: int) -> list[LoopCandidate]:
        n = db.eligible(query, self.exclude_recent_m)
        if n == 0:
            return []
        sims = np.stack(db.descriptors[:n]) @ db.descriptors[query]  # (n,)
        j = int(np.argmax(sims))
        return [LoopCandidate(db.ids[query], db.ids[j], float(sims[j]), self.name)]


@pytest.fixture(scope="module", autouse=True)
def toy_registered():
    register_detector("toy", lambda config: ToyDetector(config.detector.exclude_recent_m), color=(200, 0, 200),
                      overwrite=True)
    yield
    from pgat_slam.place import detectors

    detectors._DETECTORS.pop("toy", None)


@pytest.fixture(scope="module")
def seq(tiny_sequence, tmp_path_factory) -> Path:
    """The first 80 scans of the tiny simulated sequence."""
    return write_subsequence(tiny_sequence, tmp_path_factory.mktemp("plugin") / "seq", 80)


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    cfg = sim_config()
    cfg.detector.exclude_recent_m = 10.0  # a short drive: let the toy detector propose old keynodes at all
    cfg.detector.exclude_recent_s = 0.0
    cfg.detector.exclude_recent_keynodes = 1
    return write_config(cfg, tmp_path_factory.mktemp("cfg"))


def run(*args) -> dict:
    result = CliRunner().invoke(app, ["run", *map(str, args), "--no-progress"])
    assert result.exit_code == 0, result.output
    return json.loads((Path(args[args.index("-o") + 1]) / "metrics.json").read_text())


def test_registered_detector_runs_by_name(seq, config_file, tmp_path):
    assert "toy" in available_detectors()
    out = tmp_path / "out"
    metrics = run(seq, "-o", out, "-c", config_file, "--detector", "toy")
    assert list(metrics["loops"]) == ["toy"] and set(metrics["trajectories"]) == {"odometry", "toy"}
    decisions = json.loads((out / "loop_candidates.json").read_text())["toy"]
    assert decisions and {d["detector"] for d in decisions} == {"toy"}  # its candidates were verified
    assert metrics["loops"]["toy"]["candidates_verified"] == len(decisions)
    assert (out / "seq_toy_poses_kitti.txt").is_file()
    assert "detector:\n  name: toy" in (out / "config.yaml").read_text()


def test_registered_detector_joins_compare(seq, config_file, tmp_path):
    metrics = run(seq, "-o", tmp_path / "out", "-c", config_file, "--compare")
    assert "toy" in metrics["loops"] and "descriptor" in metrics["loops"]
    assert list(metrics["trajectories"])[0] == "odometry" and "toy" in metrics["trajectories"]


def test_config_file_names_a_registered_detector(tmp_path):
    from pgat_slam.config import ConfigError, load_config

    assert load_config(detector={"name": "toy"}).detector.name == "toy"
    with pytest.raises(ConfigError, match="unknown detector 'magic'"):
        load_config(detector={"name": "magic"})


def test_eligible_equals_the_searches_over_the_whole_lists():
    """KeynodeDatabase.eligible binary-searches its lists (and a running maximum of the timestamps) instead of
    converting them per query: the same counts as searching numpy copies, out-of-order timestamps included."""
    rng = np.random.default_rng(1)
    db = KeynodeDatabase()
    stamps = np.cumsum(rng.uniform(-0.3, 1.0, 120))  # mostly increasing, with steps back
    xs = np.cumsum(rng.uniform(0.0, 3.0, 120))  # m along x, some steps nearly 0
    for k in range(120):
        pose = np.eye(4)
        pose[0, 3] = xs[k]
        db.add(k, pose, stamps[k], np.ones(4, np.float32), np.zeros((2, 3)), np.zeros((1, 3)))
    for q in range(120):
        for m, s, n in ((10.0, 0.0, 0), (25.0, 5.0, 3), (0.0, 12.0, 40)):
            travel = np.searchsorted(np.asarray(db.travel[: q + 1]), db.travel[q] - m, side="right")
            latest = np.maximum.accumulate(np.asarray(db.timestamps[: q + 1]))
            by_time = np.searchsorted(latest, db.timestamps[q] - s, side="right")
            expected = int(min(travel, by_time, max(0, q + 1 - max(n, 1)), q))
            assert db.eligible(q, m, s, n) == expected
    loaded = KeynodeDatabase.from_arrays(db.to_arrays())  # a loaded database has the same running maximum
    assert all(loaded.eligible(q, 25.0, 5.0, 3) == db.eligible(q, 25.0, 5.0, 3) for q in range(120))
