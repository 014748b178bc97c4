"""ModelPlanner: model text -> decoded plan, parse status and token alignment (a scripted policy stands
in for the model's sample, so the texts are known)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from magnified.config import load_config
from magnified.policy.planner import ModelPlanner
from magnified.rl.rewards import Reward
from magnified.rl.scoring import score_plan
from magnified.inputs.tokenizer import build_tokenizer
from magnified.inputs.codec import encode_plan
from tests.fixtures import straight_road_scene


class ScriptedPolicy:
    """Writes the same text, then EOS, for every scene (unit-test stand-in for Policy.sample)."""

    device = torch.device("cpu")

    def __init__(self, tokenizer, text: str):
        self.ids = list(tokenizer.encode(text).ids) + [tokenizer.eos_id]

    def sample(self, images, prompt_ids, prompt_mask, *, max_new_tokens, temperature, greedy, generator=None, median=False,
               samples=1):
        b, n = images.shape[0] * samples, len(self.ids)
        return SimpleNamespace(tokens=torch.tensor([self.ids] * b), logprobs=torch.full((b, n), -0.5),
                               mask=torch.ones(b, n, dtype=torch.bool))


@pytest.fixture
def setup():
    cfg = load_config()
    return cfg, build_tokenizer(cfg.tokenizer), straight_road_scene(ego_speed=10.0).in_ego_frame()


def plan_text(setup, text):
    cfg, tok, scene = setup
    return ModelPlanner(ScriptedPolicy(tok, text), tok, cfg).plan([scene])[0]


def test_a_well_formed_plan_parses_and_aligns(setup):
    cfg = setup[0]
    xy = np.stack([np.arange(1, 17) * 5.0, np.zeros(16)], axis=1)  # 10 m/s along the lane
    r = plan_text(setup, encode_plan(xy))
    assert r.parse_ok and r.num_parsed == 16 and np.allclose(r.xy, xy)
    assert r.alignment.failure_token is None and len(r.alignment.waypoint_token) == cfg.trajectory.num_waypoints


def test_an_impossible_jump_ends_the_plan_as_implausible_and_is_penalised(setup):
    cfg, tok, scene = setup
    xy = np.stack([np.arange(1, 17) * 5.0, np.zeros(16)], axis=1)
    xy[6:] += 1500.0  # waypoint 7 jumps 1.5 km in 0.5 s
    r = plan_text(setup, encode_plan(xy))
    assert not r.parse_ok and r.decoded.status == "implausible" and r.num_parsed == 6
    assert np.allclose(r.xy[6:], r.xy[5]), "the plan holds its last plausible waypoint"
    start = r.text.index("1535.00")
    lo, hi = r.offsets[r.alignment.failure_token]
    assert lo <= start < hi or lo >= start, "the penalty sits on the token where the jump starts"
    scored = score_plan(scene, r, cfg, Reward(cfg.reward))
    assert scored.terms["parse_failure"] == pytest.approx(-cfg.reward.parse_failure_penalty * 10)
    assert scored.token_rewards[r.alignment.failure_token] <= -10 * cfg.reward.parse_failure_penalty + 1e-9


def test_k_plans_per_scene_come_in_scene_order_and_share_its_inputs(setup):
    cfg, tok, scene = setup
    other = straight_road_scene(ego_speed=4.0).in_ego_frame()
    out = ModelPlanner(ScriptedPolicy(tok, "1.0, 0.0 and 2.0, 0.0"), tok, cfg).plan([scene, other], samples=3)
    assert len(out) == 6
    assert all(r.raster is out[0].raster for r in out[:3]) and all(r.raster is out[3].raster for r in out[3:])
    assert out[0].raster is not out[3].raster
