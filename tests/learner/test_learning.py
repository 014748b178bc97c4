"""RLFT learns, and its controls do not: serial RLFT on fixture scenes whose logged plan runs into a parked car.

A tiny policy is fitted (SFT, in-process) to the logs of four scenes where driving on at the logged speed
overlaps a parked car ahead, so nearly every plan it samples overlaps. Serial RLFT (`python -m learner
--serial`'s worker and endpoint, 12 updates of 16 plans) must then lower the sampled overlap cost (the mean
over sampled plans of their summed per-waypoint overlap counts) by a clear margin, with the default estimator
and with the group baseline. The group baseline's shuffled-reward control must not lower it, and its
no-reward run must leave the policy's weights exactly as they were. The default estimator's controls drift
too far at this budget to be held to more than ending above its learning run (see that test).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.rlft import RLFTWorker
from learner.serial import SerialEndpoint
from magnified.config import load_config
from magnified.inputs.example import collate, make_example
from magnified.inputs.tokenizer import build_tokenizer
from magnified.io.archive import ArchiveWriter
from magnified.io.checkpoint import save_checkpoint
from magnified.policy.base import sft_loss
from magnified.policy.loading import load_checkpoint
from magnified.policy.planner import ModelPlanner
from magnified.policy.registry import build_policy
from magnified.rl.rewards import Reward
from magnified.rl.scoring import collect_rollouts
from tests.fixtures import scene_with_overlap_at

UPDATES = 12
SFT_STEPS = 150
EVAL_SAMPLES = 16  # plans sampled per scene to measure the cost
# the RL settings of the run: tiny's model and defaults (value baseline, batch-whitened advantages) with a
# learning rate a dozen updates can show, and 4 plans per scene
RL = ["actor.samples_per_scene=4", "rl.batch_size=16", f"rl.steps={UPDATES}", "rl.lr_peak=3e-3",
      "rl.warmup_frac=0", "rl.value_lr=1e-2", "rl.alpha=0.1", "rl.ckpt_every=1000", "rl.diagnostics_every=4"]


class NullWriter:
    """A TensorBoard writer that keeps the scalars in memory."""

    def __init__(self) -> None:
        self.scalars: dict[str, list[tuple[int, float]]] = {}

    def add_scalar(self, tag, value, step) -> None:
        self.scalars.setdefault(tag, []).append((int(step), float(value)))

    def add_histogram(self, *args) -> None:
        pass


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    torch.set_num_threads(1)
    cfg = load_config("configs/tiny.toml", RL)
    tok = build_tokenizer(cfg.tokenizer)
    scenes = [scene_with_overlap_at(t=t, ego_speed=v) for t, v in ((12, 8.0), (15, 10.0), (20, 6.0), (25, 12.0))]
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu")
    b = {k: torch.from_numpy(v) for k, v in collate([make_example(s, cfg, tok) for s in scenes], tok.pad_id).items()}
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    for _ in range(SFT_STEPS):  # fit the overlapping logs
        out = policy(b["images"], b["prompt_ids"], b["prompt_mask"], b["target_ids"], constrained=False)
        loss = sft_loss(out.logits, b["target_ids"], b["target_mask"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    init = save_checkpoint(tmp_path_factory.mktemp("learning") / "sft", policy, tok, cfg, {"step": SFT_STEPS})
    return cfg, tok, scenes, init, overlap_cost(policy, tok, cfg, scenes)


def overlap_cost(policy, tok, cfg, scenes) -> float:
    """The mean summed overlap count of EVAL_SAMPLES plans per scene, sampled at rl.temperature (fixed seed)."""
    policy.eval()
    rollouts = collect_rollouts(ModelPlanner(policy, tok, cfg), Reward(cfg.reward), scenes,
                                samples_per_scene=EVAL_SAMPLES, run="eval", actor_id="eval", policy_version=0, seed=0,
                                generator=torch.Generator().manual_seed(1234))
    return float(np.mean([r.overlap_counts.sum() for r in rollouts]))


RUNS: dict[tuple[str, ...], tuple] = {}


def serial_rlft(setup, tmp_path_factory, *overrides: str):
    """UPDATES updates of serial RLFT from the fitted policy (once per setting): (worker, logged scalars,
    sampled overlap cost after)."""
    if overrides not in RUNS:
        cfg, tok, scenes, init, _ = setup
        cli = load_config("configs/tiny.toml", RL + list(overrides))
        out = tmp_path_factory.mktemp("rlft")
        torch.manual_seed(cli.rl.seed)  # as learner.rlft.main: the fresh value head's init
        worker = RLFTWorker(cli, init, out, resume=False, max_steps=None)
        torch.manual_seed(worker.cfg.rl.seed)
        writer = NullWriter()
        with SerialEndpoint(worker, scenes) as endpoint, ArchiveWriter(out, {}) as archive:
            worker.train(endpoint, archive, writer)
        assert worker.step == UPDATES
        after = overlap_cost(worker.learner.policy, tok, cfg, scenes)
        print(f"{' '.join(overrides) or 'default estimator'}: sampled overlap cost {setup[-1]:.3f} -> {after:.3f} "
              f"({after / setup[-1] - 1:+.0%})")
        RUNS[overrides] = worker, writer.scalars, after
    return RUNS[overrides]


def test_the_default_estimator_lowers_the_sampled_overlap_cost(setup, tmp_path_factory):
    before = setup[-1]
    assert before > 1.5, "the fitted policy's plans run into the parked car"
    _, scalars, after = serial_rlft(setup, tmp_path_factory)
    assert after < 0.75 * before
    assert {v for v, _ in scalars["by_version/overlap_rate"]} == set(range(UPDATES))
    assert len(scalars["diag/pg_cosine_halves"]) == UPDATES // 4 and "loss/kl_per_token" in scalars


@pytest.mark.parametrize("control", ["reward.shuffle=true", "reward.scale=0"])
def test_the_default_estimators_controls_end_above_it(setup, tmp_path_factory, control):
    """The value baseline's controls drift: by -23 % to +40 % of the cost over 3 seeds at this budget, so they
    are only held to end above the learning run (which lowered it by 32-47 % on the same seeds)."""
    _, _, learned = serial_rlft(setup, tmp_path_factory)
    _, _, after = serial_rlft(setup, tmp_path_factory, control)
    assert after > learned + 0.1 * setup[-1]


def assert_learns_and_the_control_does_not(before: float, learned: float, shuffled: float) -> None:
    """The learning run lowers the sampled overlap cost by a quarter; its shuffled-reward control ends at most a
    fifth lower and at least a fifth of the initial cost above the learning run. The control drifts, and how far
    depends on the CPU kind the weights were computed on (the counterfactual's: above -5 % on one, -13 % on
    another, where the learning run fell 49 %)."""
    assert learned < 0.75 * before
    assert shuffled > 0.8 * before and shuffled > learned + 0.2 * before


def test_the_group_baseline_learns_and_its_shuffled_control_does_not(setup, tmp_path_factory):
    _, _, learned = serial_rlft(setup, tmp_path_factory, "rl.baseline=group")
    _, _, shuffled = serial_rlft(setup, tmp_path_factory, "rl.baseline=group", "reward.shuffle=true")
    assert_learns_and_the_control_does_not(setup[-1], learned, shuffled)


def test_the_counterfactual_term_learns_and_its_shuffled_control_does_not(setup, tmp_path_factory):
    _, _, learned = serial_rlft(setup, tmp_path_factory, "rl.baseline=group", "rl.counterfactual=1")
    _, _, shuffled = serial_rlft(setup, tmp_path_factory, "rl.baseline=group", "rl.counterfactual=1",
                                 "reward.shuffle=true")
    assert_learns_and_the_control_does_not(setup[-1], learned, shuffled)


@pytest.mark.parametrize("counterfactual", ["rl.counterfactual=0", "rl.counterfactual=1"])
def test_no_reward_with_the_group_baseline_leaves_the_policy_bit_identical(setup, tmp_path_factory, counterfactual):
    init, before = setup[3], setup[4]
    worker, _, after = serial_rlft(setup, tmp_path_factory, "rl.baseline=group", "reward.scale=0", counterfactual)
    fitted = load_checkpoint(init).policy
    trained = dict(worker.learner.policy.named_parameters())
    moved = [n for n, p in fitted.named_parameters() if not n.startswith("value_head") and not torch.equal(p, trained[n])]
    assert not moved, f"a run without reward moved {moved}"
    assert after == before
