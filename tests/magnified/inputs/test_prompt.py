"""The prompt: golden text for a fixture scene in both styles, the paper's format, content rules."""
import dataclasses
import re

import numpy as np
import pytest

from magnified.config import PromptConfig, load_config
from magnified.inputs.prompt import (COMMANDS, PROMPT_STYLES, PromptStyle, build_prompt, high_level_command,
                              prompt_content, register_prompt_style)
from magnified.inputs.tokenizer import BuiltinTokenizer
from tests.fixtures import DT, AgentSpec, straight_road_scene

TIMES = (np.arange(91) - 10) * DT  # [s], 0 at t0
SMALL = PromptConfig(style="paper", num_route_points=4, route_interval=10, num_past_points=3, past_stride=5,
                     num_agents=2)


def fixture_scene(yaw: float = 0.3, origin: tuple[float, float] = (10.0, 20.0)):
    """Ego accelerating at 1.36 m/s^2 from 8.3 m/s at t0 with a slight drift left; four agents, one
    invalid at t0, one farther than the two nearest. World frame rotated by `yaw`, shifted to `origin`."""
    ego = np.stack([8.3 * TIMES + 0.5 * 1.36 * TIMES**2, 0.02 * TIMES], axis=1)  # (T, 2) road frame [m]
    agents = (AgentSpec(x=20.0, y=0.0, speed=6.0), AgentSpec(x=-12.0, y=3.7, speed=9.0),
              AgentSpec(x=5.0, y=3.7, valid_to=5), AgentSpec(x=40.0, y=-3.0))
    return straight_road_scene(ego_xy=ego, agents=agents, yaw=yaw, origin=origin)


GOLDEN_PAPER = (
    "Answer in en: Assume I am at the coordinate 0,0.The high-level behavior attention is: go follow route:"
    "9.00, -0.02 and 19.00, -0.05 and 31.00, -0.07 and 44.00, -0.11. "
    "The past trajectory under vehicle coordinate is: -7.62, 0.00 and -3.98, 0.00 and 0.00, 0.00. "
    "The past ego velocity under vehicle coordinate is: 7.01, 0.00 and 7.62, 0.00 and 8.30, 0.00. "
    "The past ego acceleration under vehicle coordinate is: 1.36, 0.00 and 1.36, 0.00. "
    "Other agent current locations under vehicle coordinate is: -11.99, 3.73 and 20.00, -0.05. "
    "What is my future trajectory in next 8 seconds under vehicle coordinate?")
GOLDEN_COMPACT = (
    "Answer in en: Assume I am at the coordinate 0,0.The high-level behavior attention is: go follow route:"
    "9.0, 0.0 and 19.0, 0.0 and 31.0, -0.1 and 44.0, -0.1. "
    "The past trajectory under vehicle coordinate is: -7.6, 0.0 and -4.0, 0.0 and 0.0, 0.0. "
    "The past ego velocity under vehicle coordinate is: 8.3, 0.0. "
    "The past ego acceleration under vehicle coordinate is: 1.4, 0.0. "
    "Other agent current locations under vehicle coordinate is: -12.0, 3.7 and 20.0, 0.0. "
    "What is my future trajectory in next 8 seconds under vehicle coordinate?")

NUM2 = r"-?\d+\.\d{2}"
LIST2 = rf"(?:{NUM2}, {NUM2}(?: and {NUM2}, {NUM2})*|none)"
PAPER_FORMAT = re.compile(
    r"Answer in en: Assume I am at the coordinate 0,0\.The high-level behavior attention is: "
    rf"(?:go follow route:{LIST2}|go straight|turn left|turn right)\. "
    rf"The past trajectory under vehicle coordinate is: {LIST2}\. "
    rf"The past ego velocity under vehicle coordinate is: {LIST2}\. "
    rf"The past ego acceleration under vehicle coordinate is: {LIST2}\. "
    rf"Other agent current locations under vehicle coordinate is: {LIST2}\. "
    r"What is my future trajectory in next 8 seconds under vehicle coordinate\?")


def test_golden_prompt_both_styles():
    scene = fixture_scene()
    assert build_prompt(scene, SMALL) == GOLDEN_PAPER
    assert build_prompt(scene, dataclasses.replace(SMALL, style="compact")) == GOLDEN_COMPACT


def test_paper_format_regex_and_no_negative_zero():
    scene = fixture_scene()
    paper = load_config("configs/paper.toml").prompt
    for cfg in (SMALL, paper, dataclasses.replace(paper, use_route=False)):
        text = build_prompt(scene, cfg)
        assert PAPER_FORMAT.fullmatch(text), text
        assert "-0.00" not in text
    assert not PAPER_FORMAT.fullmatch(GOLDEN_PAPER.replace("0,0.The", "0,0. The"))  # the regex can fail


def test_prompt_is_frame_invariant():
    assert build_prompt(fixture_scene(yaw=0.0, origin=(0.0, 0.0)), SMALL) == GOLDEN_PAPER
    assert build_prompt(fixture_scene(yaw=-2.5, origin=(-300.0, 7.0)), SMALL) == GOLDEN_PAPER
    assert build_prompt(fixture_scene().in_ego_frame(), SMALL) == GOLDEN_PAPER


def test_content_counts_and_agent_order():
    scene = fixture_scene()
    content = prompt_content(scene, dataclasses.replace(SMALL, num_agents=5, num_past_points=12, past_stride=1))
    assert len(content.agents_xy) == 3  # one of the four agents is invalid at t0
    dist = np.hypot(*content.agents_xy.T)
    assert np.all(np.diff(dist) > 0)
    # 12 past points at stride 1 reach back before the log starts (index -1): that one is invalid.
    assert content.past_valid.tolist() == [False] + [True] * 11
    assert content.past_acceleration_valid.tolist() == [False, False] + [True] * 10
    np.testing.assert_allclose(content.past_xy[-1], 0.0, atol=1e-9)  # the current position is the origin
    # From [3] on: the fixture's first velocity (index 0) is a one-sided difference.
    np.testing.assert_allclose(content.past_acceleration[3:, 0], 1.36, atol=1e-3)


def test_no_agents_and_no_route_write_none():
    scene = straight_road_scene()
    scene = dataclasses.replace(scene, route=dataclasses.replace(scene.route, valid=np.zeros_like(scene.route.valid)))
    text = build_prompt(scene, SMALL)
    assert "go follow route:none." in text and "is: none. What" in text


def _turning_scene(sign: float):
    """Straight for 1 s of history, then a 40 m-radius arc (92 degrees in 8 s) to the left (sign 1) or right (-1)."""
    s = np.maximum(TIMES, 0.0) * 8.0  # arc length after t0 [m]
    ego = np.stack([np.where(TIMES < 0, 8.0 * TIMES, 40.0 * np.sin(s / 40.0)),
                    np.where(TIMES < 0, 0.0, sign * 40.0 * (1 - np.cos(s / 40.0)))], axis=1)
    return straight_road_scene(ego_xy=ego)


def test_high_level_command_replaces_route():
    assert high_level_command(fixture_scene()) == "go straight"
    assert high_level_command(_turning_scene(1.0)) == "turn left"
    assert high_level_command(_turning_scene(-1.0)) == "turn right"
    text = build_prompt(_turning_scene(1.0), dataclasses.replace(SMALL, use_route=False))
    assert "attention is: turn left. The past" in text and "route" not in text
    assert set(COMMANDS) == {"go straight", "turn left", "turn right"}


def test_style_registry_rejects_unknown_and_duplicates():
    with pytest.raises(ValueError, match="unknown prompt style 'fancy'"):
        build_prompt(fixture_scene(), dataclasses.replace(SMALL, style="fancy"))
    with pytest.raises(ValueError, match="already registered"):
        register_prompt_style("paper", PromptStyle(decimals=3))
    assert set(PROMPT_STYLES) >= {"paper", "compact"}


def test_default_compact_prompt_stays_under_300_tokens():
    """The CPU default with every agent slot filled: measured with the built-in tokenizer."""
    agents = tuple(AgentSpec(x=10.0 * i - 25.0, y=3.7 * (i % 2), speed=9.0) for i in range(8))
    scene = straight_road_scene(agents=agents)
    tok = BuiltinTokenizer()
    default = load_config("configs/default.toml").prompt
    n_default = len(tok.encode(build_prompt(scene, default)).ids)
    n_paper = len(tok.encode(build_prompt(scene, dataclasses.replace(default, style="paper"))).ids)
    assert n_default <= 300
    assert n_paper > n_default + 30  # compact states velocity and acceleration once, not 5 times
