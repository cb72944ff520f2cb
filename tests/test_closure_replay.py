"""benchmarks.closure_replay: a recorded keynode stream replays to the same back-end result as the live run."""

import numpy as np
from typer.testing import CliRunner

from benchmarks.closure_replay import app, replay_backend
from pgat_slam import Config, open_sequence
from pipelines.slam import SlamPipeline


def test_record_then_replay_matches_the_live_back_end(tiny_sequence, tmp_path):
    rec_path = tmp_path / "rec.npz"
    result = CliRunner().invoke(app, ["record", str(tiny_sequence), "--out", str(rec_path), "--max-scans", "60"])
    assert result.exit_code == 0, result.output
    with np.load(rec_path) as f:
        rec = {k: f[k] for k in f.files}
    cfg = Config.model_validate_json(str(rec["config_json"]))
    backend, poses = replay_backend(rec, cfg, "descriptor")

    live = SlamPipeline(open_sequence(tiny_sequence), cfg, ["descriptor"], progress=False)
    front = live.run(max_scans=60)
    assert list(rec["keynode_scans"]) == front.keynode_scans
    live_poses = front.scan_poses([live.backends[0].graph.pose(k) for k in range(len(front.keynode_scans))])
    assert np.allclose(poses, live_poses, atol=1e-6)
    assert [(d.query_id, d.match_id, d.accepted) for d in backend.closer.decisions] == \
        [(d.query_id, d.match_id, d.accepted) for d in live.backends[0].closer.decisions]

    result = CliRunner().invoke(app, ["replay", str(rec_path), "--summary"])
    assert result.exit_code == 0, result.output
    assert "descriptor:" in result.output and "ATE" in result.output


def test_shared_features_benchmark_registers_common_pairs_once(tiny_sequence, tmp_path):
    """benchmarks.shared_features on a short recording: with one feature cache the two back ends make fewer
    registrations than with a cache each, and decide the same in both variants."""
    import json

    from benchmarks.shared_features import app as shared_app

    rec_path = tmp_path / "rec.npz"
    result = CliRunner().invoke(app, ["record", str(tiny_sequence), "--out", str(rec_path)])
    assert result.exit_code == 0, result.output
    out = tmp_path / "out"
    result = CliRunner().invoke(shared_app, [str(rec_path), "--rounds", "1", "--out", str(out),
                                             "--detector", "descriptor", "--detector", "descriptor"])
    assert result.exit_code == 0, result.output
    r = json.loads((out / "shared_features.json").read_text())
    assert r["same_decisions"]
    made = r["registrations_made"]
    assert 0 < made["shared"] and 2 * made["shared"] == made["per_backend"]  # the same detector twice: all shared
    assert (out / "shared_features.md").is_file()
