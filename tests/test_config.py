import pytest

from pgat_slam.config import Config, ConfigError, dump_config, load_config, load_simulation_config


def test_defaults_round_trip_through_yaml(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(Config()))
    assert load_config(path) == Config()


def test_yaml_overrides_nested_values(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("keynodes:\n  spacing_m: 2.5\nodometry:\n  data:\n    max_range: 40\n")
    cfg = load_config(path)
    assert cfg.keynodes.spacing_m == 2.5 and cfg.odometry.data.max_range == 40
    assert cfg.odometry.to_kiss().mapping.voxel_size == pytest.approx(0.4)  # kiss-icp's max_range / 100 rule


@pytest.mark.parametrize(
    "text, words",
    [
        ("keynodes:\n  spacing: 2\n", "unknown configuration key 'keynodes.spacing'"),
        ("odometry:\n  data:\n    max_rnge: 2\n", "unknown configuration key 'odometry.data.max_rnge'"),
        ("graph:\n  robust_kernel: tukeyy\n", "bad value for 'graph.robust_kernel'"),
        ("keynodes:\n  spacing_m: -1\n", "bad value for 'keynodes.spacing_m'"),
        ("[1, 2]\n", "must hold a mapping"),
        ("keynodes: [\n", "not valid YAML"),
    ],
)
def test_bad_config_files_are_rejected_by_name(tmp_path, text, words):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace("]", r"\]")):
        load_config(path)


def test_missing_config_file():
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("/nonexistent/config.yaml")


def test_simulation_config_overrides(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("lidar:\n  beams: 32\n")
    cfg = load_simulation_config(path, tiny=True, seed=4, length=120.0)
    assert (cfg.seed, cfg.lidar.beams, cfg.route.length) == (4, 32, 120.0)
    path.write_text("lidar:\n  beamz: 32\n")
    with pytest.raises(ConfigError, match="lidar.beamz"):
        load_simulation_config(path)


def test_one_range_setting_sets_every_range_of_a_place(tmp_path):
    """keynodes.cloud_range alone sets Scan Context's ranges and the BEV radius (at most its default); a range set
    itself is kept; without cloud_range every default stays."""
    from pgat_slam.config import Config, load_config

    default = Config()
    assert (default.descriptor.max_range, default.verification.yaw_max_range) == (80.0, 80.0)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("keynodes:\n  cloud_range: 30.0\n")
    c = load_config(cfg)
    assert (c.descriptor.max_range, c.verification.yaw_max_range, c.verification.bev_radius) == (30.0, 30.0, 30.0)
    cfg.write_text("keynodes:\n  cloud_range: 120.0\nverification:\n  yaw_max_range: 60.0\n")
    c = load_config(cfg)
    assert c.descriptor.max_range == 120.0 and c.verification.yaw_max_range == 60.0
    assert c.verification.bev_radius == default.verification.bev_radius  # never beyond its default
