"""Shared fixtures: a tiny simulated sequence, made once per test session."""

from __future__ import annotations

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
    """The simulator's tiny preset written to disk (a ~300 m drive with a revisit)."""
    from pgat_slam.simulation import SimulationConfig, simulate

    return simulate(tmp_path_factory.mktemp("sim") / "tiny", SimulationConfig.tiny(), progress=False)
