"""A --compare run computes each keynode's descriptor once for all its back ends, none for odometry only."""

from __future__ import annotations

from pgat_slam.config import Config
from pgat_slam.io.datasets import open_sequence
from pgat_slam.place.descriptors import ScanContextEncoder
from pipelines.slam import SlamPipeline


def _config() -> Config:
    cfg = Config()
    cfg.odometry.data.deskew = False
    cfg.odometry.data.max_range = 60.0
    cfg.odometry.registration.max_num_threads = 1
    cfg.detector.exclude_recent_m = 10.0
    return cfg


def _counting(monkeypatch) -> list[int]:
    calls = [0]
    encode = ScanContextEncoder.encode

    def counted(self, points):
        calls[0] += 1
        return encode(self, points)

    monkeypatch.setattr(ScanContextEncoder, "encode", counted)
    return calls


def test_descriptor_is_computed_once_per_keynode_and_shared(tiny_sequence, monkeypatch):
    seq = open_sequence(tiny_sequence)
    calls = _counting(monkeypatch)
    both = SlamPipeline(seq, _config(), ["none", "descriptor", "pgat"], progress=False)
    front = both.run(max_scans=60)
    assert calls[0] == len(front.keynode_scans) > 0
    assert both.backends[0].closer.db.ids == []  # odometry only: no descriptor, no loop closer
    calls[0] = 0
    alone = SlamPipeline(seq, _config(), ["none", "pgat"], progress=False)
    alone.run(max_scans=60)
    assert calls[0] == len(front.keynode_scans)
    shared, own = both.backends[2].closer, alone.backends[1].closer
    assert [d.to_dict() for d in shared.decisions] == [d.to_dict() for d in own.decisions]
    assert all((a == b).all() for a, b in zip(shared.db.descriptors, own.db.descriptors))


def test_odometry_only_run_computes_no_descriptor(tiny_sequence, monkeypatch):
    calls = _counting(monkeypatch)
    SlamPipeline(open_sequence(tiny_sequence), _config(), ["none"], progress=False).run(max_scans=30)
    assert calls[0] == 0


def test_compare_with_submap_clouds_hands_them_only_to_loop_closing_back_ends(tiny_sequence):
    """Submap keynode clouds complete after their keynode; the odometry-only back end holds no clouds to update."""
    cfg = _config()
    cfg.keynodes.cloud, cfg.keynodes.spacing_m = "submap", 2.0
    cfg.detector.exclude_recent_keynodes = 2 * cfg.keynodes.submap_scans + 1
    pipeline = SlamPipeline(open_sequence(tiny_sequence), cfg, ["none", "descriptor"], progress=False)
    front = pipeline.run(max_scans=40)
    closer = pipeline.backends[1].closer
    assert len(front.keynode_scans) > 2 and len(closer.db.clouds) == len(front.keynode_scans)
    assert pipeline.backends[0].closer.db.ids == []
