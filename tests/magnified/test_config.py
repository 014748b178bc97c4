"""Config loading, overrides and unknown-key errors."""
import pytest

from magnified.config import ConfigError, describe, load_config, to_toml
from pathlib import Path
import tomllib

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("name", ["default", "tiny", "paper", "highway"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / f"{name}.toml")
    assert cfg.trajectory.num_waypoints > 0


@pytest.mark.parametrize("name", ["tiny", "paper", "highway"])
def test_every_shipped_config_lists_every_field(name):
    tree = tomllib.loads((CONFIGS / f"{name}.toml").read_text())
    assert {f"{s}.{k}" for s, v in tree.items() for k in v} == {row[0] for row in describe()}


def test_override_and_unknown_key():
    cfg = load_config(None, ["rl.alpha=0.3", "eval.agents=idm"])
    assert cfg.rl.alpha == 0.3 and cfg.eval.agents == "idm"
    with pytest.raises(ConfigError, match="rl.alpah"):
        load_config(None, ["rl.alpah=0.3"])
    with pytest.raises(ConfigError, match="nosection"):
        load_config(None, ["nosection.x=1"])


def test_bad_type_and_cross_field_check():
    with pytest.raises(ConfigError, match="rl.steps"):
        load_config(None, ["rl.steps=abc"])
    with pytest.raises(ConfigError, match="w_o"):
        load_config(None, ["reward.w_o=2.0"])


def test_default_toml_lists_every_field_and_round_trips():
    tree = tomllib.loads((CONFIGS / "default.toml").read_text())
    keys = {f"{s}.{k}" for s, v in tree.items() for k in v}
    assert keys == {row[0] for row in describe()}
    cfg = load_config(CONFIGS / "default.toml")
    again = tomllib.loads(to_toml(cfg))
    assert again == tree
    assert all(row[2] for row in describe()), "every field has a help string"


@pytest.mark.parametrize("override, message", [
    ("rl.alpha=nan", "rl.alpha must be a finite number"),
    ("rl.alpha=inf", "rl.alpha must be a finite number"),
    ("rl.alpha=-1", "rl.alpha must be >= 0"),
    ("rl.alpha=1.5", "rl.alpha must be >= 0 and <= 1"),
    ("sft.steps=-3", "sft.steps must be >= 1"),
    ("sft.batch_size=0", "sft.batch_size must be >= 1"),
    ("actor.num_actors=0", "actor.num_actors must be >= 1"),
    ("rl.temperature=0", "rl.temperature must be > 0"),
    ("eval.agents=nobody", "eval.agents must be log | idm"),
])
def test_bad_values_are_refused_naming_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_every_numeric_field_has_a_range():
    import dataclasses
    import typing
    from magnified.config import Config
    for section in dataclasses.fields(Config):
        cls = typing.get_type_hints(Config)[section.name]
        for f in dataclasses.fields(cls):
            if typing.get_type_hints(cls)[f.name] in (int, float):
                assert any(b is not None for b in f.metadata["range"]), f"{section.name}.{f.name} has no range"
