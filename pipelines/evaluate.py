"""``pgat-slam evaluate``: base descriptor vs P-GAT recall on held-out data, and the live detector's threshold.

Protocols (``pgat_slam.evaluation``): "multi-session" (each run queries the other runs of its world) and
"single-session" (every keynode queries its own run's keynodes >= 100 m of travel behind). Simulated
data defaults to worlds 7 and 8 (sessions 0-2 x route variants 0-1), which the shipped checkpoint
never saw; each world is evaluated on its
own and the results are pooled over queries (AR@N of a pool = query-weighted mean of the parts).

``detector_calibration`` replays the live ``PGATDetector`` keynode by keynode over single sessions and
records every candidate it proposes with its averaged probability and its true distance; the
``min_probability`` it suggests is the smallest threshold at which at most ``max_false_rate`` of the
candidates above it are false (> 25 m from the query).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from pgat_slam.descriptors import DescriptorConfig, make_encoder
from pgat_slam.evaluation import EvalConfig, EvalReport, evaluate_multi_session, evaluate_single_session, plot_recall
from pgat_slam.keynode_data import KeynodeSequence
from pgat_slam.model import PGAT
from pgat_slam.recall import RecallResult
from pgat_slam.sim_keynodes import SimKeynodeConfig, simulated_sessions
from pgat_slam.simulation import SimulationConfig
from pgat_slam.training import load_checkpoint
from pipelines.train import default_cache_dir, load_keynode_files

DEFAULT_EVAL_WORLDS = (7, 8)


def pool(results: Sequence[RecallResult]) -> RecallResult:
    """Recall over the union of the queries of several results (query-weighted means)."""
    w = np.array([r.num_queries for r in results], float)
    if w.sum() == 0:
        return results[0]
    mean = lambda xs: float(np.dot(w, xs) / w.sum())
    return RecallResult(
        recall_at_n=np.average(np.stack([r.recall_at_n for r in results]), axis=0, weights=w),
        ar1=mean([r.ar1 for r in results]),
        ar1_percent=mean([r.ar1_percent for r in results]),
        one_percent_n=int(np.median([r.one_percent_n for r in results])),
        num_queries=int(w.sum()),
    )


def world_groups(sequences: Sequence[KeynodeSequence]) -> list[list[KeynodeSequence]]:
    """Group simulated sequences by world seed (name ``sim-seed<k>-...``); anything else is one group."""
    groups: dict[str, list[KeynodeSequence]] = {}
    for s in sequences:
        m = re.match(r"sim-seed(\d+)-", s.name)
        groups.setdefault(m.group(1) if m else "", []).append(s)
    return list(groups.values())


def evaluate_sequences(
    model: PGAT, sequences: Sequence[KeynodeSequence], protocol: str, cfg: EvalConfig
) -> EvalReport:
    """One protocol over several worlds / runs, pooled."""
    if protocol == "multi-session":
        reports = [evaluate_multi_session(model, g, cfg) for g in world_groups(sequences) if len(g) >= 2]
        if not reports:
            raise ValueError("multi-session evaluation needs a world with at least 2 runs")
    elif protocol == "single-session":
        reports = [evaluate_single_session(model, s, cfg) for s in sequences]
    else:
        raise ValueError(f"unknown protocol {protocol!r}; choose 'multi-session' or 'single-session'")
    return EvalReport(
        protocol=protocol,
        base=pool([r.base for r in reports]),
        pgat=pool([r.pgat for r in reports]),
        num_pairs=sum(r.num_pairs for r in reports),
        seconds=sum(r.seconds for r in reports),
    )


def recall_dict(r: RecallResult) -> dict:
    return {
        "ar1": round(100 * r.ar1, 2),
        "ar1_percent": round(100 * r.ar1_percent, 2),
        "one_percent_n": r.one_percent_n,
        "num_queries": r.num_queries,
        "recall_at_n": [round(100 * float(v), 2) for v in r.recall_at_n],
    }


def report_dict(report: EvalReport) -> dict:
    return {
        "protocol": report.protocol,
        "base": recall_dict(report.base),
        "pgat": recall_dict(report.pgat),
        "num_pairs": report.num_pairs,
        "pgat_seconds": round(report.seconds, 2),
    }


def detector_calibration(
    model: PGAT,
    sequences: Sequence[KeynodeSequence],
    window_m: float = 100.0,
    exclude_recent_m: float = 60.0,
    shortlist_k: int = 8,
    max_candidates: int = 3,
    radius: float = 25.0,
    max_false_rate: float = 0.01,
) -> dict:
    """Replay the live P-GAT detector over each sequence; candidate probabilities vs true distances.

    Returns thresholds -> (candidates, false) counts, the suggested min_probability, and the raw arrays.
    Positions fed to the detector are the sequences' own (drifted, for simulated data); the true
    distance uses the same positions (their error is small against ``radius``, see sim_keynodes).
    """
    from pgat_slam.detectors import KeynodeDatabase
    from pgat_slam.pgat_detector import PGATDetector

    probs, dists = [], []
    for seq in sequences:
        det = PGATDetector(model, window_m, exclude_recent_m, shortlist_k, 0.0, max_candidates, keep_attention=False)
        db = KeynodeDatabase()
        for i in range(len(seq)):
            pose = np.eye(4)
            pose[:3, 3] = seq.positions[i]
            db.add(i, pose, 0.0, seq.descriptors[i], np.zeros((1, 4), np.float32), np.zeros((0, 3), np.float32))
            for c in det.detect(db, i):
                probs.append(c.score)
                dists.append(float(np.linalg.norm(seq.positions[c.query_id] - seq.positions[c.match_id])))
    probs, dists = np.asarray(probs), np.asarray(dists)
    false = dists > radius
    table = []
    for t in np.round(np.arange(0.5, 1.0, 0.02), 2):
        above = probs >= t
        table.append({"min_probability": float(t), "candidates": int(above.sum()), "false": int((above & false).sum()),
                      "true_within_10m": int((above & (dists < 10)).sum())})
    ok = [row["min_probability"] for row in table if row["candidates"] and row["false"] <= max_false_rate * row["candidates"]]
    return {
        "window_m": window_m,
        "candidates": int(len(probs)),
        "false_over_radius": int(false.sum()),
        "suggested_min_probability": ok[0] if ok else None,
        "max_false_rate": max_false_rate,
        "table": table,
    }


def eval_command(
    checkpoint: Path,
    out: Path,
    data: list[Path] | None = None,
    sim_worlds: Sequence[int] = DEFAULT_EVAL_WORLDS,
    sim_sessions: int = 3,
    sim_variants: int = 2,
    protocol: Literal["multi-session", "single-session"] = "multi-session",
    max_travel: float | None = None,
    eval_overrides: dict | None = None,
    keynodes: SimKeynodeConfig | None = None,
    sim_base: SimulationConfig | None = None,
    cache_dir: Path | None = None,
    sequences: list[KeynodeSequence] | None = None,
    calibrate: bool = False,
    progress: bool = True,
) -> dict:
    """Evaluate ``checkpoint``: base vs P-GAT AR@1 / AR@1%; writes ``out/recall_<protocol>.png`` and
    ``out/report_<protocol>.json`` and returns the report dict.

    Data: ``sequences``, else keynode files ``data``, else simulated ``sim_worlds`` x ``sim_sessions`` x
    ``sim_variants`` made with the checkpoint's encoder. ``max_travel`` defaults to the checkpoint's
    training window. ``calibrate`` adds the live detector's threshold table (single sessions).
    """
    model, meta = load_checkpoint(checkpoint)
    if sequences is None and data:
        sequences = load_keynode_files(data)
    elif sequences is None:
        enc = make_encoder(DescriptorConfig(encoder=meta["encoder"], dim=meta["descriptor_dim"]))
        sequences = simulated_sessions(
            list(sim_worlds), range(sim_sessions), range(sim_variants), enc, keynodes, cache_dir or default_cache_dir(),
            sim_base, progress,
        )
    window = max_travel or meta["train_config"]["max_travel"]
    cfg = EvalConfig(max_travel=window, **(eval_overrides or {}))
    report = evaluate_sequences(model, sequences, protocol, cfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plot_recall(report, out / f"recall_{protocol}.png")
    result = {
        "checkpoint": str(checkpoint),
        "encoder": meta["encoder"],
        "sequences": [{"name": s.name, "keynodes": len(s)} for s in sequences],
        "eval_config": cfg.model_dump(mode="json"),
        **report_dict(report),
    }
    if calibrate:
        result["detector_calibration"] = detector_calibration(model, sequences, window_m=window)
    (out / f"report_{protocol}.json").write_text(json.dumps(result, indent=2))
    return result
