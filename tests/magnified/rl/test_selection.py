"""Informative scene selection: screening by the sampled groups' returns, the pool, its mix and its expiry."""
from types import SimpleNamespace

import numpy as np
import pytest

from magnified.config import ConfigError, load_config
from magnified.rl.selection import SceneSelector, is_informative, plan_returns


def rollout(pos, total, replan=0, group=True):
    return SimpleNamespace(group_id=f"a:0:{pos}" if group else "", replan_index=replan,
                           token_rewards=np.array([0.0, total], np.float32))


def rl(mode="informative", uniform_fraction=0.0, rescreen_every=3):
    return SimpleNamespace(scene_selection=mode, uniform_fraction=uniform_fraction, rescreen_every=rescreen_every)


def test_plan_returns_read_each_scene_position_and_only_a_drives_first_plan():
    rollouts = [rollout(0, -1.0), rollout(0, 0.0), rollout(1, 0.0), rollout(1, 0.0),
                rollout(1, -5.0, replan=1, group=False), rollout(0, -2.0, replan=2)]
    assert plan_returns(rollouts, 2) == [[-1.0, 0.0], [0.0, 0.0]]
    assert is_informative([-1.0, 0.0]) and not is_informative([0.0, 0.0]) and not is_informative([-1.0])


def test_uniform_draws_what_the_rng_draws_and_ignores_screening():
    sel = SceneSelector(np.arange(10, 20), rl("uniform"), np.random.default_rng(0))
    sel.observe(np.array([12]), [rollout(0, -1.0), rollout(0, 0.0)], 0)
    assert sel.pool == {} and sel.summary() == "uniform scenes"
    assert np.array_equal(sel.draw(6, 0), np.random.default_rng(0).choice(np.arange(10, 20), size=6))


def test_the_pool_takes_informative_scenes_and_loses_them_when_their_plans_agree():
    sel = SceneSelector(np.arange(100), rl(), np.random.default_rng(0))
    assert len(set(sel.draw(50, 0).tolist())) > 10, "an empty pool draws uniformly (the screening pass)"
    picks = np.array([7, 8, 9])
    sel.observe(picks, [rollout(0, -1.0), rollout(0, 0.0), rollout(1, 0.0), rollout(1, 0.0),
                        rollout(2, -0.5), rollout(2, -2.0)], version=0)
    assert sel.pool == {7: 0, 9: 0} and sel.screened == 3 and sel.found == 2
    assert set(sel.draw(40, 1).tolist()) == {7, 9}, "uniform_fraction 0: every draw from the pool"
    sel.observe(np.array([7]), [rollout(0, 0.0), rollout(0, 0.0)], version=1)  # re-screened: now all clean
    assert sel.pool == {9: 0}
    assert set(sel.draw(40, 3).tolist()) == {9}
    assert len(set(sel.draw(40, 4).tolist())) > 5, "not re-drawn for rescreen_every versions: dropped"
    assert sel.pool == {}
    assert "informative pool 0 scenes (50% of 4 groups informative)" == sel.summary()


def test_the_uniform_fraction_mixes_pool_and_uniform_draws():
    sel = SceneSelector(np.arange(1000), rl(uniform_fraction=0.25), np.random.default_rng(1))
    sel.observe(np.array([5]), [rollout(0, -1.0), rollout(0, 0.0)], 0)
    drawn = sel.draw(4000, 0)
    assert 0.70 < float(np.mean(drawn == 5)) < 0.80


def test_config_ranges():
    cfg = load_config("configs/tiny.toml", ["rl.scene_selection=informative", "rl.uniform_fraction=0.5"])
    assert cfg.rl.scene_selection == "informative" and cfg.rl.uniform_fraction == 0.5
    for bad in ("rl.scene_selection=hard", "rl.uniform_fraction=1.5", "rl.rescreen_every=0"):
        with pytest.raises(ConfigError):
            load_config("configs/tiny.toml", [bad])
