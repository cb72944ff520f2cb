"""What importing the library costs: resident memory and wall time of each import statement, each in a fresh
interpreter, against a bare interpreter in the same invocation, and which heavy libraries it loaded.

    python -m benchmarks.import_cost
    python -m benchmarks.import_cost --overlap [REPEATS]   # does a background thread hide an import?
    python -m benchmarks.import_cost --libraries [REPEATS] # what each library a run imports costs on its own

(the last two also write benchmarks/results/import_cost_{overlap,libraries}.json)

The target for ``from pgat_slam import Config, LoopCloser`` (what a plug-in user needs) is under 100 MB
resident and none of torch, open3d, gtsam, rerun loaded.
"""

from __future__ import annotations

import json
import subprocess
import sys

from benchmarks.common import REPO

HEAVY = ("torch", "open3d", "gtsam", "rerun", "kiss_icp", "faiss", "scipy", "matplotlib")
STATEMENTS = (
    "pass",  # the bare interpreter: the baseline
    "import pgat_slam",
    "from pgat_slam import Config, LoopCloser",
    "from pgat_slam import Config, LoopCloser; LoopCloser(Config())",
    "import pgat_slam.place.pgat_detector",
)
TARGET_MB = 100.0

PROBE = """
import json, sys, time
t0 = time.perf_counter()
{statement}
wall = time.perf_counter() - t0
from benchmarks.common import rss_mb
heavy = sorted({{m.split('.')[0] for m in sys.modules}} & set({heavy!r}))
print(json.dumps({{"rss_mb": rss_mb(), "import_s": wall, "heavy": heavy}}))
"""


def measure(statement: str) -> dict:
    code = PROBE.format(statement=statement, heavy=HEAVY)
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    if out.returncode != 0:
        raise RuntimeError(f"{statement!r} failed: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> list[dict]:
    rows = [{"statement": s, **measure(s)} for s in STATEMENTS]
    base = rows[0]["rss_mb"]
    print(f"{'statement':<66} {'RSS [MB]':>9} {'vs bare':>8} {'import [s]':>10}  heavy libraries loaded")
    for r in rows:
        print(f"{r['statement']:<66} {r['rss_mb']:>9.1f} {r['rss_mb'] - base:>+8.1f} {r['import_s']:>10.2f}  "
              f"{', '.join(r['heavy']) or '-'}")
    plugin = next(r for r in rows if r["statement"] == "from pgat_slam import Config, LoopCloser")
    verdict = "under" if plugin["rss_mb"] < TARGET_MB else "OVER"
    print(f"from pgat_slam import Config, LoopCloser: {plugin['rss_mb']:.1f} MB resident, {verdict} the {TARGET_MB:.0f} MB target")
    return rows


# --overlap: torch imported in a background thread while the main thread imports what a run imports before its
# first scan (open3d, scipy.spatial, gtsam, matplotlib.figure), against the same imports one after the other, each
# in a fresh interpreter. A thread hides the import only where one of them releases the GIL: the wall time of
# "thread" would approach the larger of the two parts instead of their sum, and its CPU seconds exceed its wall.
OVERLAP_PROBE = """
import json, resource, sys, threading, time
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime
mode = {mode!r}
t0, c0 = time.perf_counter(), cpu()
def background():
    import torch  # noqa: F401
if mode == "thread":
    worker = threading.Thread(target=background)
    worker.start()
if mode != "torch":
    import open3d, scipy.spatial, gtsam, matplotlib.figure  # noqa: F401,E401
if mode == "thread":
    worker.join()
elif mode != "others":
    background()
print(json.dumps({{"wall_s": time.perf_counter() - t0, "cpu_s": cpu() - c0}}))
"""
OVERLAP_MODES = ("torch", "others", "sequential", "thread")


def overlap(repeats: int = 5) -> dict:
    import statistics

    runs = {m: [] for m in OVERLAP_MODES}
    for r in range(repeats):
        for mode in OVERLAP_MODES if r % 2 == 0 else OVERLAP_MODES[::-1]:
            out = subprocess.run([sys.executable, "-c", OVERLAP_PROBE.format(mode=mode)], cwd=REPO, capture_output=True,
                                 text=True, timeout=300, check=True)
            runs[mode].append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(f"repeat {r + 1}/{repeats} {mode}: {runs[mode][-1]['wall_s']:.2f} s", file=sys.stderr, flush=True)
    med = {m: {k: statistics.median(x[k] for x in v) for k in ("wall_s", "cpu_s")} for m, v in runs.items()}
    ratio = statistics.median(t["wall_s"] / s["wall_s"] for t, s in zip(runs["thread"], runs["sequential"]))
    print(f"{'mode':<12} {'wall [s]':>9} {'CPU [s]':>8} {'CPU/wall':>9}   ({repeats} interleaved repeats, medians)")
    for m in OVERLAP_MODES:
        print(f"{m:<12} {med[m]['wall_s']:>9.2f} {med[m]['cpu_s']:>8.2f} {med[m]['cpu_s'] / med[m]['wall_s']:>9.2f}")
    print(f"thread / sequential wall: {ratio:.2f} (median of per-repeat ratios; a hidden torch import would give about "
          f"{max(med['torch']['wall_s'], med['others']['wall_s']) / (med['torch']['wall_s'] + med['others']['wall_s']):.2f})")
    return save("import_cost_overlap", {"medians": med, "thread_over_sequential": ratio, "runs": runs})


# --libraries: each library ``pgat-slam run`` imports, alone in a fresh interpreter, against the bare interpreter
# and against what kiss_icp_pipeline imports before its first scan (its CLI and the PCD reader's open3d).
LIBRARIES = ("pass", "import kiss_icp.tools.cmd, open3d", "import pipelines.cli", "import pgat_slam.config",
             "import open3d", "import scipy.spatial", "import gtsam", "import faiss", "import torch",
             "import pgat_slam.place.pgat_detector", "import matplotlib.figure")


def libraries(repeats: int = 5) -> dict:
    import statistics

    runs = {s: [] for s in LIBRARIES}
    for r in range(repeats):
        for statement in LIBRARIES if r % 2 == 0 else LIBRARIES[::-1]:
            runs[statement].append(measure(statement))
        print(f"repeat {r + 1}/{repeats} done", file=sys.stderr, flush=True)
    med = {s: {k: statistics.median(x[k] for x in v) for k in ("import_s", "rss_mb")} for s, v in runs.items()}
    print(f"{'statement':<40} {'import [s]':>10} {'RSS [MB]':>9}   ({repeats} interleaved repeats, medians)")
    for s in LIBRARIES:
        print(f"{s:<40} {med[s]['import_s']:>10.2f} {med[s]['rss_mb']:>9.1f}")
    return save("import_cost_libraries", {"medians": med, "runs": runs})


def save(name: str, result: dict) -> dict:
    """``result`` with the machine and the command, written to benchmarks/results/NAME.json."""
    from benchmarks.common import machine_info

    result = {"command": "python -m benchmarks.import_cost " + " ".join(sys.argv[1:]), "machine": machine_info(), **result}
    path = REPO / "benchmarks" / "results" / f"{name}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {path}", file=sys.stderr)
    return result


if __name__ == "__main__":
    if sys.argv[1:2] == ["--libraries"]:
        libraries(int(sys.argv[2]) if len(sys.argv) > 2 else 5)
    elif sys.argv[1:2] == ["--overlap"]:
        overlap(int(sys.argv[2]) if len(sys.argv) > 2 else 5)
    else:
        main()
