"""``python -m benchmarks.pgat_latency``: P-GAT alone: forward throughput, live query latency, memory.

1. Forward pairs/s of the small and paper presets: batch 64 pairs of ``NODES``-node subgraphs.
2. The live detector's (``PGATDetector.detect``) latency per keynode versus database size, on a synthetic
   database: a drive on a 100 m street grid with a keynode every 10 m (so places are revisited), random unit
   descriptors and Scan Context matrices; a randomly initialised model (latency does not depend on training).
   Queries are timed at the end of the database after a warm-up, so the detector's running sums and FAISS
   index are in their steady state. Two paths in the same run: ``cached`` (the default detector: incremental
   shortlist, P-GAT's per-subgraph part kept, fused pair blocks) and ``plain`` (``cache=False``: one
   ``PGAT.forward`` per query, the detector before caching), the baseline the speed-up is a ratio against.
3. The memory P-GAT adds (RSS before importing torch vs. the peak after loading the model and querying a
   5000-keynode database), in a fresh interpreter.
Everything runs with torch threads = 1 and = torch's default, and on CUDA too when it is available.
Issue targets: <= 10 ms median and <= 15 ms 95th percentile per keynode at 5000 keynodes, one CPU thread,
the small preset, flat from 100 to 5000; <= 300 MB added.
Outputs in OUT: pgat_latency.json, .md and pgat_latency.png (latency vs database size).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from benchmarks.common import (
    machine_info,
    peak_rss_mb,
    percentile_ms,
    rss_mb,
    run_worker,
)

console = Console(stderr=True)
DB_SIZES = (100, 1000, 5000)
BATCH, NODES, DIM = 64, 20, 256
SPACING_M, BLOCK_M = 10.0, 100.0
MIN_PROBABILITY = 0.5  # an untrained model scores about 0.5: candidates (and their yaw search) are produced
TARGET_MS, TARGET_P95_MS, TARGET_MB = 10.0, 15.0, 300.0
PATHS = ("cached", "plain")  # PGATDetector(cache=True) and the baseline PGATDetector(cache=False)


def synthetic_database(size: int, seed: int = 0, dim: int = DIM, rings: int = 20, sectors: int = 60):
    """A KeynodeDatabase of ``size`` keynodes 10 m apart along a random drive on a 100 m street grid."""
    from pgat_slam.place.detectors import KeynodeDatabase

    rng = np.random.default_rng(seed)
    headings = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.float64)
    h, xy = 0, np.zeros(2)
    per_block = round(BLOCK_M / SPACING_M)
    db = KeynodeDatabase()
    cloud = np.zeros((1, 3), np.float32)
    for k in range(size):
        if k and k % per_block == 0:  # an intersection: straight on, left or right
            h = (h + rng.choice([0, 1, 3])) % 4
        pose = np.eye(4)
        pose[:2, 3] = xy
        desc = rng.standard_normal(dim).astype(np.float32)
        db.add(k, pose, float(k), desc / np.linalg.norm(desc), rng.random((rings, sectors), dtype=np.float32), cloud)
        xy = xy + SPACING_M * headings[h]
    return db


SCORE_HEAD = "cosine"  # the shipped checkpoint's head; an untrained residual head scores random descriptors near 0


def make_model(preset: str, device: str = "cpu", seed: int = 0):
    """A randomly initialised model of ``preset`` with the shipped checkpoint's score head (SCORE_HEAD)."""
    import torch

    from pgat_slam.place.model import PGAT, PGATConfig

    torch.manual_seed(seed)
    cfg = {"small": PGATConfig.small, "paper": PGATConfig.paper}[preset](score_head=SCORE_HEAD)
    return PGAT(cfg).to(device).eval()


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def forward_throughput(preset: str, device: str, iters: int, warmup: int = 2) -> dict:
    """Pairs/s of one batched forward (BATCH pairs of NODES-node subgraphs, no attention returned)."""
    import torch

    from pgat_slam.place.model import count_parameters

    model = make_model(preset, device)
    g = torch.Generator().manual_seed(0)
    pos = (torch.rand(2, BATCH, NODES, 3, generator=g, dtype=torch.float64) * 100).to(device)
    desc = torch.nn.functional.normalize(torch.randn(2, BATCH, NODES, DIM, generator=g), dim=-1).to(device)
    mask = torch.ones(BATCH, NODES, dtype=torch.bool, device=device)
    times, cpu = [], []
    with torch.no_grad():
        for i in range(warmup + iters):
            _sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            model(pos[0], desc[0], mask, pos[1], desc[1], mask)
            _sync(device)
            if i >= warmup:
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
    ms = float(np.median(times)) * 1e3
    return {"preset": preset, "device": device, "threads": torch.get_num_threads(), "parameters": count_parameters(model),
            "ms_per_forward": ms, "cpu_ms_per_forward": float(np.median(cpu)) * 1e3, "pairs_per_s": BATCH / ms * 1e3,
            "iters": iters}


def _timed(fn, totals: dict, key: str):
    """Wrap ``fn`` so that its CPU time (the process's, one thread) is added to ``totals[key]``."""
    def wrapper(*args, **kwargs):
        t0 = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[key] += time.process_time() - t0
    return wrapper


def query_latency(db, model, device: str, queries: int, warmup: int, cache: bool = True) -> dict:
    """Time ``PGATDetector.detect`` for each of the last ``queries`` keynodes of ``db``.

    Returns per-query wall and CPU seconds (CPU time is what a query costs on an idle core: on a loaded
    machine wall time also counts waiting for one) and the mean CPU time of its parts: the P-GAT forward
    (``PGAT.forward``, or ``prepare`` + ``match`` on the cached path),
    the rest of ``_score`` (stacking the subgraphs into tensors and back), the FAISS shortlist search,
    ``_candidates`` (averaged scores, yaw search) and the rest of ``detect`` (windows, score accumulation).
    """
    from collections import defaultdict

    from pgat_slam.config import Config
    from pgat_slam.place.pgat_detector import PGATDetector

    cfg = Config()
    cfg.detector.pgat.min_probability, cfg.detector.pgat.device = MIN_PROBABILITY, device
    detector = PGATDetector.from_config(cfg, model=model, cache=cache)
    parts: dict[str, float] = defaultdict(float)
    detector._score = _timed(detector._score, parts, "score")
    detector._score_cached = _timed(detector._score_cached, parts, "score")
    detector._candidates = _timed(detector._candidates, parts, "candidates")
    if cache:  # the incremental shortlist, FAISS for new nodes included
        detector._shortlist = _timed(detector._shortlist, parts, "faiss_search")
    else:
        detector._index.search = _timed(detector._index.search, parts, "faiss_search")
    timed_forward, shapes = _timed(model.forward, parts, "forward"), []
    model.prepare = _timed(model.prepare, parts, "forward")

    def forward(pos_a, desc_a, mask_a, pos_b, *args, **kwargs):
        shapes.append((pos_a.shape[0], pos_a.shape[1], pos_b.shape[1]))  # (pairs, query nodes, database nodes)
        return timed_forward(pos_a, desc_a, mask_a, pos_b, *args, **kwargs)

    timed_match = _timed(model.match, parts, "forward")

    def match(xa, xb, *args, **kwargs):
        shapes.append((xa.shape[0], xa.shape[1], xb.shape[1]))
        return timed_match(xa, xb, *args, **kwargs)

    model.forward, model.match = forward, match
    start = len(db) - queries - warmup
    if start < 1:
        raise ValueError(f"a database of {len(db)} keynodes is too small for {queries} + {warmup} queries")
    wall, cpu = [], []
    for q in range(start, len(db)):
        if q == start + warmup:
            parts.clear()
            shapes.clear()
            detector.cache_stats = {"windows": 0, "prepared": 0}
        t0, c0 = time.perf_counter(), time.process_time()
        detector.detect(db, q)
        _sync(device)
        if q >= start + warmup:
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    del model.forward, model.match, model.prepare  # back to the class's methods
    n = len(wall)
    breakdown = {"forward": parts["forward"], "score_other": parts["score"] - parts["forward"],
                 "faiss_search": parts["faiss_search"], "candidates": parts["candidates"]}
    breakdown["detect_other"] = sum(cpu) - sum(breakdown.values())
    stats = detector.cache_stats
    return {"wall_s": wall, "cpu_s": cpu, "parts_ms": {k: v / n * 1e3 for k, v in breakdown.items()},
            "prepared_fraction": stats["prepared"] / stats["windows"] if cache and stats["windows"] else None,
            "mean_forward_shape": np.mean(shapes, axis=0).round(1).tolist() if shapes else None}


def memory_worker(spec: dict) -> dict:
    """In a fresh interpreter: RSS before torch, after import, after the model, peak after the queries."""
    db = synthetic_database(spec["db_size"])
    before = rss_mb()
    import torch

    import pgat_slam.place.pgat_detector  # noqa: F401  (what the pipeline imports for P-GAT)

    after_import = rss_mb()
    torch.set_num_threads(1)
    model = make_model(spec["preset"], spec["device"])
    after_model = rss_mb()
    query_latency(db, model, spec["device"], spec["queries"], warmup=5)
    peak = peak_rss_mb()
    out = {"db_size": spec["db_size"], "preset": spec["preset"], "device": spec["device"], "rss_before_torch_mb": before,
           "rss_after_torch_import_mb": after_import, "rss_after_model_mb": after_model, "peak_rss_mb": peak,
           "added_mb": peak - before}
    if spec["device"].startswith("cuda"):
        out["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def run_latency(out: Path, quick: bool = False, sizes: tuple[int, ...] = DB_SIZES,
                paths: tuple[str, ...] = PATHS) -> dict:
    """Measure everything, write pgat_latency.json/.md/.png into OUT, return the report."""
    import torch

    from pgat_slam.io.poses import write_json_atomic, write_text_atomic

    machine = machine_info()
    default_threads = torch.get_num_threads()
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    iters = {"small": 2 if quick else 20, "paper": 1 if quick else 5}
    queries, warmup = (40, 12) if quick else (100, 15)
    thread_settings = [1] if quick else sorted({1, default_threads})

    forward, latency = [], []
    for device in devices:
        for threads in thread_settings if device == "cpu" else [default_threads]:
            torch.set_num_threads(threads)
            for preset in ("small", "paper"):
                r = forward_throughput(preset, device, iters[preset], warmup=1 if quick else 2)
                forward.append(r)
                console.print(f"forward {preset:<5} {device} threads={threads}: {r['pairs_per_s']:8.0f} pairs/s "
                              f"({r['ms_per_forward']:.1f} ms / {BATCH} pairs)", highlight=False)
            for size in sizes:
                db = synthetic_database(size)
                for path in paths:  # the same database and model weights for both paths
                    t = query_latency(db, make_model("small", device), device, queries, warmup, cache=path == "cached")
                    latency.append({"db_size": size, "preset": "small", "device": device, "threads": threads,
                                    "path": path, "median_ms": percentile_ms(t["wall_s"], 50),
                                    "p95_ms": percentile_ms(t["wall_s"], 95),
                                    "cpu_median_ms": percentile_ms(t["cpu_s"], 50),
                                    "cpu_p95_ms": percentile_ms(t["cpu_s"], 95), "parts_ms": t["parts_ms"],
                                    "mean_forward_shape_pairs_n_m": t["mean_forward_shape"],
                                    "prepared_fraction": t["prepared_fraction"], "queries": len(t["wall_s"])})
                    r = latency[-1]
                    console.print(f"detect  small {path:<6} {device} threads={threads} db={size:5d}: median "
                                  f"{r['median_ms']:.1f} ms (CPU {r['cpu_median_ms']:.1f} ms), p95 {r['p95_ms']:.1f} ms; "
                                  + ", ".join(f"{k} {v:.1f}" for k, v in r["parts_ms"].items()), highlight=False)
    torch.set_num_threads(default_threads)
    memory = [run_worker({"worker": "pgat_memory", "db_size": max(sizes), "preset": p, "device": d,
                          "queries": queries}) for d in devices for p in ("small", "paper")]

    report = {"machine": machine, "default_threads": default_threads, "score_head": SCORE_HEAD, "batch": BATCH, "nodes": NODES,
              "descriptor_dim": DIM, "forward": forward, "latency": latency, "memory": memory,
              "targets": {"latency_ms_at_5000": TARGET_MS, "p95_ms_at_5000": TARGET_P95_MS,
                          "added_memory_mb": TARGET_MB},
              "verdict": verdict(latency, memory),
              "setup": {"spacing_m": SPACING_M, "min_probability": MIN_PROBABILITY, "queries": queries,
                        "warmup": warmup, "detector": "PGATDetector with the default Config().detector settings"}}
    out = Path(out)
    write_json_atomic(out / "pgat_latency.json", report)
    write_text_atomic(out / "pgat_latency.md", to_markdown(report))
    plot_latency(latency, out / "pgat_latency.png")
    report["files"] = [str(out / f"pgat_latency{s}") for s in (".json", ".md", ".png")]
    return report


def verdict(latency: list[dict], memory: list[dict]) -> dict:
    """The issue's targets, checked on CPU with one thread and the small preset, on the first path measured
    (the cached detector unless ``--no-cache``); the speed-up is plain / cached median at the largest database."""
    rows = [r for r in latency if r["device"] == "cpu" and r["threads"] == 1]
    path = rows[0]["path"]
    cpu1 = {r["db_size"]: r for r in rows if r["path"] == path}
    plain = {r["db_size"]: r for r in rows if r["path"] == "plain"}
    largest, smallest = max(cpu1), min(cpu1)
    mem = [m["added_mb"] for m in memory if m["device"] == "cpu" and m["preset"] == "small"]
    best = cpu1[largest]
    return {"path": path, "median_ms_at_largest": best["median_ms"], "p95_ms_at_largest": best["p95_ms"],
            "cpu_median_ms_at_largest": best["cpu_median_ms"], "cpu_p95_ms_at_largest": best["cpu_p95_ms"],
            "cpu_speedup_vs_plain": (plain[largest]["cpu_median_ms"] / best["cpu_median_ms"]
                                     if path != "plain" and largest in plain else None),
            "largest_db": largest,
            "growth_smallest_to_largest": best["median_ms"] / cpu1[smallest]["median_ms"],
            "speedup_vs_plain": (plain[largest]["median_ms"] / best["median_ms"]
                                 if path != "plain" and largest in plain else None),
            "latency_target_met": best["median_ms"] <= TARGET_MS and best["p95_ms"] <= TARGET_P95_MS,
            "cpu_latency_target_met": best["cpu_median_ms"] <= TARGET_MS and best["cpu_p95_ms"] <= TARGET_P95_MS,
            "added_mb_small": mem[0] if mem else None,
            "memory_target_met": bool(mem) and mem[0] <= TARGET_MB}


PARTS = ("forward", "score_other", "faiss_search", "candidates", "detect_other")


def _rows(report: dict) -> tuple[list[list[str]], list[list[str]], list[list[str]]]:
    fwd = [[r["preset"], f"{r['parameters'] / 1e6:.2f} M", r["device"], str(r["threads"]), f"{r['ms_per_forward']:.1f}",
            f"{r['cpu_ms_per_forward']:.1f}", f"{r['pairs_per_s']:.0f}"] for r in report["forward"]]
    lat = [[str(r["db_size"]), r["path"], r["device"], str(r["threads"]), f"{r['median_ms']:.2f}", f"{r['p95_ms']:.2f}",
            f"{r['cpu_median_ms']:.2f}", f"{r['cpu_p95_ms']:.2f}", *(f"{r['parts_ms'][k]:.2f}" for k in PARTS),
            "x".join(f"{v:g}" for v in r["mean_forward_shape_pairs_n_m"] or []),
            "-" if r.get("prepared_fraction") is None else f"{r['prepared_fraction']:.2f}"] for r in report["latency"]]
    mem = [[m["preset"], m["device"], str(m["db_size"]), f"{m['rss_before_torch_mb']:.0f}",
            f"{m['rss_after_torch_import_mb']:.0f}", f"{m['rss_after_model_mb']:.0f}", f"{m['peak_rss_mb']:.0f}",
            f"{m['added_mb']:.0f}"] for m in report["memory"]]
    return fwd, lat, mem


FWD_COLS = ("preset", "parameters", "device", "threads", f"ms / forward ({BATCH} pairs)", "CPU ms", "pairs/s")
LAT_COLS = ("keynodes", "path", "device", "threads", "median [ms]", "p95 [ms]", "CPU median [ms]", "CPU p95 [ms]",
            "forward", "tensors",
            "FAISS", "candidates", "rest of detect", "forward shape (pairs x N x M)", "windows prepared afresh")
MEM_COLS = ("preset", "device", "keynodes", "RSS before torch [MB]", "after import", "after model", "peak after queries",
            "added [MB]")


def to_markdown(report: dict) -> str:
    m, v = report["machine"], report["verdict"]

    def table(header, rows):
        return "\n".join(["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
                         + ["| " + " | ".join(r) + " |" for r in rows])

    fwd, lat, mem = _rows(report)
    return "\n".join([
        "# P-GAT latency", "",
        f"{m['date']}; {m['cpu']}, {m['logical_cores']} logical cores; load average at start "
        f"{', '.join(map(str, m['load_average_1_5_15']))}; torch {m['versions']['torch']} (default threads "
        f"{report['default_threads']}); commit {m['git_commit']}. Randomly initialised models with the shipped "
        f"checkpoint's score head ({report.get('score_head', SCORE_HEAD)}).", "",
        f"## Forward throughput ({report['batch']} pairs of {report['nodes']}-node subgraphs)", "", table(FWD_COLS, fwd), "",
        "## Live detector: latency per keynode (small preset)", "",
        f"Synthetic drive, a keynode every {report['setup']['spacing_m']:.0f} m; min_probability "
        f"{report['setup']['min_probability']} so candidates and their yaw search are produced; "
        f"{report['setup']['queries']} timed queries after {report['setup']['warmup']} warm-up ones. Wall time on a "
        "loaded machine includes waiting for a core; CPU time is the query's own cost. The parts are mean CPU ms: "
        "the P-GAT forward, building its input tensors and reading the output back, the FAISS shortlist search, "
        "_candidates (averaging, yaw search) and the rest of detect (windows, score accumulation). Path `cached` is "
        "the default detector, `plain` the baseline without caches (`PGATDetector(cache=False)`), measured in the "
        "same run on the same database; 'windows prepared afresh' is the fraction of database windows whose "
        "per-subgraph part was not kept from the previous query (random descriptors make the shortlist churn more "
        "than real ones).", "",
        table(LAT_COLS, lat), "",
        "## Memory added by P-GAT", "", table(MEM_COLS, mem), "",
        "## Targets (CPU, one thread, small preset)", "",
        f"- latency at {v['largest_db']} keynodes ({v['path']} path): {v['median_ms_at_largest']:.2f} ms median, "
        f"{v['p95_ms_at_largest']:.2f} ms p95 (targets <= {TARGET_MS:.0f} / {TARGET_P95_MS:.0f} ms): "
        f"{'met' if v['latency_target_met'] else 'NOT met'}; growth from the smallest database: "
        f"{v['growth_smallest_to_largest']:.2f}x" + ("" if v["speedup_vs_plain"] is None else
                                                     f"; {v['speedup_vs_plain']:.2f}x faster than the plain path"),
        f"- CPU time per query at {v['largest_db']} keynodes (the query's own cost, without the waiting for a "
        f"core): {v['cpu_median_ms_at_largest']:.2f} ms median, {v['cpu_p95_ms_at_largest']:.2f} ms p95"
        + ("" if v["cpu_speedup_vs_plain"] is None else f"; {v['cpu_speedup_vs_plain']:.2f}x less than the plain path")
        + f" (targets <= {TARGET_MS:.0f} / {TARGET_P95_MS:.0f} ms: {'met' if v.get('cpu_latency_target_met') else 'NOT met'})",
        f"- memory added: {_fmt_mb(v['added_mb_small'])} (target <= {TARGET_MB:.0f} MB): "
        f"{'met' if v['memory_target_met'] else 'NOT met'}", ""])


def _fmt_mb(v) -> str:
    return "-" if v is None else f"{v:.0f} MB"


def plot_latency(latency: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for key in sorted({(r["device"], r["threads"], r["path"]) for r in latency}):
        rows = sorted((r for r in latency if (r["device"], r["threads"], r["path"]) == key), key=lambda r: r["db_size"])
        x = [r["db_size"] for r in rows]
        name = f"{key[2]}, {key[0]}, {key[1]} thread(s)"
        line, = ax.plot(x, [r["median_ms"] for r in rows], "o-", label=f"{name}: median")
        ax.plot(x, [r["p95_ms"] for r in rows], "x--", color=line.get_color(), label=f"{name}: p95")
    ax.axhline(TARGET_MS, color="red", lw=0.8, ls=":", label=f"target median {TARGET_MS:.0f} ms")
    ax.axhline(TARGET_P95_MS, color="red", lw=0.8, ls="-.", label=f"target p95 {TARGET_P95_MS:.0f} ms")
    ax.set_xscale("log")
    ax.set_xlabel("keynodes in the database")
    ax.set_ylabel("PGATDetector.detect per keynode [ms]")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    ax.set_title("P-GAT live query latency (small preset)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def print_report(report: dict) -> None:
    out = Console(width=160)
    fwd, lat, mem = _rows(report)
    for title, cols, rows in (("P-GAT forward", FWD_COLS, fwd), ("PGATDetector.detect per keynode", LAT_COLS, lat),
                              ("memory added by P-GAT", MEM_COLS, mem)):
        t = Table(title=title)
        for c in cols:
            t.add_column(c, justify="right")
        for r in rows:
            t.add_row(*r)
        out.print(t)
    v = report["verdict"]
    speedup = "" if v["speedup_vs_plain"] is None else f", {v['speedup_vs_plain']:.2f}x faster than plain"
    console.print(f"latency target {'met' if v['latency_target_met'] else 'NOT met'} ({v['path']} path): "
                  f"{v['median_ms_at_largest']:.2f} ms median, {v['p95_ms_at_largest']:.2f} ms p95 at {v['largest_db']} "
                  f"keynodes ({v['growth_smallest_to_largest']:.2f}x the smallest{speedup}); memory target "
                  f"{'met' if v['memory_target_met'] else 'NOT met'}: {_fmt_mb(v['added_mb_small'])}", highlight=False)
    for f in report.get("files", []):
        console.print(f"wrote {f}", highlight=False)


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def main(
    out: Path = typer.Option(Path("benchmarks/results"), "--out", "-o", help="output folder"),
    quick: bool = typer.Option(False, "--quick", help="fewer iterations and queries (well under 2 minutes)"),
    sizes: Optional[str] = typer.Option(None, help="comma-separated database sizes (default 100,1000,5000)"),
    no_cache: bool = typer.Option(False, "--no-cache", help="measure only the plain detector (cache=False)"),
) -> None:
    """P-GAT forward throughput, live detector latency versus database size, and memory."""
    try:
        size_list = tuple(int(s) for s in sizes.split(",")) if sizes else DB_SIZES
    except ValueError:
        console.print(f"[bold red]error:[/] --sizes must be comma-separated integers, got '{sizes}'", highlight=False)
        raise typer.Exit(code=2)
    try:
        report = run_latency(out, quick, size_list, ("plain",) if no_cache else PATHS)
    except ValueError as e:
        console.print(f"[bold red]error:[/] {str(e).splitlines()[0]}", highlight=False)
        raise typer.Exit(code=2)
    print_report(report)


if __name__ == "__main__":
    app()
