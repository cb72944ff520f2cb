"""What importing the library costs: resident memory and wall time of each import statement, each in a fresh
interpreter, against a bare interpreter in the same invocation, and which heavy libraries it loaded.

    python -m benchmarks.import_cost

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
    "import pgat_slam.pgat_detector",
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


if __name__ == "__main__":
    main()
