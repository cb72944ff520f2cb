"""No docstring, config description or shipped-config comment quotes a measured number (issue 35).

Docstrings and ``Field(description=...)`` texts say what a setting or function does, and the comments of the shipped
YAML configs (the users' config descriptions) say what a setting is for; what was measured, on which recording, seed
or machine, belongs to the dated studies in docs/results/, which those texts may point to.

Texts checked: every docstring (module, class, function) and every string-constant ``description=`` keyword of the
.py files under pgat_slam/, pipelines/ and benchmarks/ (a benchmark's docstring may say what it measures and its
targets, not a result), and every comment of configs/**/*.yaml (consecutive comment lines read as one text).

The heuristic (``MEASUREMENT_RULES``) flags the forms a quoted result takes, not numbers as such: defaults, units,
definitions, formula constants, a sensor's spec, array shapes and targets ("<= 10 ms", "under 40 MB") pass.
A text is flagged when it
- gives a recording, sequence or seed a value ("hku1: 57 %", "KITTI odometry 05/06: 99.9th percentile 36-38",
  "seed 1: 0.3 m") or puts a figure on one ("440 keynodes on 05", "1.2 m on seed 1");
- says that a figure was measured, seen or found ("measured 9 deg off", "we saw 3 m", "0.35 m / 0.05 deg found on
  loop pairs", "was 1.2 m on"), or that a setting diverges ("kiss-icp default 2.0 diverges");
- quotes a rate of queries, scans, time ("57 % of scans", "51-63 % of the time") or a percentage with decimals
  ("57.7%"), a metric's value ("ATE 1.2 m", "recall 61 %", "AR@1 57.7"), a gain in points ("by 15-20 points"),
  a count out of a total ("2 of its 11 / 13 kept closures");
- quotes a cost: a time in ms, or what something costs or takes ("costs about a second", "takes ~2 s to start",
  "about 0.5 MB per scan", "1.3 GB"), a speed ratio ("about twice as fast", "9.4x fewer", "several times the"),
  a "N is fastest", or a distortion "by about 0.9 m".
Targets and bounds are not results: a time or size right after "<=", ">=", "<", ">", "under", "over", "below",
"above", "at most", "at least", "target", "up to", "within" or "limit" is not flagged.

``ALLOWED`` lists the genuine false positives, each with its reason; it is to stay short. The rules are checked on
examples both ways, and on the tree before the clean-up (``BEFORE``), where they must find what was cleaned up.
"""

from __future__ import annotations

import ast
import functools
import io
import re
import subprocess
import tarfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PY_DIRS = ("pgat_slam", "pipelines", "benchmarks")
YAML_DIR = "configs"
BEFORE = "8c54782"  # the last commit before issue 35's clean-up of docstrings, descriptions and config comments

# A recording, sequence or seed as the studies name them.
_RECORDING = (r"(?:hku1\w*|riverside\w*|mulran\w*|kaist\w*|newer[ _]college|ncd\w*"
              r"|kitti(?:[ _](?:odometry|raw|bev))?(?:[ _]0\d(?:/0\d)*)?|\b0\d(?:/0\d)*(?![\d.])|seed \d+|world \d+|\bs[0-2](?!\.))")
_NUM = r"[~+\-]?\d[\d.,]*"
_UNIT = r"(?:%|ms|s|min|m|cm|mm|km|deg|rad|MB|GB|kB|points|keynodes|scans|closures|queries|x)"
_COUNTED = r"(?:scans|queries|keynodes|frames|pairs|closures|revisits|runs|candidates|steps|the time|the scans)"
_BOUND = r"(?:<=|>=|<|>|≤|≥|under|over|below|above|at most|at least|target(?:s|ed)?:?|up to|within|limit)\s*$"

MEASUREMENT_RULES: dict[str, re.Pattern] = {
    # "(hku1: 57 % of scans)", "KITTI odometry 05/06: 99.9th percentile", "(05: frames 100/110", "seed 1: 0.3 m"
    "recording given a value": re.compile(_RECORDING + r"\s*:\s*(?:\w+\s+)?" + _NUM, re.I),
    # "about 440 keynodes on 05", "ATE 1.2 m on seed 1", "0.5 m on hku1"
    "figure on a recording": re.compile(r"(?<![@\w.])\d[\d.,]*\s*" + _UNIT + r"?\s+(?:\w+\s+)?(?:on|in|for) (?:the )?"
                                        + _RECORDING + r"\b", re.I),
    # "measured 9 deg off", "measured: the first corner ..., 88 deg off", "we saw 3 m", "measures to 0.2 m"
    "measured figure": re.compile(r"\b(?:measured|measures to|we saw|we see|observed|was seen)\b[^.;]{0,60}?"
                                  r"\d[\d.,]*\s*" + _UNIT + r"\b", re.I),
    # "0.35 m / 0.05 deg found on loop pairs", "was 1.2 m on"
    "figure found": re.compile(r"\d[\d.,]*\s*" + _UNIT + r"\s+(?:\w+\s+)?(?:found|seen|observed|reached) (?:on|in)\b"
                               r"|\bwas\s+" + _NUM + r"\s*" + _UNIT + r"?\s+(?:on|in|for)\b", re.I),
    # "kiss-icp default 2.0 diverges"
    "diverges at a value": re.compile(r"\d[\d.,]*\s*" + _UNIT + r"?\s+(?:diverges|diverged|fails|failed|breaks)\b",
                                      re.I),
    # "57 % of scans", "51-63 % of the time"
    "rate of a count": re.compile(r"\d[\d.]*\s*%\s+(?:of\s+)?" + _COUNTED + r"\b", re.I),
    # "AR@1 57.7% against 67.0%", "(base 34.7%)"
    "percentage with decimals": re.compile(r"\d+\.\d+\s*%"),
    # "ATE 1.2 m", "recall 61 %", "AR@1 57.7", "RPE of 0.4 %"
    "metric value": re.compile(r"(?:\b(?:ATE|ARE|RPE|AR@\d+(?!\d)%?|R@\d+(?!\d))|(?i:\b(?:recall|precision)))\s*"
                               r"(?:of\s+|was\s+|=\s*)?[~+\-]?(?:\d+\.\d+|\d+\s*(?:%|m\b|deg\b|points\b))"),
    # "raises AR@1 on 05 by 15-20 points", "+5.2 points"
    "gain in points": re.compile(r"(?:\bby\s+|\+)" + _NUM + r"(?:\s*-\s*\d[\d.]*)?\s+points\b", re.I),
    # "2 of its 11 / 13 kept closures", "5 of 96 queries"
    "count out of a total": re.compile(r"\b\d+(?:\s*/\s*\d+)?\s+of\s+(?:its\s+|the\s+)?\d+(?:\s*/\s*\d+)?\s+"
                                       r"(?:\w+\s+)?" + _COUNTED + r"\b", re.I),
    # "costs 40 ms", "costs about a second", "takes ~2 s to start", "took 13.5 min"
    "cost": re.compile(r"\b(?:costs?|costing|takes|took|spends?|spent)\s+(?:the\s+\w+\s+)?(?:about\s+|~\s*|only\s+|roughly\s+)?"
                       r"(?:" + _NUM + r"\s*(?:ms|s|min|minutes|seconds|h|MB|GB|kB)\b|a second\b|a minute\b|half\b)",
                       re.I),
    # "about 0.5 MB per scan", "~2 s", "1.3 GB"
    "approximate time or size": re.compile(r"(?:\babout\s+|~\s*)\d[\d.,]*\s*(?:ms|s|min|MB|GB|kB)\b", re.I),
    "memory size": re.compile(r"\d[\d.,]*\s*(?:MB|GB|kB|MiB|GiB)\b"),
    "time in ms": re.compile(r"\d[\d.,]*\s*(?:ms|µs)\b"),
    # "about twice as fast", "9.4x fewer", "several times the exp-and-sum", "1.8x faster"
    "speed ratio": re.compile(r"(?:\b\d[\d.]*\s*x|\btwice|\bthrice|\bseveral times|\b\d+ times)\s+"
                              r"(?:as\s+\w+|faster|slower|fewer|more|less|cheaper|smaller|larger)\b"
                              r"|\bseveral times the\b", re.I),
    # "1 is fastest for small batches"
    "a value is fastest": re.compile(r"\b\d[\d.]*\s+is\s+(?:the\s+)?(?:fastest|slowest|best|worst)\b", re.I),
    # "distort the path by about 0.9 m"
    "by about a figure": re.compile(r"\bby about\s+\d[\d.,]*\s*" + _UNIT + r"\b", re.I),
}

# The rules whose figure may be a bound (a target) rather than a result.
BOUNDABLE = {"cost", "approximate time or size", "memory size", "time in ms"}

# Genuine false positives: (path, a snippet of the flagged text) -> the reason it is not a measurement.
ALLOWED: dict[tuple[str, str], str] = {}


def _normalise(text: str) -> str:
    return " ".join(text.split())


def measurement_hits(text: str) -> list[tuple[str, str]]:
    """(rule, matched text) of every measurement-like figure in ``text``."""
    text = _normalise(text)
    hits = []
    for name, pattern in MEASUREMENT_RULES.items():
        for m in pattern.finditer(text):
            if name in BOUNDABLE and re.search(_BOUND, text[max(0, m.start() - 12):m.start()], re.I):
                continue
            hits.append((name, m.group(0)))
    return hits


def python_texts(root: Path) -> list[tuple[str, int, str, str]]:
    """(path, line, kind, text) of every docstring and string ``description=`` under ``PY_DIRS``."""
    texts = []
    for d in PY_DIRS:
        for path in sorted((root / d).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
            for node in ast.walk(tree):
                if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                    doc = ast.get_docstring(node, clean=False)
                    if doc:
                        texts.append((rel, node.body[0].lineno, "docstring", doc))
                elif (isinstance(node, ast.keyword) and node.arg == "description"
                      and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)):
                    texts.append((rel, node.value.lineno, "description", node.value.value))
    return texts


_COMMENT = re.compile(r"(?:^|\s)#(.*)$")


def yaml_texts(root: Path) -> list[tuple[str, int, str, str]]:
    """(path, first line, "yaml comment", text) of every comment of the shipped configs; consecutive whole-line
    comments are one text, a comment after a value is one text."""
    texts = []
    for path in sorted((root / YAML_DIR).rglob("*.yaml")):
        rel = path.relative_to(root).as_posix()
        block, start = [], 0
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            m = _COMMENT.search(line)
            whole_line = line.lstrip().startswith("#")
            if block and not whole_line:
                texts.append((rel, start, "yaml comment", " ".join(block)))
                block = []
            if m and whole_line:
                if not block:
                    start = i
                block.append(m.group(1))
            elif m:
                texts.append((rel, i, "yaml comment", m.group(1)))
        if block:
            texts.append((rel, start, "yaml comment", " ".join(block)))
    return texts


@functools.lru_cache(maxsize=4)
def _texts(root: Path) -> list[tuple[str, int, str, str]]:
    return python_texts(root) + yaml_texts(root)


def all_texts(root: Path = REPO) -> list[tuple[str, int, str, str]]:
    """Every text checked (parsed once per tree)."""
    return _texts(root)


def findings(root: Path = REPO) -> list[str]:
    """One line per flagged figure that ``ALLOWED`` does not excuse."""
    out = []
    for rel, line, kind, text in all_texts(root):
        norm = _normalise(text)
        for rule, match in measurement_hits(text):
            if any(p == rel and snippet in norm for (p, snippet) in ALLOWED):
                continue
            out.append(f"{rel}:{line} ({kind}) [{rule}] {match!r}")
    return out


def test_texts_are_collected():
    """The collector sees the whole tree (an empty or broken collection would pass the check trivially)."""
    texts = all_texts(REPO)
    kinds = {k: sum(1 for t in texts if t[2] == k) for k in ("docstring", "description", "yaml comment")}
    assert kinds["docstring"] > 500 and kinds["description"] > 200 and kinds["yaml comment"] > 20, kinds
    files = {t[0] for t in texts}
    for expected in ("pgat_slam/odometry/odometry.py", "pipelines/cli.py", "benchmarks/suite.py", "configs/livox_handheld.yaml",
                     "configs/training/paper.yaml"):
        assert expected in files, expected


@pytest.mark.parametrize("text", [
    "(hku1: 57 % of scans)",
    "kiss-icp default 2.0 diverges",
    "0.35 m / 0.05 deg found on loop pairs",
    "the check costs 40 ms",
    "ATE 1.2 m on seed 1",
    "recall 61 %",
    "about twice as fast as scipy's defaults",
    "Scan Context's best shift was measured 9 deg off on a straight road",
    "about 440 keynodes on 05",
    "KITTI odometry 05/06: 99.9th percentile 36-38 deg/s^2",
    "raises the base's AR@1 on 05 by 15-20 points",
    "16 windows scored 4.8k pairs instead of 45k (9.4x fewer) and gave AR@1 57.7% against 67.0%",
    "20000 costs the demo 2 of its 11 / 13 kept closures",
    "importing scipy.stats costs about a second",
    "a child takes ~2 s to start",
    "the demo: about 0.5 MB per scan",
    "overlaps occupied pixels 51-63 % of the time",
    "distort the path by about 0.9 m (median)",
    "torch's softmax costs several times the exp-and-sum",
    "1 is fastest for small batches",
    "the Livox walks drift (s1: 0.21 m ATE)",
    "odometry 2.32 m on s2",
    "we saw 3 m of drift",
])
def test_the_rules_flag_measurements(text):
    assert measurement_hits(text), text


@pytest.mark.parametrize("text", [
    "m; None = max_range / 100 (kiss-icp's rule)",
    "An Ouster OS1-64 (~13k points per scan, 70 deg field of view)",
    "(N, 4, 4) poses -> (N, 3) positions",
    "Issue targets: <= 10 ms median and <= 15 ms 95th percentile per keynode at 5000 keynodes",
    "Target: the default under 40 MB.",
    "a closure is true within 1 m and 3 deg of the reference",
    "AR@1% uses N = max(1, ceil(len(database) / 100)); recall curve AR@1..AR@n_max",
    "m/s the sensor can move (car: 40)",
    "Rays per beam and revolution (768 = 0.47 deg): about 40-50k points per scan.",
    "a keynode every 10 m on a 100 m street grid",
    "``\"fitness 0.498 < 0.500\"``: a failed threshold",
    "Flags: odometry diverged (rotation error over 5 deg)",
    "a 10-25 s stop every 500 m on average, 20 % of them followed by a 15-60 m gap",
    "small (CPU, 1.4 M parameters) or paper (~12 M)",
    "A box over s0..s1 along u",
])
def test_the_rules_pass_what_is_no_measurement(text):
    assert not measurement_hits(text), measurement_hits(text)


def test_no_docstring_description_or_config_comment_quotes_a_measurement():
    found = findings()
    assert not found, (f"{len(found)} measured numbers in docstrings / descriptions / config comments (say what the "
                       "setting does and point to docs/results/<page>.md instead; a genuine false positive goes into "
                       "ALLOWED with its reason):\n" + "\n".join(found))


def test_every_allowance_is_still_needed():
    """An allowance whose text is gone (or no longer flagged) is removed, so the list stays the false positives."""
    texts = [(rel, _normalise(text)) for rel, _, _, text in all_texts()]
    stale = [key for key in ALLOWED
             if not any(rel == key[0] and key[1] in norm and measurement_hits(norm) for rel, norm in texts)]
    assert not stale, stale


# The files that quoted measurements before the clean-up.
CLEANED_UP = (
    "pgat_slam/place/bev_encoders.py", "pgat_slam/config.py", "pgat_slam/verification/consistency.py", "pgat_slam/learning/bev.py",
    "pgat_slam/learning/evaluation.py", "pgat_slam/learning/settings.py", "pgat_slam/learning/sim_keynodes.py",
    "pgat_slam/place/model.py", "pgat_slam/odometry/odometry.py", "pgat_slam/simulation/config.py", "pgat_slam/verification/verify.py",
    "benchmarks/long_run.py", "benchmarks/rerun_size.py", "configs/livox_handheld.yaml",
)


def test_the_rules_find_what_was_cleaned_up(tmp_path):
    """On those files as they were before the clean-up the check fails, in every one of them."""
    try:
        archive = subprocess.run(["git", "archive", BEFORE, *CLEANED_UP], cwd=REPO, capture_output=True, timeout=60)
    except OSError:
        pytest.skip("no git")
    if archive.returncode != 0:
        pytest.skip(f"commit {BEFORE} is not in this clone")
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        try:
            tar.extractall(tmp_path, filter="data")
        except TypeError:  # Python without extraction filters
            tar.extractall(tmp_path)
    for d in (*PY_DIRS, YAML_DIR):
        (tmp_path / d).mkdir(exist_ok=True)
    found = findings(tmp_path)
    assert {line.split(":", 1)[0] for line in found} == set(CLEANED_UP), found
    assert len(found) >= 30, found
