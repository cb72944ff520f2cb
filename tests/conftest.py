"""Shared fixtures: a tiny simulated sequence, made once per test session."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_data(relative: str) -> Path:
    """A path under ../shared/data, or skip the test with a message when it is absent."""
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"needs {path} (the shared real-data folder is absent)")
    return path


@pytest.fixture(scope="session")
def tiny_sequence(tmp_path_factory) -> Path:
    """The simulator's tiny preset written to disk (a ~360 m drive: laps around one block)."""
    from pgat_slam.simulation import SimulationConfig, simulate

    return simulate(tmp_path_factory.mktemp("sim") / "tiny", SimulationConfig.tiny(), progress=False)


CLI_TIMEOUT_S = 60


@pytest.fixture(scope="session")
def rerun_cli(tmp_path_factory):
    """Run the rerun CLI with its own config folder and analytics disabled (the first call may otherwise
    stop on an analytics notice)."""
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path_factory.mktemp("rerun-config")))
    cmd = [sys.executable, "-m", "rerun"]
    try:
        subprocess.run(cmd + ["analytics", "disable"], env=env, capture_output=True, timeout=CLI_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"rerun CLI not usable: {e}")

    def run(*args: str) -> str:
        out = subprocess.run(cmd + list(args), env=env, capture_output=True, text=True, timeout=CLI_TIMEOUT_S)
        assert out.returncode == 0, out.stderr
        return out.stdout

    return run


def chunks(printout: str) -> dict[str, list[str]]:
    """`rerun rrd print` output -> {entity path: [chunk texts]}."""
    found: dict[str, list[str]] = {}
    for part in printout.split("Chunk(")[1:]:
        m = re.search(r"with (\d+) rows .*? - (/\S+)", part)
        if m:
            found.setdefault(m.group(2), []).append(part)
    return found




@pytest.fixture
def one_torch_thread():
    """Small tensors: one torch thread is faster and steadier than several."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def write_subsequence(src: Path, dst: Path, n: int) -> Path:
    """The first ``n`` scans of the simulated sequence ``src`` written to ``dst``, in the simulator's layout."""
    import shutil

    from pgat_slam.io.datasets import SIM_MARKER

    (dst / "velodyne").mkdir(parents=True)
    shutil.copy(src / SIM_MARKER, dst / SIM_MARKER)
    for name in ("poses.txt", "times.txt"):
        (dst / name).write_text("".join((src / name).read_text().splitlines(keepends=True)[:n]))
    for f in sorted((src / "velodyne").iterdir())[:n]:
        shutil.copy(f, dst / "velodyne" / f.name)
    return dst


def sim_config():
    """A Config for simulated scans: no deskewing, 60 m range, one KISS-ICP thread (TBB reductions are
    order-dependent otherwise), no plot."""
    from pgat_slam.config import Config

    cfg = Config()
    cfg.odometry.data.deskew = False
    cfg.odometry.data.max_range = 60.0
    cfg.odometry.registration.max_num_threads = 1
    cfg.output.plot = False
    return cfg


def write_config(cfg, folder: Path) -> Path:
    """``cfg`` written as YAML to ``folder``/config.yaml."""
    from pgat_slam.config import dump_config

    path = folder / "config.yaml"
    path.write_text(dump_config(cfg))
    return path


def interrupt_at(monkeypatch, scan: int) -> None:
    """Make every sequence ``open_sequence`` returns raise KeyboardInterrupt (Ctrl-C) when scan ``scan`` is read."""
    import pgat_slam.io.datasets

    opened = pgat_slam.io.datasets.open_sequence

    def interrupting(*args, **kwargs):
        sequence = opened(*args, **kwargs)
        inner = sequence.dataset

        class Dataset:  # the kiss-icp dataset, with Ctrl-C at scan ``scan``
            def __len__(self):
                return len(inner)

            def __getitem__(self, i):
                if i == scan:
                    raise KeyboardInterrupt
                return inner[i]

        sequence.dataset = Dataset()
        return sequence

    monkeypatch.setattr(pgat_slam.io.datasets, "open_sequence", interrupting)


@pytest.fixture(scope="session")
def small_seq(tiny_sequence, tmp_path_factory) -> Path:
    """The first 30 scans of the tiny simulated sequence, in the simulator's layout."""
    return write_subsequence(tiny_sequence, tmp_path_factory.mktemp("small") / "seq", 30)


@pytest.fixture(scope="session")
def fast_config(tmp_path_factory) -> Path:
    """A configuration file for simulated scans (:func:`sim_config`)."""
    return write_config(sim_config(), tmp_path_factory.mktemp("cfg"))


def pytest_configure(config):
    """KISS-ICP's thread count is fixed by the first KissICP of a process: pin this test process to one
    thread, so that in-process reruns compare bytes (runs in fresh processes keep kiss-icp's default)."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    import pgat_slam.odometry.odometry as odometry

    cfg = load_config(None)
    cfg.registration.max_num_threads = 1
    KissICP(cfg)
    odometry._process_threads = 1
