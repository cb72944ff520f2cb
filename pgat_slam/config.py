"""One typed configuration for every stage, read from YAML and written next to every run.

Sections follow the data flow: odometry -> keynodes -> descriptor -> detector -> verification ->
graph -> output. Unknown keys are rejected by name at every level.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pgat_slam.verification.consistency import ConsistencyConfig
from pgat_slam.place.descriptors import DescriptorConfig
from pgat_slam.graph import GraphConfig
from pgat_slam.keynodes import KeynodeConfig
from pgat_slam.odometry.odometry import OdometryConfig
from pgat_slam.verification.verify import VerificationConfig

if TYPE_CHECKING:
    from pgat_slam.simulation.config import SimulationConfig

_SIMULATION_NAMES = ("LidarConfig", "RouteConfig", "SimulationConfig", "WorldConfig")


def __getattr__(name: str):
    """The simulator's configuration classes, re-exported here but imported only when asked for (the
    simulator package loads open3d)."""
    if name in _SIMULATION_NAMES:
        from pgat_slam.simulation import config as simulation_config

        return getattr(simulation_config, name)
    raise AttributeError(f"module 'pgat_slam.config' has no attribute {name!r}")


class PGATDetectorConfig(BaseModel):
    """The live P-GAT detector (causal subgraphs, shortlist, averaged scores)."""

    model_config = ConfigDict(extra="forbid")

    checkpoint: Optional[Path] = Field(None, description="P-GAT checkpoint; None = the shipped default")
    window_m: float = Field(100.0, gt=0, description="m of travel spanned by the query and database subgraphs")
    shortlist_k: int = Field(8, ge=1, description="base-descriptor nearest keynodes whose subgraphs P-GAT scores")
    min_probability: float = Field(0.8, gt=0, lt=1, description="averaged P-GAT probability needed to become a candidate")
    candidates: Literal["union", "pgat"] = Field(
        "union", description="union: the base descriptor detector's candidates (as `descriptor` proposes them) and "
        "P-GAT's own, so P-GAT never sends fewer revisits to verification than its base; pgat: P-GAT's own only (the paper)")
    device: str = Field("cpu", description="torch device for P-GAT: cpu, cuda, cuda:N or mps")
    threads: int = Field(1, ge=0, description="torch CPU threads (0 = torch's default); the detector's batches "
                         "are small, so more threads add overhead rather than speed (docs/results/pgat_latency.md)")

    @field_validator("device")
    @classmethod
    def _torch_device(cls, device: str) -> str:
        """Checked here: torch would reject it only when the checkpoint is loaded, and blame the checkpoint. No
        'auto': the detector hands the name to torch as it is."""
        if not re.fullmatch(r"cpu|cuda(:\d+)?|mps", device):
            raise ValueError(f"{device!r} is not a device (cpu, cuda, cuda:N, mps)")
        return device


class DetectorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field("pgat", description="loop detector: a registered name (pgat_slam.place.detectors.available_detectors())")
    exclude_recent_m: float = Field(60.0, ge=0, description="m of most recent travel that is never a loop candidate")
    exclude_recent_s: float = Field(20.0, ge=0, description="s; keynodes this recent are never loop candidates (travel "
                                    "alone is overstated by jittery odometry)")
    exclude_recent_keynodes: int = Field(3, ge=1, description="this many most recent keynodes are never loop candidates")
    top_k: int = Field(10, ge=1, description="nearest neighbours retrieved from the descriptor index")
    max_candidates: int = Field(3, ge=1, description="candidates verified per keynode, best first")
    max_descriptor_distance: float = Field(0.4, gt=0, le=1, description="Scan Context distance above which a neighbour is dropped")
    max_closures_per_keynode: int = Field(1, ge=1, description="verified closures kept per keynode")
    pgat: PGATDetectorConfig = Field(default_factory=PGATDetectorConfig)

    @field_validator("name")
    @classmethod
    def _registered(cls, name: str) -> str:
        from pgat_slam.place.detectors import available_detectors

        if name not in available_detectors():
            raise ValueError(f"unknown detector {name!r}; registered: {', '.join(available_detectors())}")
        return name


class OutputConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kitti: bool = Field(True, description="write poses in KITTI 3x4 format")
    tum: bool = Field(True, description="write poses in TUM format")
    plot: bool = Field(True, description="write a trajectory plot PNG")
    # The Rerun recording: scans are nearly all of its bytes (12 per point). Keynode scans are logged at
    # world/keynode_scan, the others (every n-th) at world/scan; the defaults keep the demo's 2 km well under
    # 40 MB (benchmarks/rerun_size.py).
    rerun_scan_every: int = Field(10, ge=1, description="log every n-th scan to the Rerun recording (keynodes always)")
    rerun_scan_points: int = Field(2000, ge=0, description="points per logged non-keynode scan (random subsample; 0 = all)")
    rerun_keynode_points: int = Field(12000, ge=0, description="points per logged keynode scan (random subsample; 0 = all)")
    rerun_everything: bool = Field(False, description="log every scan at full resolution (a large recording: "
                                   "docs/results/rerun_size.md)")
    true_closure_radius: float = Field(5.0, gt=0, description="m; keynodes the reference puts this close are a revisit (place-recognition recall, near/far)")


class MultisessionConfig(BaseModel):
    """A new session against a prior map (``pgat-slam run SEQ --map MAP``)."""

    model_config = ConfigDict(extra="forbid")

    prior: Literal["fixed", "loose", "graph"] = Field(
        "fixed", description="the prior map's poses: fixed; held each by a loose prior; or 'graph': the map's own pose "
        "graph (relative poses of consecutive keynodes, its closures) joins the session's, anchored at its first keynode")
    loose_trans_sigma: float = Field(0.5, gt=0, description="m, sigma of the loose prior on each map keynode position")
    loose_rot_sigma: float = Field(0.01, gt=0, description="rad, sigma of the loose prior on each map keynode rotation")
    top_k: int = Field(10, ge=1, description="map keynodes shortlisted by the base descriptor per query keynode, "
                       "around which P-GAT compares the map's subgraphs")
    rerank_k: int = Field(50, ge=1, description="map keynodes shortlisted by the base descriptor per query keynode "
                          "for Scan Context's re-ranking when the query has offset views (else top_k); the best max_candidates "
                          "are verified. The whole map is searched, and a keynode passed a few metres to the side "
                          "ranks low in the base descriptor until its views are compared")
    max_candidates: int = Field(2, ge=1, description="inter-session candidates verified per keynode")
    # Read by nothing since inter-session closures pass the session's one consistency check (consistency.min_support);
    # kept so that configurations and maps written before still load.
    min_agreeing: int = Field(3, ge=1, description="unused: the session localises on consistency.min_support")
    min_span_m: float = Field(20.0, ge=0, description="unused: the session localises on consistency.min_support")
    hypothesis_keynodes: int = Field(30, ge=1, description="unused: the session localises on consistency.min_support")


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    keynodes: KeynodeConfig = Field(default_factory=KeynodeConfig)
    descriptor: DescriptorConfig = Field(default_factory=DescriptorConfig)
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    verification: VerificationConfig = Field(default_factory=VerificationConfig)
    consistency: ConsistencyConfig = Field(default_factory=ConsistencyConfig)
    graph: GraphConfig = Field(default_factory=GraphConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
    multisession: MultisessionConfig = Field(default_factory=MultisessionConfig)

    @model_validator(mode="after")
    def _one_place_range(self) -> "Config":
        """``keynodes.cloud_range`` is the one range of a place: where it is set, Scan Context's ranges and the BEV
        correlation's radius follow it unless they are set themselves (the BEV radius stays at most its default)."""
        if "cloud_range" not in self.keynodes.model_fields_set:
            return self
        r = self.keynodes.cloud_range
        if "max_range" not in self.descriptor.model_fields_set:
            self.descriptor.max_range = r
        if "yaw_max_range" not in self.verification.model_fields_set:
            self.verification.yaw_max_range = r
        if "bev_radius" not in self.verification.model_fields_set:
            self.verification.bev_radius = min(r, type(self.verification).model_fields["bev_radius"].default)
        return self

    @model_validator(mode="after")
    def _submaps_do_not_overlap(self) -> "Config":
        """Two keynodes' submaps must not share scans, or registration repeats the odometry."""
        k = self.keynodes
        if k.cloud == "submap" and self.detector.exclude_recent_keynodes <= 2 * k.submap_scans:
            raise ValueError(f"detector.exclude_recent_keynodes ({self.detector.exclude_recent_keynodes}) must exceed "
                             f"2 x keynodes.submap_scans ({2 * k.submap_scans}): nearer keynodes' submaps share scans")
        return self


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the key."""


def describe_error(error: ValidationError) -> str:
    """One line naming the first bad key of a validation error."""
    first = error.errors()[0]
    key = ".".join(str(p) for p in first["loc"])
    if not key:  # a check across sections: its message names the keys
        return f"bad configuration: {first['msg'].removeprefix('Value error, ')}"
    if first["type"] == "extra_forbidden":
        return f"unknown configuration key '{key}'"
    return f"bad value for '{key}': {first['msg'].removeprefix('Value error, ')}"


def read_sections(path: Path | str | None) -> dict:
    """The mapping of sections in YAML file ``path`` ({} for None); a ConfigError names what is wrong with it."""
    if path is None:
        return {}
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file does not exist: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of sections")
    return data


def load_config(path: Path | str | None = None, **overrides) -> Config:
    """Defaults, updated by a YAML file, then by keyword overrides of whole sections."""
    data = read_sections(path)
    data.update(overrides)
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(describe_error(e)) from None


def dump_config(config: Config) -> str:
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)


def load_simulation_config(
    path: Path | str | None = None,
    tiny: bool = False,
    seed: int | None = None,
    session: int | None = None,
    variant: int | None = None,
    length: float | None = None,
    traffic: int | None = None,
    detour: int | None = None,
) -> SimulationConfig:
    """The simulator's configuration: defaults (or the tiny preset), a YAML file, then CLI overrides."""
    from pgat_slam.simulation.config import SimulationConfig

    base = SimulationConfig.tiny() if tiny else SimulationConfig()
    data = base.model_dump()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file does not exist: {path}")
        loaded = yaml.safe_load(path.read_text()) or {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {path} must hold a mapping of sections")
        for key, value in loaded.items():
            data[key] = {**data[key], **value} if isinstance(value, dict) and isinstance(data.get(key), dict) else value
    for key, value in (("seed", seed), ("session", session)):
        if value is not None:
            data[key] = value
    if variant is not None:
        data["route"]["variant"] = variant
    if length is not None:
        data["route"]["length"] = length
    if traffic is not None:
        data["route"]["traffic"] = traffic
    if detour is not None:
        data["route"]["detour"] = detour
    try:
        return SimulationConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(describe_error(e)) from None
