"""``pgat-slam evaluate``: base descriptor vs P-GAT recall on held-out data, and the live detector's threshold.

Protocols (``pgat_slam.learning.evaluation``): "multi-session" (each run queries the other runs of its world) and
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
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

from pgat_slam.place.descriptors import DescriptorConfig, make_encoder
from pgat_slam.learning.evaluation import detector_calibration, evaluate_sequences, plot_recall, report_dict
from pgat_slam.learning.keynode_data import KeynodeSequence, load_keynode_files
from pgat_slam.learning.settings import LearningConfig
from pgat_slam.learning.sim_keynodes import SimKeynodeConfig, simulated_sessions
from pgat_slam.place.model import load_checkpoint
from pgat_slam.io.output_files import JSON_KEY, Input, Output, claim_outputs
from pgat_slam.io.poses import write_text_atomic
from pgat_slam.simulation import SimulationConfig
from pipelines.train import default_cache_dir

def kitti_eval_sequences(checkpoint: Path, dirs: list[Path], encoder: str | None, spacing_m: float) -> list[KeynodeSequence]:
    """Keynodes of KITTI BEV folders every ``spacing_m``, with the checkpoint's encoder (``encoder`` must match it)."""
    from pgat_slam.learning.bev import kitti_keynodes

    meta = load_checkpoint(checkpoint, encoder=encoder)[1]
    enc = make_encoder(DescriptorConfig(encoder=meta["encoder"], dim=meta["descriptor_dim"]))
    return [kitti_keynodes(d, enc, spacing_m=spacing_m) for d in dirs]


def eval_command(
    checkpoint: Path,
    out: Path,
    settings: LearningConfig | None = None,
    data: list[Path] | None = None,
    protocol: Literal["multi-session", "single-session"] = "multi-session",
    keynodes: SimKeynodeConfig | None = None,
    sim_base: SimulationConfig | None = None,
    cache_dir: Path | None = None,
    sequences: list[KeynodeSequence] | None = None,
    calibrate: bool = False,
    progress: bool = True,
    overwrite: bool = False,
    json_out: Path | None = None,
    inputs: Sequence[Input] = (),
) -> dict:
    """Evaluate ``checkpoint``: base vs P-GAT AR@1 / AR@1%; writes ``out/recall_<protocol>.png`` and
    ``out/report_<protocol>.json`` and returns the report dict.

    ``settings.eval``: how (its ``max_travel`` only when set explicitly; otherwise the checkpoint's
    training window). Data: ``sequences``, else keynode files ``data``, else simulated
    ``data.eval_worlds`` x ``data.sessions`` x ``data.variants`` made with the checkpoint's encoder.
    ``calibrate`` adds the live detector's threshold table (single sessions). ``json_out``: the report also
    there. Every output is checked before any work (``pgat_slam.io.output_files``): an existing one is
    replaced only with ``overwrite`` and when pgat-slam wrote it; ``inputs``: further files the command reads.
    """
    out = Path(out)
    outputs = [Output(out / f"report_{protocol}.json", "--out", kind="report"),
               Output(out / f"recall_{protocol}.png", "--out", kind="figure"), Output(json_out, "--json", kind="report")]
    reads = [Input(checkpoint, "CHECKPOINT"), *(Input(p, "--data") for p in data or ()), *inputs]
    with claim_outputs(outputs, reads, overwrite):
        return _evaluate(checkpoint, out, settings, data, protocol, keynodes, sim_base, cache_dir, sequences,
                         calibrate, progress, json_out)


def _evaluate(checkpoint, out: Path, settings, data, protocol, keynodes, sim_base, cache_dir, sequences, calibrate,
              progress, json_out) -> dict:
    settings = settings or LearningConfig()
    model, meta = load_checkpoint(checkpoint)
    d = settings.data
    if sequences is None and data:
        sequences = load_keynode_files(data)
    elif sequences is None:
        enc = make_encoder(DescriptorConfig(encoder=meta["encoder"], dim=meta["descriptor_dim"]))
        sequences = simulated_sessions(
            list(d.eval_worlds), range(d.sessions), range(d.variants), enc, keynodes, cache_dir or default_cache_dir(),
            sim_base, progress,
        )
    cfg = settings.eval
    if "max_travel" not in cfg.model_fields_set:
        cfg = cfg.model_copy(update={"max_travel": meta["train_config"]["max_travel"]})
    window = cfg.max_travel
    report = evaluate_sequences(model, sequences, protocol, cfg)
    out.mkdir(parents=True, exist_ok=True)
    plot_recall(report, out / f"recall_{protocol}.png")
    result = {
        JSON_KEY: "pgat-slam",
        "checkpoint": str(checkpoint),
        "encoder": meta["encoder"],
        "sequences": [{"name": s.name, "keynodes": len(s)} for s in sequences],
        "eval_config": cfg.model_dump(mode="json"),
        **report_dict(report),
    }
    if calibrate:
        result["detector_calibration"] = detector_calibration(model, sequences, window_m=window)
    write_text_atomic(out / f"report_{protocol}.json", json.dumps(result, indent=2))
    if json_out is not None:
        write_text_atomic(json_out, json.dumps(result, indent=2))
    return result
