"""README.md stays short, and every shell command in its code blocks either runs here or is listed below with
the reason it does not (it needs data, or minutes). A command added to the README that is neither fails."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
MAX_LINES = 250
NOT_SHELL = {"python", "py", "text", "yaml", "yml", "json", "toml"}

# Run by this test, in this order (the paths under /tmp are replaced by tmp_path).
RUN = [
    "pgat-slam --help",
    "pgat-slam run --help",
    "pgat-slam simulate /tmp/pgat-tiny --tiny",
    "pgat-slam run /tmp/pgat-tiny --out /tmp/pgat-tiny-out --max-scans 5",
    "pgat-slam dump-config",
]

# Not run here, with the reason.
LISTED = {
    "bash run.sh demo": "minutes: simulates the 2 km default world and runs it twice",
    "bash run.sh test": "minutes: the whole test suite (this test is part of it)",
    "pgat-slam run SEQUENCE --out results/mine [--gt poses.txt] [--config my.yaml] [--compare] [--rrd run.rrd]":
        "a synopsis: SEQUENCE and the bracketed options are placeholders",
    "pgat-slam run /data/kitti/dataset --dataloader kitti --sequence 00 --out results/kitti00":
        "needs KITTI odometry, downloaded by the user",
    "pgat-slam run /data/my_drive --out results/my_drive": "needs the user's own KITTI-layout drive",
    "pgat-slam run /data/mulran/KAIST01 --dataloader mulran --config configs/ouster_keyframes.yaml --out results/kaist01":
        "needs MulRan, downloaded by the user",
    "pgat-slam run /data/newer_college/01_short_experiment --dataloader ncd --out results/ncd01":
        "needs Newer College, downloaded by the user",
    "pgat-slam run /data/drive.bag --topic /velodyne_points --out results/drive": "needs the user's own ROS bag",
    "pgat-slam run SESSION0 --out out0 --save-map out0/map.npz": "SESSION0 is a placeholder for the user's data",
    "pgat-slam run SESSION1 --out out1 --map out0/map.npz --save-map out1/merged.npz --compare":
        "SESSION1 is a placeholder for the user's data (and needs SESSION0's map)",
}


def fenced_blocks(text: str) -> list[tuple[str, list[str]]]:
    """(language, lines) of every fenced code block."""
    blocks, lang, lines = [], None, []
    for line in text.splitlines():
        if line.startswith("```"):
            if lang is None:
                lang, lines = line[3:].strip().lower(), []
            else:
                blocks.append((lang, lines))
                lang = None
        elif lang is not None:
            lines.append(line)
    assert lang is None, "README.md has an unclosed code block"
    return blocks


def shell_commands(text: str) -> list[str]:
    """The commands of every shell code block (language bash, sh, console or none): comments dropped, lines
    continued with a backslash joined, whitespace collapsed."""
    commands = []
    for lang, lines in fenced_blocks(text):
        if lang in NOT_SHELL:
            continue
        pending = ""
        for raw in lines:
            line = re.sub(r"(^|\s)#.*$", "", raw).rstrip()
            if line.endswith("\\"):
                pending += line[:-1] + " "
                continue
            line = " ".join((pending + line).split())
            pending = ""
            if line:
                commands.append(line)
    return commands


def test_readme_is_at_most_250_lines():
    n = len(README.read_text().splitlines())
    assert n <= MAX_LINES, f"README.md has {n} lines (at most {MAX_LINES}); move detail to docs/"


def test_every_readme_command_is_run_or_listed():
    commands = shell_commands(README.read_text())
    unknown = [c for c in commands if c not in RUN and c not in LISTED]
    assert not unknown, ("README commands neither run by tests/test_readme.py nor listed there with a reason:\n"
                         + "\n".join(unknown))
    stale = [c for c in [*RUN, *LISTED] if c not in commands]
    assert not stale, "commands of tests/test_readme.py no longer in README.md:\n" + "\n".join(stale)


def test_the_cheap_readme_commands_run(tmp_path):
    env = {**os.environ, "PGAT_SLAM_CACHE": str(tmp_path / "cache"), "MPLBACKEND": "Agg"}
    exe = Path(sys.executable).with_name("pgat-slam")
    for command in RUN:
        argv = shlex.split(command.replace("/tmp/", f"{tmp_path}/"))
        if argv[0] == "pgat-slam" and exe.exists():
            argv[0] = str(exe)
        out = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
        assert out.returncode == 0, f"{command}: exit {out.returncode}\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}"
        if command == "pgat-slam dump-config":
            assert "detector:" in out.stdout and "odometry:" in out.stdout
    run_out = tmp_path / "pgat-tiny-out"
    for name in ("config.yaml", "metrics.json", "loop_candidates.json", ".pgat-slam-output"):
        assert (run_out / name).is_file(), name


def test_the_links_of_the_readme_and_docs_resolve():
    pages = [README, *sorted((REPO / "docs").rglob("*.md"))]
    broken = []
    for page in pages:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            if not (page.parent / target).exists():
                broken.append(f"{page.relative_to(REPO)}: {target}")
    assert not broken, "\n".join(broken)


def _normalised(line: str) -> str:
    line = line.strip().lstrip("#").strip()
    line = re.sub(r"\]\([^)]*\)", "]()", line)  # link targets change with the page a line moved to
    return " ".join(line.split())


MOVED_FROM = "bc032fe"  # the last commit with the long README; every line of it is in README.md or docs/
# Lines of that README whose content was replaced since by a description of the new behaviour (line numbers there).
SUPERSEDED = {
    **{n: "the old inter-session localisation rule, replaced by the one consistency check (issue 31)"
       for n in range(178, 194)},
    413: "the simulate synopsis, which gained --detour",
    421: "the simulator's traffic sentence, continued by the detour",
    170: "the map detector's re-ranking, which gained the query's sideways views",
    176: "the map detector's P-GAT path, which gained the union with the descriptor's candidates (issue 31)",
    691: "the prepared-cloud LRU, now the feature cache every back end shares (issue 33)",
    692: "the prepared-cloud LRU, now the feature cache every back end shares (issue 33)",
    **{n: "the flat module table, replaced by the drawing of the rooms in docs/pipeline.md (issue 35)"
       for n in range(386, 406)},
    **{n: "the demo's world, now the HDL-64 car profile's furnished town" for n in (20, 436, 437, 446)},
}


# The rooms move (issue 35): module paths and names in the old README's lines are read at their new places.
MODULE_MOVES = {
    "odometry_process": "odometry.process", "odometry": "odometry.odometry", "descriptors": "place.descriptors",
    "bev_encoders": "place.bev_encoders", "detectors": "place.detectors", "pgat_detector": "place.pgat_detector",
    "model": "place.model", "verification": "verification.verify", "consistency": "verification.consistency",
    "datasets": "io.datasets", "poses_io": "io.poses", "output_files": "io.output_files",
    "output_folder": "io.output_folder", "plots": "io.plots", "visualization": "io.visualization",
    "progress": "io.progress",
}
_MOVED = "|".join(sorted(MODULE_MOVES, key=len, reverse=True))


def _at_new_places(line: str) -> str:
    line = re.sub(rf"\bpgat_slam\.({_MOVED})\b", lambda m: "pgat_slam." + MODULE_MOVES[m.group(1)], line)
    line = re.sub(rf"\bpgat_slam/({_MOVED})\.py\b",
                  lambda m: "pgat_slam/" + MODULE_MOVES[m.group(1)].replace(".", "/") + ".py", line)
    return line.replace("pgat_slam/multisession.py", "pgat_slam/multisession/")


def test_nothing_of_the_long_readme_was_lost():
    """Every non-empty line of the README before the move is in README.md or a docs page, modulo heading levels,
    whitespace and link targets."""
    try:
        old = subprocess.run(["git", "show", f"{MOVED_FROM}:README.md"], cwd=REPO, capture_output=True, text=True,
                             timeout=60)
    except OSError:
        pytest.skip("no git")
    if old.returncode != 0:
        pytest.skip(f"commit {MOVED_FROM} is not in this clone")
    have = set()
    for page in [README, *sorted((REPO / "docs").rglob("*.md"))]:
        have.update(_normalised(line) for line in page.read_text().splitlines())
    missing = [f"{i}: {line}" for i, line in enumerate(old.stdout.splitlines(), 1)
               if _normalised(line) and _normalised(_at_new_places(line)) not in have and i not in SUPERSEDED]
    assert not missing, f"{len(missing)} lines of the old README are nowhere now:\n" + "\n".join(missing[:40])
