"""``python -m benchmarks.shared_features``: what one cache of verification features saves a ``--compare`` run.

A ``--compare`` run feeds the same keynode clouds to every loop-closing back end; with one
:class:`pgat_slam.feature_cache.FeatureCache` (the pipeline's) each keynode cloud is prepared once and each
registration of the same two clouds from the same start is made once for all of them. This benchmark replays a
recorded keynode stream (``benchmarks.closure_replay record``) through the back ends twice per round, once with
the shared cache and once with a cache per back end (the baseline, as before the cache was shared), alternating
which goes first, and reports per variant the verification seconds summed over the back ends, the registrations
made, the ratio of the medians, and whether every back end's decisions are the same in both variants.
Writes ``OUT/shared_features.{json,md}``.

    python -m benchmarks.closure_replay record SEQ --gt POSES --config C --out /tmp/rec.npz
    python -m benchmarks.shared_features /tmp/rec.npz --config C --out benchmarks/results/shared_features
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from benchmarks.common import machine_info, one_line_errors

app = typer.Typer(add_completion=False, help=__doc__.split("\n\n")[0])


def _decisions(b) -> list[tuple]:
    return [(d.query_id, d.match_id, d.accepted, d.reason, d.T_match_query.round(4).tobytes())
            for d in b.closer.decisions]


def one_pass(rec: dict, cfg, names: list[str], shared: bool) -> dict:
    from benchmarks.closure_replay import replay_backends

    t0, c0 = time.perf_counter(), time.process_time()
    backends = [b for b, _ in replay_backends(rec, cfg, names, shared_features=shared)]
    caches = {id(b.closer.features): b.closer.features for b in backends}
    return {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
            "verification_s": sum(b.timings.get("verification", 0.0) for b in backends),
            "per_backend_verification_s": {b.name: b.timings.get("verification", 0.0) for b in backends},
            "registrations_made": sum(c.stats["registrations_made"] for c in caches.values()),
            "clouds_prepared": sum(c.stats["clouds_prepared"] for c in caches.values()),
            "kept": {b.name: len(b.closures) for b in backends},
            "decisions": {b.name: _decisions(b) for b in backends}}


@app.command()
@one_line_errors
def main(recording: Path, config: Optional[Path] = typer.Option(None, "--config"),
         detector: list[str] = typer.Option(["descriptor", "pgat"], "--detector"),
         rounds: int = typer.Option(3, min=1, help="rounds of both variants (alternating which runs first)"),
         out: Path = typer.Option(Path("benchmarks/results/shared_features"), "--out")) -> None:
    """Replay the back ends with one shared feature cache and with one cache each; verification time and work."""
    from benchmarks.closure_replay import _known_keys
    from pgat_slam.config import Config, load_config

    with np.load(recording, allow_pickle=False) as f:
        rec = {k: f[k] for k in f.files}
    cfg = load_config(config) if config is not None else Config.model_validate(
        _known_keys(Config, json.loads(str(rec["config_json"]))))
    machine = machine_info()
    passes = {"shared": [], "per_backend": []}
    for r in range(rounds):
        for variant in (("shared", "per_backend") if r % 2 == 0 else ("per_backend", "shared")):
            p = one_pass(rec, cfg, detector, variant == "shared")
            passes[variant].append(p)
            print(f"round {r + 1}/{rounds} {variant}: verification {p['verification_s']:.1f} s, CPU {p['cpu_s']:.1f} s, "
                  f"{p['registrations_made']} registrations, wall {p['wall_s']:.1f} s", file=sys.stderr, flush=True)
    same = all(p["decisions"] == passes["per_backend"][0]["decisions"] for p in passes["shared"] + passes["per_backend"])
    med = {v: float(np.median([p["verification_s"] for p in ps])) for v, ps in passes.items()}
    wall = {v: float(np.median([p["wall_s"] for p in ps])) for v, ps in passes.items()}
    cpu = {v: float(np.median([p["cpu_s"] for p in ps])) for v, ps in passes.items()}
    result = {"command": "python -m benchmarks.shared_features " + " ".join(sys.argv[1:]), "machine": machine,
              "recording": str(recording), "detectors": detector, "rounds": rounds,
              "median_verification_s": med, "median_replay_wall_s": wall, "median_replay_cpu_s": cpu,
              "replay_cpu_ratio_shared_over_per_backend": cpu["shared"] / cpu["per_backend"],
              "verification_ratio_shared_over_per_backend": med["shared"] / med["per_backend"],
              "replay_wall_ratio_shared_over_per_backend": wall["shared"] / wall["per_backend"],
              "registrations_made": {v: ps[0]["registrations_made"] for v, ps in passes.items()},
              "clouds_prepared": {v: ps[0]["clouds_prepared"] for v, ps in passes.items()},
              "kept": passes["shared"][0]["kept"], "same_decisions": same,
              "passes": {v: [{k: x for k, x in p.items() if k != "decisions"} for p in ps] for v, ps in passes.items()}}
    out.mkdir(parents=True, exist_ok=True)
    (out / "shared_features.json").write_text(json.dumps(result, indent=1))
    m = machine
    md = ["# One cache of verification features for every back end", "",
          f"`{result['command']}`: {m['date']}; {m['cpu']}, {m['logical_cores']} logical cores; load average "
          f"{m['load_average_1_5_15']} at the start; commit {m['git_commit']}.", "",
          "| variant | verification s (median, all back ends) | replay wall s (median) | replay CPU s (median) "
          "| registrations made | clouds prepared |", "| --- | --- | --- | --- | --- | --- |"]
    for v in ("per_backend", "shared"):
        md.append(f"| {v} | {med[v]:.1f} | {wall[v]:.1f} | {cpu[v]:.1f} | {result['registrations_made'][v]} "
                  f"| {result['clouds_prepared'][v]} |")
    md += ["", f"Verification shared / per back end: {result['verification_ratio_shared_over_per_backend']:.2f}; "
               f"replay wall: {result['replay_wall_ratio_shared_over_per_backend']:.2f}; replay CPU (this process, "
               f"every thread): {result['replay_cpu_ratio_shared_over_per_backend']:.2f}; kept closures "
               f"{result['kept']}; the same decisions in every pass: {same}."]
    (out / "shared_features.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    app()
