"""Configuration of the synthetic world, the LiDAR and the driven route."""

from __future__ import annotations

from typing import Annotated, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_serializer, model_validator


class LidarConfig(BaseModel):
    """A spinning multi-beam LiDAR (defaults: HDL-64E-like, fewer columns to keep sequences small)."""

    model_config = ConfigDict(extra="forbid")

    beams: int = Field(64, ge=1, le=512, description="Number of laser beams (rings), evenly spaced in elevation.")
    fov_min_deg: float = Field(-24.9, ge=-90.0, le=90.0, description="Elevation of the lowest beam, degrees.")
    fov_max_deg: float = Field(2.0, ge=-90.0, le=90.0, description="Elevation of the highest beam, degrees.")
    columns: int = Field(
        768, ge=8, le=8192, description="Rays per beam and revolution (768 = 0.47 deg): about 40-50k points per scan."
    )
    min_range: float = Field(1.0, ge=0.0, description="Returns closer than this (m) are discarded.")
    max_range: float = Field(100.0, gt=0.0, description="Returns farther than this (m) are discarded.")
    range_noise_sigma: float = Field(0.04, ge=0.0, description="Std of the Gaussian range noise along each ray, m.")
    dropout: float = Field(0.05, ge=0.0, lt=1.0, description="Fraction of returns randomly dropped.")
    mount_height: float = Field(1.73, gt=0.0, le=10.0, description="Sensor height above the ground, m.")
    azimuth_phase: bool = Field(
        False, description="Start every scan's columns at a random azimuth within one column, as a free-running "
        "spinning lidar does; False: every scan fires the same directions, so points on the ground and on walls "
        "along the motion repeat in the sensor frame from scan to scan.")

    @model_serializer(mode="wrap")
    def _default_unwritten(self, handler):
        """``azimuth_phase`` is left out of the dump when off, so the cache keys of existing configs stay."""
        data = handler(self)
        if isinstance(data, dict) and data.get("azimuth_phase") is False:
            data.pop("azimuth_phase")
        return data

    @model_validator(mode="after")
    def _check_ranges(self) -> LidarConfig:
        if self.fov_max_deg <= self.fov_min_deg:
            raise ValueError(f"fov_max_deg ({self.fov_max_deg}) must exceed fov_min_deg ({self.fov_min_deg})")
        if self.max_range <= self.min_range:
            raise ValueError(f"max_range ({self.max_range}) must exceed min_range ({self.min_range})")
        return self


class WorldConfig(BaseModel):
    """A procedural town: a street grid, buildings, walled compounds, open fields, trees, poles, parked cars."""

    model_config = ConfigDict(extra="forbid")

    blocks_x: int = Field(3, ge=2, le=20, description="Blocks along x (the route needs at least 2x2).")
    blocks_y: int = Field(3, ge=2, le=20, description="Blocks along y.")
    block_min: float = Field(110.0, gt=0.0, description="Smallest street spacing (centre line to centre line), m.")
    block_max: float = Field(160.0, gt=0.0, description="Largest street spacing, m.")
    margin: float = Field(80.0, ge=0.0, description="Open land around the outer streets, m.")
    lanes_per_direction: int = Field(2, ge=1, le=4, description="Driving lanes per direction.")
    lane_width: float = Field(3.5, gt=0.0, description="Lane width, m.")
    parking_width: float = Field(2.5, ge=0.0, description="Parking strip between lanes and sidewalk, m.")
    sidewalk_width: float = Field(3.0, ge=0.0, description="Sidewalk between parking strip and frontage, m.")
    open_band: bool = Field(True, description="Make one whole row or column of blocks open fields (feature-poor).")
    margin_frontage: bool = Field(
        False, description="Line the outer side of the outer streets with buildings (the town goes on beyond them)."
    )
    walled_fraction: float = Field(
        0.4, ge=0.0, le=1.0, description="Probability that a non-field block is a compound behind a long uniform wall."
    )
    building_height_min: float = Field(6.0, gt=0.0, description="Lowest building, m.")
    building_height_max: float = Field(30.0, gt=0.0, description="Tallest building, m.")
    open_tree_density: float = Field(5e-4, ge=0.0, description="Trees per m^2 in fields and the margin.")
    street_tree_probability: float = Field(0.5, ge=0.0, le=1.0, description="Chance an urban street side has trees.")
    parking_probability: float = Field(0.6, ge=0.0, le=1.0, description="Occupancy of parking slots on urban streets.")
    session_change_rate: float = Field(
        0.35, ge=0.0, le=1.0, description="Share of parking slots re-drawn in a session other than 0."
    )
    ground_grade: float = Field(0.015, ge=0.0, le=0.1, description="Largest mean slope of the ground per axis.")
    ground_amplitude: float = Field(1.5, ge=0.0, description="Amplitude of the ground undulation, m.")
    ground_wavelength: float = Field(260.0, gt=1.0, description="Main wavelength of the ground undulation, m.")
    roughness: float = Field(0.08, ge=0.0, le=1.0, description="RMS of the short-wave ground roughness, m.")
    roughness_wavelength: float = Field(2.5, gt=0.1, description="Shortest roughness wavelength (longest: 4x), m.")
    ground_resolution: float = Field(
        1.0, gt=0.1, description="Ground mesh spacing, m (at most half the shortest roughness wavelength)."
    )

    @model_validator(mode="after")
    def _check_sizes(self) -> WorldConfig:
        if self.block_max < self.block_min:
            raise ValueError(f"block_max ({self.block_max}) must be >= block_min ({self.block_min})")
        if self.building_height_max < self.building_height_min:
            raise ValueError("building_height_max must be >= building_height_min")
        if self.roughness > 0 and self.ground_resolution > self.roughness_wavelength / 2:
            raise ValueError(
                f"ground_resolution ({self.ground_resolution} m) must be at most half of roughness_wavelength "
                f"({self.roughness_wavelength} m)"
            )
        if self.block_min <= 2 * self.half_street_width + 4.0:
            raise ValueError(
                f"block_min ({self.block_min} m) leaves no room for buildings between streets "
                f"{2 * self.half_street_width:.1f} m wide"
            )
        return self

    @property
    def half_street_width(self) -> float:
        """Centre line to the building frontage line, m."""
        return self.lanes_per_direction * self.lane_width + self.parking_width + self.sidewalk_width


class RouteConfig(BaseModel):
    """A drive on the street grid that revisits streets in both directions and in the other lane."""

    model_config = ConfigDict(extra="forbid")

    variant: int = Field(0, ge=0, description="Route seed: picks where on the grid and in which orientation to drive.")
    figure: Literal["town", "block"] = Field(
        "town",
        description="What is driven: 'town' = a lap of 2x2 blocks, then its middle streets, both directions and "
        "both lanes; 'block' = laps around one block in the kerb lane (the first revisit after one perimeter).",
    )
    traffic: int = Field(
        0, ge=0, description="Draw of the slow-downs along the road (another day's traffic): 0 = the route's own; "
        "the streets, lanes and corners driven stay the same."
    )
    detour: int = Field(
        0, ge=0, description="Another route through the same part of town: 0 = the variant's own route; k >= 1 = "
        "a route drawn by k that drives some of the variant's streets (some of them the other way) and leaves them "
        "for others (the figure moved onto neighbouring blocks), as a second session on another day's errand."
    )
    length: float = Field(2000.0, gt=10.0, description="Total driven length, m.")
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="Scan rate, Hz.")
    cruise_speed: float = Field(15.0, gt=0.0, le=40.0, description="Speed on straights, m/s.")
    speed_variation: float = Field(
        0.2, ge=0.0, lt=1.0, description="Largest fractional slow-down on straights (smooth, random along the road)."
    )
    turn_radius: float = Field(10.0, gt=1.0, description="Radius of the arcs driven at corners, m.")
    lateral_accel: float = Field(
        3.0, gt=0.0, description="Largest lateral acceleration, m/s^2 (slows the car at corners)."
    )
    accel: float = Field(1.5, gt=0.0, description="Largest longitudinal acceleration and braking, m/s^2.")
    max_yaw_accel_dps2: float | None = Field(
        None,
        gt=0.0,
        description="Largest yaw acceleration, deg/s^2, as a driver steers: corners are clothoid-arc-clothoid "
        "(the curvature ramps linearly over transition_length m) and the speed is capped so that the yaw rate "
        "changes at most this fast (the car profiles' bound follows KITTI odometry's yaw accelerations: "
        "docs/results/scene_realism.md). None: circular arcs "
        "straight off the road, so the yaw rate jumps at a corner's start and end.",
    )

    @model_serializer(mode="wrap")
    def _defaults_unwritten(self, handler):
        """The route's own traffic and route (0) are left out of the dump, so a sequence's metadata and every cache
        key made from a config (demo, development suite, keynode caches) read as before the fields existed."""
        data = handler(self)
        for key in ("traffic", "detour"):
            if isinstance(data, dict) and data.get(key) == 0:
                data.pop(key)
        return data

    @property
    def transition_length(self) -> float:
        """Length of a corner's curvature ramps, m: the ramp that takes the yaw rate from 0 to that of the corner's
        arc, driven at the arc's lateral-acceleration-limited speed, at the largest yaw acceleration
        (v^2 / (r L) = a with v^2 = lateral_accel r, so L = lateral_accel / a); 0 without a yaw-acceleration limit."""
        if self.max_yaw_accel_dps2 is None:
            return 0.0
        return self.lateral_accel / np.deg2rad(self.max_yaw_accel_dps2)


class SimulationConfig(BaseModel):
    """Everything that determines a simulated sequence: same config -> identical bytes."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0, description="World seed: street grid, buildings, trees, ground, default parked cars.")
    session: int = Field(0, ge=0, description="Session: re-draws some parked cars, and the sensor noise.")
    world: WorldConfig = Field(default_factory=WorldConfig)
    lidar: LidarConfig = Field(default_factory=LidarConfig)
    route: RouteConfig = Field(default_factory=RouteConfig)

    @classmethod
    def tiny(cls, seed: int = 0, session: int = 0) -> SimulationConfig:
        """A ~360 m drive of laps around one built-up block (revisits from ~140 m on) with a sparse LiDAR, for
        tests (quick to simulate and run). No long walls, so that KISS-ICP keeps track on the sparse scans
        (docs/results/demo.md, the tiny world)."""
        return cls(
            seed=seed,
            session=session,
            world=WorldConfig(
                blocks_x=2,
                blocks_y=2,
                block_min=34.0,
                block_max=38.0,
                margin=30.0,
                lanes_per_direction=1,
                parking_width=2.0,
                sidewalk_width=2.0,
                building_height_max=15.0,
                walled_fraction=0.0,
            ),
            lidar=LidarConfig(beams=16, columns=256, max_range=60.0),
            route=RouteConfig(figure="block", length=360.0, turn_radius=7.0, accel=3.0, lateral_accel=4.0),
        )


# -- sensor and motion profiles (see pgat_slam.simulation.profiles) ---------------------------------------
class RosetteConfig(BaseModel):
    """A Livox-Avia-like forward-looking LiDAR with a non-repetitive rosette pattern (one keyframe per scan)."""

    model_config = ConfigDict(extra="forbid")

    rays: int = Field(5400, ge=100, le=200_000, description="Rays per scan (hits, less sky and dropout, are kept).")
    fov_h_deg: float = Field(70.4, gt=0.0, lt=180.0, description="Horizontal field of view, degrees (full width).")
    fov_v_deg: float = Field(66.0, gt=0.0, lt=180.0, description="Vertical field of view, degrees (full height).")
    turns_a: float = Field(29.17, gt=0.0, description="Revolutions per scan of the first prism.")
    turns_b: float = Field(21.61, gt=0.0, description="Revolutions per scan of the second, counter-rotating prism.")
    min_range: float = Field(0.5, ge=0.0, description="Returns closer than this (m) are discarded.")
    max_range: float = Field(120.0, gt=0.0, description="Returns farther than this (m) are discarded.")
    range_noise_sigma: float = Field(0.02, ge=0.0, description="Std of the Gaussian range noise along each ray, m.")
    dropout: float = Field(0.02, ge=0.0, lt=1.0, description="Fraction of returns randomly dropped.")

    @model_validator(mode="after")
    def _check(self) -> RosetteConfig:
        if self.max_range <= self.min_range:
            raise ValueError(f"max_range ({self.max_range}) must exceed min_range ({self.min_range})")
        if abs(self.turns_a - self.turns_b) < 1e-6:
            raise ValueError("turns_a and turns_b must differ (equal rates trace a line, not a rosette)")
        return self


class CampusConfig(BaseModel):
    """A campus around a closed footpath: buildings, a covered passage through one, walls, hedges, trees, posts."""

    model_config = ConfigDict(extra="forbid")

    path_width_min: float = Field(2.5, gt=0.5, description="Narrowest footpath, m.")
    path_width_max: float = Field(5.0, gt=0.5, description="Widest footpath, m.")
    aspect_max: float = Field(2.0, ge=1.0, description="Largest length/width ratio of the loop's bounding rectangle.")
    corner_jitter: float = Field(0.12, ge=0.0, lt=0.3, description="Random shift of the loop's corners, share of a side.")
    building_height_min: float = Field(5.0, gt=0.0, description="Lowest building, m.")
    building_height_max: float = Field(22.0, gt=0.0, description="Tallest building, m.")
    passage: bool = Field(True, description="Lead the path through a building once (an indoor stretch).")
    passage_length_max: float = Field(16.0, gt=2.0, description="Longest covered passage, m.")
    passage_height: float = Field(3.2, gt=2.0, description="Ceiling height in the passage, m.")
    margin: float = Field(60.0, ge=10.0, description="Ground and outer buildings around the loop, m.")
    ground_amplitude: float = Field(0.4, ge=0.0, description="Amplitude of the gentle ground undulation, m.")
    ground_grade: float = Field(0.01, ge=0.0, le=0.1, description="Largest mean slope of the ground per axis.")
    roughness: float = Field(0.03, ge=0.0, le=1.0, description="RMS of the short-wave ground roughness, m.")

    @model_validator(mode="after")
    def _check(self) -> CampusConfig:
        if self.path_width_max < self.path_width_min:
            raise ValueError("path_width_max must be >= path_width_min")
        if self.building_height_max < self.building_height_min:
            raise ValueError("building_height_max must be >= building_height_min")
        return self


class WalkConfig(BaseModel):
    """A person walking the campus loop with a hand-held sensor; keyframes every few tenths of a second."""

    model_config = ConfigDict(extra="forbid")

    length: float = Field(100.0, ge=20.0, le=2000.0, description="Walked length, m (the loop plus the overlap).")
    overlap: float = Field(8.0, ge=0.0, description="How far the walk continues past its start (the revisit), m.")
    height: float = Field(1.5, gt=0.2, le=3.0, description="Sensor height above the ground, m.")
    speed_min: float = Field(0.5, gt=0.0, description="Slowest walking speed, m/s.")
    speed_max: float = Field(1.3, gt=0.0, description="Fastest walking speed, m/s.")
    keyframe_dt_min: float = Field(0.3, gt=0.0, description="Shortest time between keyframes, s.")
    keyframe_dt_max: float = Field(0.5, gt=0.0, description="Longest time between keyframes, s.")
    look_yaw_deg: float = Field(15.0, ge=0.0, description="Amplitude of looking left and right around the heading, deg.")
    look_period_s: float = Field(3.2, gt=0.1, description="Typical period of looking around, s.")
    pitch_deg: float = Field(10.0, ge=0.0, description="Amplitude of slow pitching up and down, deg.")
    sway_deg: float = Field(1.2, ge=0.0, description="Amplitude of the gait's roll and pitch sway, deg.")
    bob: float = Field(0.02, ge=0.0, description="Amplitude of the gait's vertical bob, m.")
    step_hz: float = Field(1.8, gt=0.0, description="Step frequency, Hz.")
    corner_radius: float = Field(1.5, gt=0.1, description="Radius of the walked arcs at the loop's corners, m.")
    start_s: float = Field(3.0, ge=0.0, description="Time to get going from standing still (speed and looking ramp up), s.")

    @model_validator(mode="after")
    def _check(self) -> WalkConfig:
        if self.speed_max < self.speed_min:
            raise ValueError("speed_max must be >= speed_min")
        if self.keyframe_dt_max < self.keyframe_dt_min:
            raise ValueError("keyframe_dt_max must be >= keyframe_dt_min")
        if self.overlap >= 0.5 * self.length:
            raise ValueError(f"overlap ({self.overlap} m) must be under half the walked length ({self.length} m)")
        return self


class KeyframeConfig(BaseModel):
    """Keyframe-only output of a drive, as a LIO system stores it: a scan every few metres, some missing
    (gaps of tens of metres), and stops at which time runs on but the car barely moves."""

    model_config = ConfigDict(extra="forbid")

    spacing: float = Field(6.0, gt=0.1, description="Median distance between keyframes, m.")
    spacing_sigma: float = Field(0.3, ge=0.0, description="Std of log(spacing).")
    gap_probability: float = Field(0.2, ge=0.0, lt=1.0, description="Chance that keyframes are missing after one.")
    gap_min: float = Field(15.0, gt=0.0, description="Shortest such gap, m.")
    gap_max: float = Field(60.0, gt=0.0, description="Longest such gap, m.")
    max_rotation_deg: float = Field(
        15.0, gt=0.0, description="A keyframe is also taken once the sensor has turned this much since the last."
    )
    stop_every: float = Field(500.0, gt=0.0, description="Mean distance between stops, m.")
    stop_min_s: float = Field(10.0, ge=0.0, description="Shortest stop, s.")
    stop_max_s: float = Field(25.0, ge=0.0, description="Longest stop, s.")

    @model_validator(mode="after")
    def _check(self) -> KeyframeConfig:
        if self.gap_max < self.gap_min or self.stop_max_s < self.stop_min_s:
            raise ValueError("gap_max must be >= gap_min and stop_max_s >= stop_min_s")
        return self


class CarProfileConfig(BaseModel):
    """A drive through the town with a spinning LiDAR: every scan at the sensor rate, or keyframes only."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["car"] = "car"
    profile: str = Field(description="Profile name (pgat_slam.simulation.profiles.PROFILES).")
    sim: SimulationConfig = Field(description="World, LiDAR and route.")
    keyframes: KeyframeConfig | None = Field(None, description="Keep keyframes only (None: every scan).")

    @property
    def seed(self) -> int:
        return self.sim.seed


class WalkProfileConfig(BaseModel):
    """A hand-held rosette LiDAR carried around a campus loop."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["walk"] = "walk"
    profile: str = Field(description="Profile name (pgat_slam.simulation.profiles.PROFILES).")
    seed: int = Field(0, ge=0, description="Campus, route and motion seed.")
    session: int = Field(0, ge=0, description="Sensor-noise stream.")
    campus: CampusConfig = Field(default_factory=CampusConfig)
    walk: WalkConfig = Field(default_factory=WalkConfig)
    lidar: RosetteConfig = Field(default_factory=RosetteConfig)


ProfileConfig = Annotated[Union[CarProfileConfig, WalkProfileConfig], Field(discriminator="kind")]
