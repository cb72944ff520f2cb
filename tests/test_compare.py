"""A --compare run computes each keynode's descriptor once for all its back ends, none for odometry only."""

from __future__ import annotations

from pgat_slam.config import Config
from pgat_slam.datasets import open_sequence
from pgat_slam.descriptors import ScanContextEncoder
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
