"""Start-up against kiss_icp_pipeline: the whole process and the time to the first registered scan, both tools
run as a user runs them (their console scripts, their defaults) on the same scans, interleaved.

    python -m benchmarks.startup                        # kitti5, kitti22, sim150; 5 repeats
    python -m benchmarks.startup --cases kitti5 --repeats 3 --variants child,descriptor,noplot

Cases: ``kitti5`` / ``kitti22``: the first 5 / all 22 real HDL-64 scans of ``kitti_raw_hdl64_short``
(``../shared/data/real`` beside the repository, or ``--kitti``); ``sim150``: the first 150 scans of the demo's
simulated drive (``pgat-slam demo``'s cached default world, simulated here first if it is not cached).

Tools: ``kiss`` = ``kiss_icp_pipeline DATA -n N`` (its defaults, in a scratch working directory, where it
writes its results/); ``pgat`` = ``pgat-slam run DATA --max-scans N --out SCRATCH --overwrite`` (its defaults).
``--variants`` adds configurations of pgat-slam that take one cost away, to attribute the gap (none is a
default): ``child`` (``odometry.process: child``), ``descriptor`` (``--detector descriptor``: no torch),
``noplot`` (``output.plot: false``: no matplotlib). ``--tree DIR`` adds ``tree``: ``pgat-slam run`` with its
defaults from another checkout (DIR first on PYTHONPATH: a candidate change against this one, in one invocation).

Each repeat runs every tool once on every case, the order reversed on odd repeats (so a drift of the machine's
load does not favour one tool). Reported: medians of the wall time of the whole process (launch to exit), of the
time to the first registered scan (launch to the end of the first KISS-ICP local-map update, in whichever
process registers; a ``sitecustomize`` probe on PYTHONPATH records it, for both tools alike) and, for pgat-slam,
of its own ``timing_s.wall`` (metrics.json); the speed ratio kiss / tool (median of the per-repeat ratios; 1.0 =
as fast as kiss_icp_pipeline, the target is >= 0.95) and the extra seconds tool - kiss (median of the per-repeat
differences; the 5-scan target is <= 2 s). Progress lines go to stderr; results (rewritten after every repeat) to
``benchmarks/results/NAME.{json,md}`` (``--name``, default startup).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import REPO, machine_info

KITTI = REPO.parent / "shared" / "data" / "real" / "kitti_raw_hdl64_short"
CASES = {"kitti5": ("kitti", 5), "kitti22": ("kitti", None), "sim150": ("sim", 150)}
VARIANTS = {  # name -> (extra pgat-slam arguments, YAML config text or None)
    "child": ([], "odometry:\n  process: child\n"),
    "descriptor": (["--detector", "descriptor"], None),
    "noplot": ([], "output:\n  plot: false\n"),
}
SPEED_TARGET = 0.95  # kiss / pgat, whole process
EXTRA_TARGET_S = 2.0  # pgat - kiss on 5 scans, whole process

# Imported by every interpreter started with PYTHONPATH=<probe dir> (both tools, and pgat-slam's odometry child):
# after kiss_icp.mapping loads, VoxelHashMap.update (the last step of registering a scan, in KISS-ICP's own
# register_frame and in pgat-slam's Odometry.register) appends time.time() to $PGAT_STARTUP_PROBE at its first
# return. It looks at one module name per import: a few microseconds in all.
PROBE = '''
import os, sys, time
_out = os.environ.get("PGAT_STARTUP_PROBE")
if _out:
    class _StartupProbe:
        def find_spec(self, name, path=None, target=None):
            if name != "kiss_icp.mapping":
                return None
            from importlib.machinery import PathFinder
            spec = PathFinder.find_spec(name, path)
            if spec is None or spec.loader is None:
                return spec
            exec_module = spec.loader.exec_module

            def exec_and_patch(module):
                exec_module(module)
                update = module.VoxelHashMap.update
                done = []

                def timed_update(self, *args, **kwargs):
                    result = update(self, *args, **kwargs)
                    if not done:
                        done.append(True)
                        with open(_out, "a") as f:
                            f.write(f"{time.time():.6f}\\n")
                    return result

                module.VoxelHashMap.update = timed_update
            spec.loader.exec_module = exec_and_patch
            return spec
    sys.meta_path.insert(0, _StartupProbe())
'''


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def sim_sequence() -> Path:
    """The demo's simulated drive (simulated and cached first if needed: minutes)."""
    from pipelines.demo import demo_simulation, simulated_sequence

    return simulated_sequence(demo_simulation(), progress=True)


def commands(case: str, data: Path, scans: int | None, scratch: Path, tools: list[str]) -> dict[str, list[str]]:
    kiss, pgat = shutil.which("kiss_icp_pipeline"), shutil.which("pgat-slam")
    if kiss is None or pgat is None:
        raise SystemExit("kiss_icp_pipeline and pgat-slam must be on PATH")
    kiss_data = data / "velodyne" if (data / "velodyne").is_dir() else data  # the simulator's scans folder
    out = {"kiss": [kiss, str(kiss_data), *(["-n", str(scans)] if scans else [])]}
    for tool in tools:
        if tool == "kiss":
            continue
        args, yaml = ([], None) if tool in ("pgat", "tree") else VARIANTS[tool]
        cmd = [pgat, "run", str(data), "--out", str(scratch / f"{case}_{tool}"), "--overwrite", *args,
               *(["--max-scans", str(scans)] if scans else [])]
        if yaml is not None:
            cfg = scratch / f"{tool}.yaml"
            cfg.write_text(yaml)
            cmd += ["--config", str(cfg)]
        out[tool] = cmd
    return out


def run_once(cmd: list[str], scratch: Path, probe_dir: Path, metrics: Path | None, tree: Path | None = None) -> dict:
    stamp = scratch / "first_scan.txt"
    stamp.unlink(missing_ok=True)
    path = [str(probe_dir), *([str(tree)] if tree else []), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = dict(os.environ, PGAT_STARTUP_PROBE=str(stamp), PYTHONPATH=os.pathsep.join(path))
    cwd = scratch / "cwd"
    cwd.mkdir(exist_ok=True)
    t0 = time.time()
    p = subprocess.run(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wall = time.time() - t0
    if p.returncode not in (0, 3):  # 3: done, odometry untrusted (outputs written)
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}: {p.stderr.strip().splitlines()[-1:]}")
    firsts = [float(v) for v in stamp.read_text().split()] if stamp.is_file() else []
    row = {"wall_s": wall, "first_scan_s": min(firsts) - t0 if firsts else None}
    if metrics is not None and metrics.is_file():
        row["work_s"] = json.loads(metrics.read_text())["timing_s"]["wall"]
    return row


def median(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def summarise(rows: dict[str, list[dict]]) -> dict:
    kiss = rows["kiss"]
    out = {}
    for tool, runs in rows.items():
        s = {"wall_s": median([r["wall_s"] for r in runs]),
             "first_scan_s": median([r["first_scan_s"] for r in runs]),
             "work_s": median([r.get("work_s") for r in runs]), "repeats": len(runs)}
        if tool != "kiss":
            s["speed_vs_kiss"] = median([k["wall_s"] / r["wall_s"] for k, r in zip(kiss, runs)])
            s["extra_s"] = median([r["wall_s"] - k["wall_s"] for k, r in zip(kiss, runs)])
            s["first_scan_extra_s"] = median([r["first_scan_s"] - k["first_scan_s"] for k, r in zip(kiss, runs)
                                              if r["first_scan_s"] is not None and k["first_scan_s"] is not None])
        out[tool] = s
    return out


def fmt(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = ["# Start-up: pgat-slam run against kiss_icp_pipeline", "",
             f"`{result['command']}`", "",
             f"{m['date']}, {m['cpu']}, {m['logical_cores']} logical cores, load average at the start "
             f"{m['load_average_1_5_15']}, commit {m['git_commit']}; {result['repeats']} interleaved repeats, medians.",
             "", "| case | scans | tool | whole process [s] | first registered scan [s] | run's own work [s] | "
             "speed vs kiss (>= 0.95) | extra vs kiss [s] | first scan extra [s] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for case, c in result["cases"].items():
        for tool, s in c["summary"].items():
            lines.append(f"| {case} | {c['scans']} | {tool} | {fmt(s['wall_s'])} | {fmt(s['first_scan_s'])} | "
                         f"{fmt(s['work_s'])} | {fmt(s.get('speed_vs_kiss'))} | {fmt(s.get('extra_s'), '+.2f')} | "
                         f"{fmt(s.get('first_scan_extra_s'), '+.2f')} |")
    lines += ["", "speed vs kiss: kiss_icp_pipeline's whole-process time over the tool's, per repeat, median. "
              "extra: the tool's whole-process time minus kiss_icp_pipeline's, per repeat, median. "
              "pgat = `pgat-slam run` with its defaults; other rows take one cost away (benchmarks/startup.py)."]
    if result.get("tree"):
        lines.append(f"tree = `pgat-slam run` with its defaults from {result['tree']['path']} at {result['tree']['commit']}.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="kitti5,kitti22,sim150", help=f"comma-separated, of {', '.join(CASES)}")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--variants", default="", help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--kitti", type=Path, default=KITTI, help="the kitti_raw_hdl64_short folder")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results", help="folder for NAME.{json,md}")
    ap.add_argument("--tree", type=Path, default=None, help="another checkout, run as the tool 'tree'")
    ap.add_argument("--name", default="startup", help="file stem of the results (default startup)")
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    variants = [v for v in args.variants.split(",") if v]
    for name in cases + variants:
        if name not in CASES and name not in VARIANTS:
            raise SystemExit(f"unknown case or variant '{name}'")
    tools = ["kiss", "pgat", *variants, *(["tree"] if args.tree else [])]
    machine = machine_info()
    data = {"kitti": args.kitti, "sim": sim_sequence() if "sim150" in cases else None}
    result = {"command": "python -m benchmarks.startup " + " ".join(argv if argv is not None else sys.argv[1:]),
              "machine": machine, "repeats": args.repeats, "cases": {},
              "tree": None if args.tree is None else {"path": str(args.tree), "commit": subprocess.run(
                  ["git", "rev-parse", "--short", "HEAD"], cwd=args.tree, capture_output=True, text=True).stdout.strip()}}
    with tempfile.TemporaryDirectory(prefix="pgat-startup-") as tmp:
        scratch = Path(tmp)
        probe_dir = scratch / "probe"
        probe_dir.mkdir()
        (probe_dir / "sitecustomize.py").write_text(PROBE)
        plan = {}
        for case in cases:
            source, scans = CASES[case]
            plan[case] = commands(case, data[source], scans, scratch, tools)
            result["cases"][case] = {"data": str(data[source]), "scans": scans or len(list(Path(data[source]).iterdir())),
                                     "commands": {t: " ".join(c) for t, c in plan[case].items()},
                                     "runs": {t: [] for t in tools}}
        for r in range(args.repeats):
            order = [(case, tool) for case in cases for tool in tools]
            for case, tool in order if r % 2 == 0 else order[::-1]:
                metrics = None if tool == "kiss" else scratch / f"{case}_{tool}" / "metrics.json"
                row = run_once(plan[case][tool], scratch, probe_dir, metrics, args.tree if tool == "tree" else None)
                result["cases"][case]["runs"][tool].append(row)
                log(f"repeat {r + 1}/{args.repeats} {case} {tool}: whole {row['wall_s']:.2f} s, first scan "
                    f"{fmt(row['first_scan_s'])} s" + (f", work {row['work_s']:.2f} s" if "work_s" in row else ""))
            write(result, args.out, args.name, r + 1)  # after every repeat: a run stopped early keeps what it has
    for case, c in result["cases"].items():
        for tool, s in c["summary"].items():
            if tool != "kiss":
                log(f"{case} {tool}: speed vs kiss {fmt(s['speed_vs_kiss'])}x, extra {fmt(s['extra_s'], '+.2f')} s")
    log(f"wrote {args.out / (args.name + '.json')} and {args.out / (args.name + '.md')}")
    return result


def write(result: dict, out: Path, name: str, repeats_done: int) -> None:
    result["repeats"] = repeats_done
    for c in result["cases"].values():
        c["summary"] = summarise(c["runs"])
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / f"{name}.md").write_text(markdown(result))


if __name__ == "__main__":
    main()
