"""Config loading, overrides and unknown-key errors."""
import pytest

from magnified.config import ConfigError, describe, load_config, to_toml, apply_overrides
from pathlib import Path
import tomllib

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("name", ["default", "tiny", "paper", "highway"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / f"{name}.toml")
    assert cfg.trajectory.num_waypoints > 0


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
