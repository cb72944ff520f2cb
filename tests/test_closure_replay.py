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
