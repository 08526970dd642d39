"""Config loading: built-ins, overrides, and errors that name the key, value and allowed values."""

import pytest
from pydantic import ValidationError

from ctgym.config import Config, builtin_config_names, config_hash, load_config
from ctgym.errors import ConfigError


def test_builtin_configs_load_and_fast_is_small():
    assert {"fast", "paper"} <= set(builtin_config_names())
    fast = load_config("fast")
    assert fast.recon.final_shape <= 48 and fast.recon.loop_shape <= 48
    assert max(fast.scanner.setup().det_shape) <= 64
    paper = load_config("paper")
    assert paper.scanner.setup().det_shape == (720, 720)
    assert paper.scanner.setup().binned_pixel_mm == pytest.approx(0.6)
    assert paper.recon.loop_shape == 288 and paper.recon.final_shape == 720
    assert (paper.sphere.scout_nside, paper.sphere.loop_nside) == (3, 19)
    assert (paper.sphere.r_deg, paper.sphere.s) == (5.0, 20.0)


def test_overrides_dotted_and_nested_agree():
    a = load_config("fast", {"sphere.s": 10, "recon.iterations": 7})
    b = load_config("fast", {"sphere": {"s": 10}, "recon": {"iterations": 7}})
    assert a == b and a.sphere.s == 10 and a.recon.iterations == 7
    assert load_config("fast").sphere.s == 20  # the built-in is untouched


def test_config_objects_are_frozen():
    cfg = load_config("fast")
    with pytest.raises(ValidationError, match="frozen"):
        cfg.sphere.s = 3  # type: ignore[misc]


def test_unknown_key_lists_allowed_keys():
    with pytest.raises(ConfigError, match=r"unknown key 'sphere.foo'.*allowed: .*r_deg"):
        load_config("fast", {"sphere.foo": 1})


def test_wrong_type_and_range_name_key_and_value():
    with pytest.raises(ConfigError, match=r"sphere\.s = 'x'"):
        load_config("fast", {"sphere.s": "x"})
    with pytest.raises(ConfigError, match=r"recon\.loop_shape = 2.*greater than or equal to 8"):
        load_config("fast", {"recon.loop_shape": 2})
    with pytest.raises(ConfigError, match=r"sod_mm .* must be smaller than sdd_mm"):
        load_config("fast", {"scanner.sod_mm": 2000.0})


def test_yaml_file_and_missing_file(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("name: mine\nsphere:\n  s: 5\n")
    cfg = load_config(str(path))
    assert cfg.name == "mine" and cfg.sphere.s == 5
    bad = tmp_path / "bad.yaml"
    bad.write_text("sphere: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(str(bad))
    with pytest.raises(ConfigError, match=r"neither a built-in \(fast, paper"):
        load_config(str(tmp_path / "nope.yaml"))


def test_config_hash_changes_with_content():
    fast = load_config("fast")
    assert config_hash(fast.robot) == config_hash(load_config("fast").robot)
    assert config_hash(fast.robot) != config_hash(load_config("fast", {"robot.n_rolls": 3}).robot)
    assert isinstance(Config(), Config)
