"""Nothing a user owns is overwritten (issue 30): every output path checked before the run, published
atomically, never onto an input.

Each test is named for the issue's numbered case; the last test draws random collisions between every
path option and checks that no input changes and no complete output is replaced without --overwrite.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import REPO, interrupt_at, write_subsequence
from pipelines.cli import app


def invoke(*args, command: str = "run") -> tuple[int, str]:
    """The CLI in-process: (exit code, output); a traceback fails the test."""
    extra = ["--no-progress"] if command == "run" else []
    result = CliRunner().invoke(app, [command, *map(str, args), *extra])
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.output


def errors(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("error:")]


def snapshot(*paths: Path) -> dict[str, bytes]:
    """Every file under ``paths`` (files or folders) -> its bytes."""
    found = {}
    for p in paths:
        p = Path(p)
        files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else []
        found.update({str(f): f.read_bytes() for f in files})
    return found


@pytest.fixture(scope="module")
def seq(small_seq, tmp_path_factory) -> Path:
    """Eight scans of the tiny simulated drive (fast runs)."""
    return write_subsequence(small_seq, tmp_path_factory.mktemp("seq8") / "seq", 8)


@pytest.fixture(scope="module")
def saved_map(seq, fast_config, tmp_path_factory) -> Path:
    """A complete map written by a run of ``seq``."""
    tmp = tmp_path_factory.mktemp("map")
    code, out = invoke(seq, "--out", tmp / "run", "--config", fast_config, "--save-map", tmp / "map.npz")
    assert code == 0, out
    return tmp / "map.npz"


def fresh_map(saved_map: Path, where: Path) -> Path:
    where.parent.mkdir(parents=True, exist_ok=True)
    where.write_bytes(saved_map.read_bytes())
    return where


# ---------------------------------------------------------------------------------------------------------
# case 1: --save-map and --rrd never write over an input or a file pgat-slam did not write


@pytest.mark.parametrize("option", ["--save-map", "--rrd"])
def test_case1_save_map_and_rrd_never_replace_an_input_scan(tmp_path, seq, fast_config, option):
    scan = seq / "velodyne" / "000000.bin"
    before = snapshot(seq)
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, option, scan, "--overwrite")
    assert code == 2 and option in errors(out)[0] and "inside the SEQUENCE" in errors(out)[0]
    assert snapshot(seq) == before and not (tmp_path / "o").exists()


@pytest.mark.parametrize("option", ["--save-map", "--rrd"])
def test_case1_save_map_and_rrd_never_replace_the_reference(tmp_path, seq, fast_config, option):
    gt = tmp_path / "g.txt"
    gt.write_text((seq / "poses.txt").read_text())
    before = gt.read_bytes()
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--gt", gt, option, gt, "--overwrite")
    assert code == 2 and "--gt" in errors(out)[0]
    assert gt.read_bytes() == before


def test_case1_an_existing_file_needs_overwrite_and_pgat_slams_mark(tmp_path, seq, fast_config):
    mine = tmp_path / "notes.npz"
    np.savez(mine, a=np.arange(3))
    before = mine.read_bytes()
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--save-map", mine)
    assert code == 2 and "exists (pass --overwrite" in errors(out)[0]
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--save-map", mine, "--overwrite")
    assert code == 2 and "not written by pgat-slam" in errors(out)[0]
    assert mine.read_bytes() == before


# ---------------------------------------------------------------------------------------------------------
# case 2: --overwrite never deletes a file the same command reads


def test_case2_overwrite_never_deletes_a_map_inside_out(tmp_path, seq, fast_config):
    d0 = tmp_path / "d0"
    code, out = invoke(seq, "--out", d0, "--config", fast_config, "--save-map", d0 / "map.npz")
    assert code == 0, out
    before = (d0 / "map.npz").read_bytes()
    code, out = invoke(seq, "--out", d0, "--config", fast_config, "--overwrite", "--map", d0 / "map.npz")
    assert code == 2 and "holds the --map input" in errors(out)[0]
    assert (d0 / "map.npz").read_bytes() == before


def test_case2_overwrite_never_deletes_a_config_inside_out(tmp_path, seq, fast_config):
    d0 = tmp_path / "d0"
    assert invoke(seq, "--out", d0, "--config", fast_config)[0] == 0
    cfg = d0 / "config.yaml"  # the run's own copy of its configuration, used as the next run's input
    before = cfg.read_bytes()
    code, out = invoke(seq, "--out", d0, "--config", cfg, "--overwrite")
    assert code == 2 and "holds the --config input" in errors(out)[0]
    assert cfg.read_bytes() == before


# ---------------------------------------------------------------------------------------------------------
# case 3: an interrupted run leaves a complete map or recording as it was


def test_case3_interrupted_run_keeps_the_complete_map_and_recording(tmp_path, seq, fast_config, saved_map,
                                                                    monkeypatch):
    m = fresh_map(saved_map, tmp_path / "m.npz")
    rrd = tmp_path / "r.rrd"
    assert invoke(seq, "--out", tmp_path / "first", "--config", fast_config, "--rrd", rrd)[0] == 0
    before = snapshot(m, rrd)
    interrupt_at(monkeypatch, 5)
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--save-map", m, "--rrd", rrd,
                       "--overwrite")
    assert code == 130, out
    assert snapshot(m, rrd) == before  # the complete files, untouched
    assert (tmp_path / "m.partial.npz").is_file() and (tmp_path / "r.partial.rrd").is_file()
    assert (tmp_path / "o.partial").is_dir() and not (tmp_path / "o").exists()
    assert "m.partial.npz" in out
    metrics = json.loads((tmp_path / "o.partial" / "metrics.json").read_text())
    assert metrics["saved_map"]["path"].endswith("m.partial.npz")


# ---------------------------------------------------------------------------------------------------------
# case 4: two runs into one output folder


def test_case4_a_second_run_into_a_folder_being_written_refuses(tmp_path, seq, fast_config):
    holder = textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        from pgat_slam.io.output_files import Output, OutputLocks
        locks = OutputLocks()
        locks.acquire(Output(Path({str(tmp_path / 'o')!r}), "--out", folder=True))
        print("locked", flush=True)
        sys.stdin.readline()
        locks.release()
    """)
    p = subprocess.Popen([sys.executable, "-c", holder], cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert p.stdout.readline().strip() == "locked"
        code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config)
        assert code == 2 and "being written by another pgat-slam command" in errors(out)[0]
        assert f"process {p.pid}" in errors(out)[0]
        assert not (tmp_path / "o").exists()
    finally:
        p.communicate("\n", timeout=30)
    assert invoke(seq, "--out", tmp_path / "o", "--config", fast_config)[0] == 0  # free again
    assert not list(tmp_path.glob(".*.lock"))  # released locks leave nothing behind


# ---------------------------------------------------------------------------------------------------------
# case 5: train --out


TINY = ["--epochs", "2", "--device", "cpu", "--threads", "1"]


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory) -> Path:
    from pgat_slam.learning.keynode_data import make_synthetic_runs, save_npz

    path = tmp_path_factory.mktemp("toy") / "toy.npz"
    save_npz(path, make_synthetic_runs(num_runs=2, length_m=300.0, descriptor_dim=32, seed=0))
    return path


@pytest.fixture
def tiny_training(monkeypatch):
    """A one-layer model, whatever the preset: training takes a second."""
    import pipelines.train as train_module
    from pgat_slam.place.model import PGATConfig

    tiny = PGATConfig.small(descriptor_dim=32, hidden_dim=32, num_layers=1, num_heads=2, pos_mlp_hidden=[16])
    monkeypatch.setattr(train_module, "model_preset", lambda *a, **k: tiny)


def train_args(data: Path, out: Path) -> list:
    cfg = out.parent / "train.yaml"
    if not cfg.exists():
        cfg.write_text("data:\n  encoder: toy\ntrain:\n  pairs_per_epoch: 32\n  batch_size: 16\n  max_travel: 60\n")
    return ["--data", data, "--out", out, "--config", cfg, *TINY]


def test_case5_train_refuses_an_existing_checkpoint_without_overwrite(tmp_path, toy_data, tiny_training):
    out = tmp_path / "pgat.pt"
    code, text = invoke(*train_args(toy_data, out), command="train")
    assert code == 0, text
    before = snapshot(tmp_path)
    code, text = invoke(*train_args(toy_data, out), command="train")
    assert code == 2 and "exists (pass --overwrite" in errors(text)[0]
    assert snapshot(tmp_path) == before
    code, text = invoke(*train_args(toy_data, out), "--overwrite", command="train")
    assert code == 0, text
    assert json.loads(out.with_suffix(".json").read_text())["written_by"] == "pgat-slam"


def test_case5_interrupted_training_leaves_the_old_checkpoint_and_a_resumable_partial(tmp_path, toy_data,
                                                                                        tiny_training, monkeypatch):
    import pgat_slam.learning.training as training

    out = tmp_path / "pgat.pt"
    assert invoke(*train_args(toy_data, out), command="train")[0] == 0
    before = snapshot(out, out.with_suffix(".png"), out.with_suffix(".json"))
    plot = training.plot_history
    calls = []

    def plot_then_stop(history, path):  # Ctrl-C right after epoch 1 was written
        plot(history, path)
        calls.append(path)
        if len(calls) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(training, "plot_history", plot_then_stop)
    code, text = invoke(*train_args(toy_data, out), "--overwrite", command="train")
    assert code == 130
    line = errors(text)[0]
    assert "pgat.partial.pt" in line and "--resume" in line and "was not changed" in line
    assert snapshot(out, out.with_suffix(".png"), out.with_suffix(".json")) == before
    partial = tmp_path / "pgat.partial.pt"
    assert partial.is_file() and (tmp_path / "pgat.partial.png").is_file()
    monkeypatch.setattr(training, "plot_history", plot)
    code, text = invoke(*train_args(toy_data, out), "--overwrite", "--resume", partial, command="train")
    assert code == 0, text
    assert not partial.exists() and out.is_file()  # the continued partial became the checkpoint


# ---------------------------------------------------------------------------------------------------------
# case 6: a bad output path is refused before the run


def test_case6_a_bad_save_map_path_is_refused_before_any_work(tmp_path, seq, fast_config, monkeypatch):
    import pipelines.run as run_module

    ran = []
    monkeypatch.setattr(run_module.SlamPipeline, "run", lambda self, **k: ran.append(1))
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--save-map", blocker / "map.npz")
    assert code == 2 and "--save-map" in errors(out)[0] and "is a file, not a folder" in errors(out)[0]
    assert ".partial-" not in errors(out)[0]  # names the user's path, not a hidden temporary one
    code, out = invoke(seq, "--out", tmp_path / "x", "--config", fast_config, "--save-map", tmp_path / "x")
    assert code == 2 and "same path" in errors(out)[0]
    assert not ran and not (tmp_path / "o").exists() and not (tmp_path / "x").exists()


def test_case6_rrd_into_an_unwritable_place_exits_2(tmp_path, seq, fast_config):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--rrd", blocker / "r.rrd")
    assert code == 2 and "--rrd" in errors(out)[0]
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--rrd", "/proc/pgat-slam-test.rrd")
    assert code == 2 and "cannot write into /proc" in errors(out)[0]


# ---------------------------------------------------------------------------------------------------------
# case 7: smaller ones


def test_case7_a_complete_rerun_says_it_removed_the_earlier_partial(tmp_path, seq, fast_config, monkeypatch):
    with monkeypatch.context() as m:
        interrupt_at(m, 4)
        assert invoke(seq, "--out", tmp_path / "o", "--config", fast_config)[0] == 130
    assert (tmp_path / "o.partial").is_dir()
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config)
    assert code == 0 and "o.partial" in out and "earlier interrupted run" in out


def test_case7_save_map_equal_to_map_is_refused(tmp_path, seq, fast_config, saved_map):
    m = fresh_map(saved_map, tmp_path / "m.npz")
    before = m.read_bytes()
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--map", m, "--save-map", m,
                       "--overwrite")
    assert code == 2 and "--save-map" in errors(out)[0] and "--map" in errors(out)[0]
    assert m.read_bytes() == before


def test_case7_rrd_and_save_map_on_one_path_is_refused(tmp_path, seq, fast_config):
    x = tmp_path / "x.out"
    code, out = invoke(seq, "--out", tmp_path / "o", "--config", fast_config, "--rrd", x, "--save-map", x)
    assert code == 2 and "same path" in errors(out)[0] and not x.exists()


def test_eval_json_and_dump_config_follow_the_same_rule(tmp_path, fast_config):
    mine = tmp_path / "mine.yaml"
    mine.write_text("my notes\n")
    code, out = invoke(mine, command="dump-config")
    assert code == 2 and "exists (pass --overwrite" in errors(out)[0]
    code, out = invoke(mine, "--overwrite", command="dump-config")
    assert code == 2 and "not written by pgat-slam" in errors(out)[0] and mine.read_text() == "my notes\n"
    ours = tmp_path / "cfg.yaml"
    assert invoke(ours, command="dump-config")[0] == 0
    assert invoke(ours, "--overwrite", command="dump-config")[0] == 0  # pgat-slam's own file: replaced
    code, out = invoke(fast_config, "--config", fast_config, "--overwrite", command="dump-config")
    assert code == 2 and "--config" in errors(out)[0]


def test_formats_recognised_are_the_ones_written():
    from pgat_slam.loop_closer import MAP_FORMAT
    from pgat_slam.place.model import CHECKPOINT_FORMAT
    from pgat_slam.io.output_files import CHECKPOINT_FORMAT_NAME, MAP_FORMAT_NAME

    assert MAP_FORMAT.startswith(MAP_FORMAT_NAME) and CHECKPOINT_FORMAT.startswith(CHECKPOINT_FORMAT_NAME)


# ---------------------------------------------------------------------------------------------------------
# randomised: every pair of path options


def test_random_path_collisions_never_change_an_input_nor_replace_without_overwrite(tmp_path, seq, fast_config,
                                                                                   saved_map):
    """Random draws of --out / --save-map / --rrd among the inputs (--map, --gt, --config, a scan, the
    sequence), each other, paths inside each other, a user's file and files pgat-slam wrote."""
    rng = random.Random(30)
    codes = []
    for trial in range(36):
        root = tmp_path / f"t{trial}"
        root.mkdir()
        gt = root / "gt.txt"
        gt.write_text((seq / "poses.txt").read_text())
        cfg = root / "config.yaml"
        cfg.write_text(Path(fast_config).read_text())
        m = fresh_map(saved_map, root / "map.npz")
        user = root / "user.dat"
        user.write_text("the user's own file\n")
        ours_map = fresh_map(saved_map, root / "old_map.npz")
        ours_dir = root / "old_out"
        assert invoke(seq, "--out", ours_dir, "--config", cfg, "--max-scans", "3")[0] == 0
        scan = seq / "velodyne" / "000001.bin"
        collisions = [m, gt, cfg, scan, seq, user, ours_map, ours_dir, ours_dir / "inner.rrd"]
        out = rng.choice([root / "new_dir"] * 4 + [ours_dir] * 2 + [seq, user, ours_map, m])
        fresh = [root / "new.npz", root / "new.rrd", out / "inner.out", root / "sub" / "x.out"]
        save_map = rng.choice(fresh * 4 + collisions + [out, None, None, None])
        rrd = rng.choice(fresh * 4 + collisions + [out, save_map, None, None, None])
        use_map = rng.random() < 0.3
        overwrite = rng.random() < 0.5
        args = [seq, "--out", out, "--config", cfg, "--gt", gt, "--max-scans", "4"]
        args += ["--save-map", save_map] if save_map is not None else []
        args += ["--rrd", rrd] if rrd is not None else []
        args += ["--map", m] if use_map else []
        args += ["--overwrite"] if overwrite else []
        inputs = snapshot(seq, gt, cfg, m, user)
        complete = snapshot(ours_map, ours_dir)
        code, text = invoke(*args)
        codes.append(code)
        assert code in (0, 2, 3), (args, text)
        assert snapshot(seq, gt, cfg, m, user) == inputs, (args, text)  # no input, no user file changed
        if not overwrite:
            assert snapshot(ours_map, ours_dir) == complete, (args, text)
        if code == 2:
            assert len(errors(text)) == 1, text
        leftovers = [p.name for p in root.rglob("*") if ".partial-" in p.name or p.name.endswith(".lock")]
        assert not leftovers, (args, leftovers)
    assert codes.count(2) >= 10 and codes.count(2) <= len(codes) - 6, codes  # both refusals and real runs drawn


def test_max_scans_zero_is_a_bad_option_not_a_failed_registration(tmp_path, seq):
    code, out = invoke(seq, "--out", tmp_path / "o", "--max-scans", "0")
    assert code == 2 and "--max-scans" in out and "registered" not in out
    assert not (tmp_path / "o").exists()
