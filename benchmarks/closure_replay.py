"""``python -m benchmarks.closure_replay``: record a sequence's keynode stream once, replay the loop-closing back
ends on it many times (configs, detectors) in seconds, with every kept closure judged against the reference.

The odometry dominates a run's time and does not depend on the back end's settings, so ``record`` runs it once and
saves what a back end receives: per keynode its odometry pose, cloud and timestamp, the submap clouds handed over
later (``set_cloud``), in the order they arrived, plus the per-scan odometry poses and the reference. ``replay``
feeds that stream to fresh back ends (pipelines.slam.BackEnd) exactly as the pipeline does and prints, per back
end: odometry and loop-closed ATE, and per kept or GNC-rejected closure its error against the reference, the
odometry's error over the same pair, and its information against the odometry chain's.

    python -m benchmarks.closure_replay record SEQ --gt POSES --config C --out /tmp/rec.npz
    python -m benchmarks.closure_replay replay /tmp/rec.npz --config C [--detector descriptor]
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from benchmarks.common import one_line_errors

app = typer.Typer(add_completion=False, help=__doc__.split("\n\n")[0])


class _Recorder:
    """A stand-in back end that keeps what SlamPipeline hands to a loop-closing back end."""

    name = "record"
    closes_loops = True

    def __init__(self) -> None:
        self.events: list[tuple] = []  # ("k", id, pose (4, 4), cloud (N, 3), stamp) | ("c", id, cloud (N, 3))
        self.closures: list = []
        self.scans: dict[int, np.ndarray] = {}  # keynode id -> its own scan (N, 3), where it differs from the cloud
        recorder = self

        class _Closer:
            def set_cloud(self, keynode_id: int, points: np.ndarray) -> None:
                recorder.events.append(("c", keynode_id, np.asarray(points, np.float32)))

        class _Graph:
            keynode_ids: list[int] = []

        self.closer, self.graph = _Closer(), _Graph()

    def add_keynode(self, keynode_id, pose, cloud, timestamp, scan=None):
        self.events.append(("k", keynode_id, np.asarray(pose, np.float64), np.asarray(cloud, np.float32), timestamp))
        if scan is not None:
            self.scans[keynode_id] = np.asarray(scan, np.float32)
        self.graph.keynode_ids.append(keynode_id)
        return []

    def finish(self) -> None:
        pass


@app.command()
@one_line_errors
def record(sequence: Path, out: Path = typer.Option(..., "--out"), gt: Optional[Path] = typer.Option(None),
           config: Optional[Path] = typer.Option(None, "--config"), max_scans: Optional[int] = None) -> None:
    """Run odometry and keynode selection once; save the keynode stream to OUT (.npz)."""
    from pgat_slam.config import load_config
    from pgat_slam.io.datasets import open_sequence
    from pipelines.slam import SlamPipeline

    cfg = load_config(config)
    seq = open_sequence(sequence, gt=gt)
    pipeline = SlamPipeline(seq, cfg, ["none"], progress=False)
    rec = _Recorder()
    pipeline.backends.append(rec)
    front = pipeline.run(max_scans=max_scans)
    arrays: dict[str, np.ndarray] = {
        "odom_poses": np.asarray(front.odom_poses), "scan_keynode": np.asarray(front.scan_keynode),
        "keynode_scans": np.asarray(front.keynode_scans),
        "kinds": np.array([e[0] for e in rec.events]), "ids": np.array([e[1] for e in rec.events]),
        "stamps": np.array([e[4] if e[0] == "k" else np.nan for e in rec.events]),
        "poses": np.array([e[2] if e[0] == "k" else np.full((4, 4), np.nan) for e in rec.events]),
        "config_json": np.array(cfg.model_dump_json()),
    }
    for j, e in enumerate(rec.events):
        arrays[f"cloud_{j}"] = e[3] if e[0] == "k" else e[2]
    for k, scan in rec.scans.items():
        arrays[f"scan_{k}"] = scan
    if seq.gt_poses is not None:
        arrays["gt"] = np.asarray(seq.gt_poses)[: len(front.odom_poses)]
    np.savez_compressed(out, **arrays)
    typer.echo(f"{out}: {len(front.odom_poses)} scans, {len(front.keynode_scans)} keynodes, {len(rec.events)} events")


def _known_keys(model, data: dict) -> dict:
    """``data`` without the keys ``model`` (a pydantic class) does not know, at every level: a recording made by a
    newer checkout replayed by an older one (a baseline) keeps every setting both know."""
    out = {}
    for key, value in data.items():
        field = model.model_fields.get(key)
        if field is None:
            continue
        sub = field.annotation
        out[key] = _known_keys(sub, value) if isinstance(value, dict) and hasattr(sub, "model_fields") else value
    return out


def replay_backend(rec: dict, cfg, name: str):
    """Feed the recorded stream to a fresh back end ``name``; returns it (finished) and the scan poses."""
    [(b, poses)] = replay_backends(rec, cfg, [name])
    return b, poses


def replay_backends(rec: dict, cfg, names: list[str], shared_features: bool = True) -> list:
    """Feed the recorded stream to fresh back ends ``names``, each keynode to all of them in turn as the pipeline
    does, with one cache of verification features (the pipeline's) or, ``shared_features`` False, each its own;
    returns (back end, scan poses) per name."""
    import inspect

    from pipelines.slam import BackEnd, FrontEnd

    kwargs = {}
    if shared_features and "features" in inspect.signature(BackEnd.create).parameters:  # older checkouts: none
        from pgat_slam.feature_cache import FeatureCache

        kwargs["features"] = FeatureCache()
    backends = [BackEnd.create(name, cfg, **kwargs) for name in names]
    takes_scan = "scan" in inspect.signature(backends[0].add_keynode).parameters  # older back ends do not
    for j, kind in enumerate(rec["kinds"]):
        if kind == "k":
            k = int(rec["ids"][j])
            scan = rec[f"scan_{k}"].astype(np.float64) if f"scan_{k}" in rec else None
            extra = {"scan": scan} if takes_scan else {}
            for b in backends:
                b.add_keynode(k, rec["poses"][j], rec[f"cloud_{j}"].astype(np.float64), float(rec["stamps"][j]),
                              **extra)
        else:
            for b in backends:
                b.closer.set_cloud(int(rec["ids"][j]), rec[f"cloud_{j}"])
    out = []
    for b in backends:
        b.finish()
        front = FrontEnd(odom_poses=list(rec["odom_poses"]), scan_keynode=list(rec["scan_keynode"]),
                         keynode_scans=list(rec["keynode_scans"]))
        out.append((b, front.scan_poses([b.graph.pose(k) for k in range(len(front.keynode_scans))])))
    return out


def closure_report(b, rec: dict) -> list[dict]:
    """Per kept / GNC-rejected closure: error against the reference, odometry's error, information sigmas."""
    from pgat_slam.graph import odometry_noise
    from pgat_slam.metrics import pose_difference

    gt, odom = rec.get("gt"), rec["odom_poses"]
    ks = rec["keynode_scans"]
    travel = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(odom[ks][:, :3, 3], axis=0), axis=1))])
    rows = []
    for c, kept in [(c, True) for c in b.graph.loop_closures] + [(c, False) for c in b.rejected_by_gnc]:
        q, m = c.query_id, c.match_id
        row = {"query": q, "match": m, "kept": kept, "travel_m": float(travel[q] - travel[m])}
        O = np.linalg.inv(odom[ks[m]]) @ odom[ks[q]]
        if gt is not None:
            G = np.linalg.inv(gt[ks[m]]) @ gt[ks[q]]
            row["err_m"], row["err_deg"] = pose_difference(G, c.T_match_query)
            row["odom_err_m"], row["odom_err_deg"] = pose_difference(G, O)
        cov = np.linalg.inv(c.information)
        row["loop_sigma"] = np.sqrt(np.diag(cov)).round(4).tolist()  # [rx ry rz tx ty tz]
        chain = sum(odometry_noise(b.graph.config, float(np.linalg.norm(
            (np.linalg.inv(odom[ks[k]]) @ odom[ks[k + 1]])[:3, 3]))).sigmas() ** 2 for k in range(m, q))
        row["chain_sigma"] = np.sqrt(chain).round(4).tolist()
        rows.append(row)
    return rows


@app.command()
@one_line_errors
def replay(recording: Path, config: Optional[Path] = typer.Option(None, "--config"),
           detector: list[str] = typer.Option(["descriptor"], "--detector"),
           overrides: Optional[str] = typer.Option(None, "--set", help="JSON of config sections to merge, e.g. "
                                                   "'{\"graph\": {\"loop_trans_sigma\": 0.5}}'"),
           verbose: bool = typer.Option(False, "--verbose", help="every verified candidate's decision too"),
           summary: bool = typer.Option(False, "--summary", help="one line per back end")) -> None:
    """Replay the loop-closing back ends on a recorded keynode stream; ATE and closures judged by the reference."""
    from pgat_slam.assessment import POSE_CONSISTENT_DEG, POSE_CONSISTENT_M, annotate_decisions
    from pgat_slam.config import Config, load_config
    from pgat_slam.metrics import trajectory_metrics

    with np.load(recording, allow_pickle=False) as f:
        rec = {k: f[k] for k in f.files}
    cfg = load_config(config) if config is not None else Config.model_validate(
        _known_keys(Config, json.loads(str(rec["config_json"]))))
    if overrides:
        data = cfg.model_dump()
        for section, values in json.loads(overrides).items():
            for key, value in values.items():
                if isinstance(value, dict):
                    data[section][key].update(value)
                else:
                    data[section][key] = value
        cfg = Config.model_validate(data)
    gt = rec.get("gt")
    if gt is not None:
        typer.echo(f"odometry: ATE {trajectory_metrics(gt, rec['odom_poses'])['ate_m']:.3f} m")
    for name in detector:
        b, poses = replay_backend(rec, cfg, name)
        rows = closure_report(b, rec)
        line = f"{name}: {len(b.graph.loop_closures)} kept, {len(b.rejected_by_gnc)} rejected by GNC"
        if gt is not None:
            false = sum(r["kept"] and not (r["err_m"] <= POSE_CONSISTENT_M and r["err_deg"] <= POSE_CONSISTENT_DEG)
                        for r in rows)
            line += f", {false} false, ATE {trajectory_metrics(gt, poses)['ate_m']:.3f} m"
        typer.echo(line + f"; timings {({k: round(v, 2) for k, v in b.timings.items()})}")
        for row in rows if not summary else []:
            typer.echo("  " + json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}))
        if verbose and gt is not None:
            keynode_gt = gt[rec["keynode_scans"]]
            for d in annotate_decisions(b.closer.decisions, keynode_gt):
                r = d.reference
                typer.echo(f"    {d.query_id:4d}->{d.match_id:4d} {d.reason[:60]:60s} fit {d.fitness:.2f} ov {d.overlap:.2f}"
                           + (f" gt {r.distance_m:.1f} m, err {r.pose_error_m:.2f} m {r.pose_error_deg:.2f} deg" if r else ""))


if __name__ == "__main__":
    app()
