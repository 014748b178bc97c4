"""RLFTLearner's options: rl.freeze, the value head's init and warm-up, and the gradient diagnostics."""
import dataclasses

import numpy as np
import pytest
import torch

from magnified.config import load_config
from magnified.inputs.tokenizer import build_tokenizer, fraction_tokens
from magnified.io.rollout import RolloutData
from magnified.policy.registry import build_policy
from magnified.rl.batch import rollouts_to_batch
from magnified.rl.update import RLFTLearner, frozen_copy, reset_value_head

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny():
    cfg = load_config("configs/tiny.toml")
    return cfg, build_tokenizer(cfg.tokenizer)


def fresh(cfg, tok, seed=0, **rl):
    torch.manual_seed(seed)
    policy = build_policy(cfg, tok, device="cpu")
    reset_value_head(policy)
    cfg = dataclasses.replace(cfg, rl=dataclasses.replace(cfg.rl, **rl))
    return RLFTLearner(policy, frozen_copy(policy), cfg, tokenizer=tok)


def batch(tok, groups=(0, 0, 1, 1, 2, 2), seed=0):
    """Two plans per scene (the same raster and prompt), different actions and rewards."""
    rng = np.random.default_rng(seed)
    scenes = {g: (rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), rng.integers(4, tok.vocab_size, 10))
              for g in set(groups)}
    rollouts = []
    for i, g in enumerate(groups):
        n = 6 + i % 3
        rewards = np.zeros(n, np.float32)
        rewards[-1] = rng.normal()
        rollouts.append(RolloutData(
            run="r", actor_id="a", policy_version=0, scene_id=f"s{g}", time_index=10, seed=0, raster=scenes[g][0],
            prompt_ids=scenes[g][1], output_ids=rng.integers(4, tok.vocab_size, n), sample_logprobs=-np.ones(n),
            token_rewards=rewards, waypoints=np.zeros((1, 2)), overlap_counts=np.zeros(1), offroad=np.zeros(1),
            parse_ok=True, group_id=f"a:0:{g}"))
    return rollouts_to_batch(rollouts, tok.pad_id)


def test_pg_tokens_integers_leaves_the_fraction_tokens_out(tiny):
    cfg, tok = tiny
    b = batch(tok)
    frac = torch.from_numpy(fraction_tokens(tok))
    b.actions[:] = torch.nonzero(frac)[0, 0]  # every action writes a fraction
    everything, integers = fresh(cfg, tok, baseline="value"), fresh(cfg, tok, baseline="value", pg_tokens="integers")
    pg = []
    for learner in (everything, integers):
        shared, ref = learner.reference_pass(b, warming=False)
        logits, values = learner.train_forward(b.images, b.prompt_ids, b.prompt_mask, b.actions, **shared)
        pg.append(learner.loss(logits, ref, values, b).pg.item())
    assert pg[0] != 0.0 and pg[1] == 0.0
    with pytest.raises(ValueError, match="needs the tokenizer"):
        RLFTLearner(integers.policy, integers.reference, integers.cfg)


def test_pg_tokens_none_leaves_only_the_counterfactual_term(tiny):
    cfg, tok = tiny
    b = batch(tok)  # no alternatives: with the sampled term off, nothing is left of the policy gradient
    pg = []
    for tokens in ("all", "none"):
        learner = fresh(cfg, tok, baseline="value", pg_tokens=tokens, counterfactual=1.0)
        shared, ref = learner.reference_pass(b, warming=False)
        logits, values = learner.train_forward(b.images, b.prompt_ids, b.prompt_mask, b.actions, **shared)
        out = learner.loss(logits, ref, values, b)
        pg.append(out.pg.item())
        assert out.kl.item() >= 0 and out.value.item() > 0  # the KL and the value head still train
    assert pg[0] != 0.0 and pg[1] == 0.0
    with pytest.raises(ValueError, match="rl.counterfactual > 0"):
        fresh(cfg, tok, pg_tokens="none")
    with pytest.raises(ValueError, match="rl.counterfactual_eta .* set rl.counterfactual > 0"):
        fresh(cfg, tok, counterfactual_eta=0.1)


def gradients_of_one_step(learner, b):
    """The step's (clipped) gradients, with the optimizer's step left out: AdamW's first step is about
    lr * sign(g), so weights cannot show that two gradients agree to rounding."""
    learner.optimizer.step = lambda: None
    stats = learner.step(b)
    return stats, {n: p.grad for n, p in learner.policy.named_parameters() if p.grad is not None}


def params(learner, value_head: bool):
    return {n: p.detach().clone() for n, p in learner.policy.named_parameters()
            if n.startswith("value_head") == value_head}


@pytest.mark.parametrize("freeze", ["vision", "encoder"])
def test_freeze_trains_only_the_rest(tiny, freeze):
    cfg, tok = tiny
    learner = fresh(cfg, tok, freeze=freeze)
    frozen = {id(p) for p in learner.policy.frozen_parameters(freeze)}
    before = {n: p.detach().clone() for n, p in learner.policy.named_parameters()}
    b = batch(tok)
    for _ in range(2):
        learner.step(b)
    for n, p in learner.policy.named_parameters():
        moved = not torch.equal(before[n], p)
        assert moved != (id(p) in frozen), n
    assert all(id(p) not in frozen for p in learner.policy_params)


def test_freeze_refuses_a_policy_whose_frozen_part_moved(tiny):
    cfg, tok = tiny
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu")
    reference = frozen_copy(policy)
    with torch.no_grad():
        policy.enc_ln.bias.add_(0.1)  # the prompt encoder moved, the vision part did not
    RLFTLearner(policy, reference, dataclasses.replace(cfg, rl=dataclasses.replace(cfg.rl, freeze="vision")))
    with pytest.raises(ValueError, match="rl.freeze = encoder"):
        RLFTLearner(policy, reference, dataclasses.replace(cfg, rl=dataclasses.replace(cfg.rl, freeze="encoder")))


def test_freeze_none_with_the_shared_pass_steps_as_before(tiny):
    """The shared pass is an optimisation: one step with it moves the weights as the plain forwards do."""
    cfg, tok = tiny
    b = batch(tok)
    shared, plain = fresh(cfg, tok), fresh(cfg, tok)

    def unshared(batch, warming):
        with torch.no_grad():
            return {}, plain.reference(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions).logits

    plain.reference_pass = unshared
    (a, ga), (c, gc) = gradients_of_one_step(shared, b), gradients_of_one_step(plain, b)
    assert a["total"] == pytest.approx(c["total"], rel=1e-5)
    assert set(ga) == set(gc)
    for n in ga:
        torch.testing.assert_close(ga[n], gc[n], rtol=1e-4, atol=1e-8, msg=n)


def test_value_head_warm_up_leaves_the_policy_alone(tiny):
    cfg, tok = tiny
    learner = fresh(cfg, tok, value_warmup_steps=2)
    policy0, head0 = params(learner, False), params(learner, True)
    b = batch(tok)
    for i in range(2):
        stats = learner.step(b)
        assert stats["value_warmup"] == 1.0 and stats["lr"] == 0.0 and stats["kl"] == 0.0
    assert all(torch.equal(policy0[n], p) for n, p in params(learner, False).items()), "the policy did not move"
    assert any(not torch.equal(head0[n], p) for n, p in params(learner, True).items()), "the value head trained"
    stats = learner.step(b)
    assert stats["value_warmup"] == 0.0 and stats["lr"] > 0
    assert any(not torch.equal(policy0[n], p) for n, p in params(learner, False).items())


def test_the_value_head_starts_near_zero(tiny):
    cfg, tok = tiny
    learner = fresh(cfg, tok)
    b = batch(tok)
    with torch.no_grad():
        out = learner.policy(b.images, b.prompt_ids, b.prompt_mask, b.actions)
    assert float(out.values.abs().max()) < 0.05  # PyTorch's default init starts at about -0.11 +- 0.24


def test_diagnostics_keep_the_update_and_report_the_cosine(tiny):
    cfg, tok = tiny
    b = batch(tok)
    with_diag, without = fresh(cfg, tok, diagnostics_every=1), fresh(cfg, tok, diagnostics_every=0)
    (a, ga), (c, gc) = gradients_of_one_step(with_diag, b), gradients_of_one_step(without, b)
    assert -1.0 <= a["diag_pg_cosine_halves"] <= 1.0 and a["diag_pg_grad_norm"] > 0
    assert "diag_pg_cosine_halves" not in c
    assert a["grad_norm"] == pytest.approx(c["grad_norm"], rel=1e-5)
    for n in gc:
        torch.testing.assert_close(ga[n], gc[n], rtol=1e-4, atol=1e-8, msg=n)
    # each half holds the same plans (halves alternate groups): both ask for the same direction
    twice = batch(tok, groups=(0, 0, 1, 1), seed=3)
    rows = torch.tensor([0, 1, 0, 1, 2, 3, 2, 3])
    same = dataclasses.replace(twice, **{k: getattr(twice, k)[rows] for k in (
        "images", "prompt_ids", "prompt_mask", "actions", "mask", "rewards", "behaviour_logprobs",
        "policy_versions", "waypoint_ends", "waypoint_ends_valid", "sampled")},
        group=torch.tensor([0, 0, 1, 1, 2, 2, 3, 3]))
    stats = fresh(cfg, tok, diagnostics_every=1).step(same)
    assert stats["diag_pg_cosine_halves"] == pytest.approx(1.0, abs=1e-4)
