"""``pgat-slam demo``: simulate the demo's world once (cached), then run it with and without loop closure."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from pgat_slam.config import Config, SimulationConfig
from pgat_slam.io.datasets import SIM_MARKER, open_sequence
from pgat_slam.io.output_folder import check_output
from pgat_slam.simulation import simulate
from pipelines.run import compared_detectors, run_sequence


def default_cache() -> Path:
    return Path(os.environ.get("PGAT_SLAM_CACHE", Path.home() / ".cache" / "pgat-slam"))


def simulated_sequence(config, cache: Path | None = None, progress: bool = True) -> Path:
    """The cached folder of a simulated sequence, simulating it first if needed (keyed by its config).
    ``config``: a SimulationConfig, or a sensor profile's configuration (``simulation.profiles.profile_config``)."""
    key = hashlib.sha1(config.model_dump_json().encode()).hexdigest()[:10]
    profile = getattr(config, "profile", None)
    if profile is None:
        path = (cache or default_cache()) / f"sim-seed{config.seed}-s{config.session}-{key}"
    else:
        path = (cache or default_cache()) / f"sim-{profile}-seed{config.sim.seed}-{key}"
    if not (path / SIM_MARKER).is_file():
        if profile is None:
            simulate(path, config, progress=progress, overwrite=True)
        else:
            from pgat_slam.simulation.profiles import simulate_profile

            simulate_profile(path, config, progress=progress, overwrite=True)
    return path


def demo_config(sim: SimulationConfig) -> Config:
    """The pipeline configuration for simulated scans: no deskewing (scans are taken at one pose)."""
    cfg = Config()
    cfg.odometry.data.deskew = False
    cfg.odometry.data.max_range = sim.lidar.max_range
    return cfg


def demo_detectors(config: Config | None = None) -> list[str]:
    """Odometry only and every registered detector that can run (P-GAT when a checkpoint ships)."""
    return compared_detectors(config or Config())[0]


DEMO_PROFILE, DEMO_SEED, DEMO_LENGTH_M = "hdl64_car", 0, 1000.0


def demo_simulation(tiny: bool = False):
    """The demo's world: the HDL-64 car profile's furnished town (world seed 0, a 1 km drive that revisits its
    streets, some the other way; the development suite's car rows), or the tiny preset (a SimulationConfig)."""
    if tiny:
        return SimulationConfig.tiny()
    from pgat_slam.simulation.profiles import profile_config

    return profile_config(DEMO_PROFILE, seed=DEMO_SEED, length=DEMO_LENGTH_M)


def run_demo(out: Path, cache: Path | None = None, tiny: bool = False, viewer: bool = False, progress: bool = True,
             deterministic: bool = False) -> dict:
    check_output(out, overwrite=True)  # before minutes of simulation: a folder pgat-slam did not write is refused
    world = demo_simulation(tiny)
    path = simulated_sequence(world, cache, progress=progress)
    cfg = demo_config(getattr(world, "sim", world))
    cfg.odometry.deterministic = deterministic
    return run_sequence(open_sequence(path), Path(out), cfg, demo_detectors(cfg), overwrite=True,
                        rrd=Path(out) / "recording.rrd", spawn_viewer=viewer, progress=progress)
