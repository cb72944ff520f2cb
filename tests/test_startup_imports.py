"""Start-up: which heavy libraries a command imports, and when (not how long it takes: benchmarks/startup.py
measures that). ``pgat-slam --help`` needs none of them; a run imports each only where it is used: no torch
without the P-GAT detector, no FAISS without a loop detector, matplotlib only after the scan loop (the plot),
rerun only with a recording."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO, shared_data

HEAVY = ("torch", "open3d", "gtsam", "rerun", "matplotlib", "faiss", "scipy", "kiss_icp")

# Runs the CLI as `pgat-slam ARGS` in this interpreter and writes, as JSON to the file named by argv[1], the heavy
# libraries loaded when SlamPipeline.run returned (the scan loop's end; null when no run happened) and at exit.
PROBE = """
import json, runpy, sys
heavy = set({heavy!r})
loaded = lambda: sorted({{m.split('.')[0] for m in sys.modules}} & heavy)
seen = {{"after_scan_loop": None}}
out, sys.argv = sys.argv[1], ["pgat-slam", *sys.argv[2:]]
if any(a == "run" for a in sys.argv) and "--help" not in sys.argv:
    import pipelines.slam
    scan_loop = pipelines.slam.SlamPipeline.run
    def run(self, *args, **kwargs):
        front = scan_loop(self, *args, **kwargs)
        seen["after_scan_loop"] = loaded()
        return front
    pipelines.slam.SlamPipeline.run = run
code = 0
try:
    runpy.run_module("pipelines.cli", run_name="__main__")
except SystemExit as e:
    code = e.code or 0
seen["at_exit"], seen["code"] = loaded(), code
open(out, "w").write(json.dumps(seen))
"""


def probe(tmp_path: Path, *args: str) -> dict:
    out = tmp_path / "probe.json"
    p = subprocess.run([sys.executable, "-c", PROBE.format(heavy=HEAVY), str(out), *args], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return json.loads(out.read_text())


def test_importing_the_cli_loads_no_heavy_library():
    code = f"import sys, pipelines.cli; print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))))"
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == []


@pytest.mark.parametrize("args", [("--help",), ("run", "--help"), ("train", "--help"), ("simulate", "--help")])
def test_help_loads_no_heavy_library(tmp_path, args):
    seen = probe(tmp_path, *args)
    assert seen["code"] == 0
    assert seen["at_exit"] == []


@pytest.fixture(scope="module")
def three_scans() -> Path:
    return shared_data("real/kitti_raw_hdl64_short")


@pytest.mark.parametrize("detector, never", [
    ("none", {"torch", "faiss"}),  # the odometry-only back end needs neither P-GAT nor a descriptor index
    ("descriptor", {"torch"}),
    ("pgat", set()),  # torch may load at the detector's creation or at its first forward pass
])
def test_a_run_imports_each_library_where_it_is_used(tmp_path, three_scans, detector, never):
    seen = probe(tmp_path, "run", str(three_scans), "--max-scans", "3", "--out", str(tmp_path / "out"),
                 "--no-progress", "--detector", detector)
    assert seen["code"] in (0, 3), seen  # 3: outputs written, odometry untrusted (3 scans)
    assert {"kiss_icp", "gtsam"} <= set(seen["after_scan_loop"])  # the odometry, the pose graph
    assert not {"matplotlib", "rerun"} & set(seen["after_scan_loop"])  # the plot comes after the scan loop
    assert "matplotlib" in seen["at_exit"] and "rerun" not in seen["at_exit"]  # rerun: only with --rrd / --viewer
    assert not never & set(seen["at_exit"])
    assert (tmp_path / "out" / "trajectories.png").is_file()
