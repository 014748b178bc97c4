"""Grammar-constrained decoding: every sampled plan parses, and the mask is the same in teacher forcing."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from magnified.config import load_config
from magnified.inputs.grammar import MASKED_LOGIT, PlanGrammar
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import build_tokenizer
from magnified.inputs.codec import decode_plan, encode_plan


@pytest.fixture(scope="module")
def tok():
    return build_tokenizer(load_config("configs/tiny.toml").tokenizer)


def policy(num_waypoints: int, constrained: bool):
    cfg = load_config("configs/tiny.toml")
    cfg = dataclasses.replace(cfg, trajectory=dataclasses.replace(cfg.trajectory, num_waypoints=num_waypoints),
                              model=dataclasses.replace(cfg.model, grammar_constrained=constrained))
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    return build_policy(cfg, tok, device="cpu").eval(), tok, cfg


def inputs(cfg, batch: int):
    g = torch.Generator().manual_seed(1)
    px = cfg.raster.raster_px
    images = torch.randint(0, 256, (batch, px, px, 3), dtype=torch.uint8, generator=g)
    prompt = torch.randint(300, 400, (batch, 12), generator=g)
    return images, prompt, torch.ones(batch, 12, dtype=torch.bool)


def statuses(out, tok, n: int) -> list[str]:
    return [decode_plan(tok.decode(out.tokens[r][out.mask[r]].tolist()), n).status for r in range(len(out.tokens))]


def test_an_untrained_model_writes_only_parseable_plans_when_constrained():
    pol, tok, cfg = policy(4, constrained=True)
    out = pol.sample(*inputs(cfg, 64), max_new_tokens=cfg.model.max_output_tokens, temperature=1.0,
                     generator=torch.Generator().manual_seed(2))
    assert statuses(out, tok, 4) == ["ok"] * 64
    assert bool((out.tokens == tok.eos_id).any(dim=1).all())  # each row ended with EOS


def test_the_same_untrained_model_unconstrained_writes_garbage():
    pol, tok, cfg = policy(4, constrained=False)
    out = pol.sample(*inputs(cfg, 64), max_new_tokens=cfg.model.max_output_tokens, temperature=1.0,
                     generator=torch.Generator().manual_seed(2))
    assert statuses(out, tok, 4).count("ok") < 4  # the constraint, not luck, makes the test above pass


def test_sampled_logprobs_equal_teacher_forced_under_the_grammar():
    pol, tok, cfg = policy(4, constrained=True)
    images, prompt, mask = inputs(cfg, 16)
    out = pol.sample(images, prompt, mask, max_new_tokens=cfg.model.max_output_tokens, temperature=1.0,
                     generator=torch.Generator().manual_seed(3))
    forced = pol.forward(images, prompt, mask, out.tokens).logprobs_of(out.tokens)
    torch.testing.assert_close(forced * out.mask, out.logprobs, atol=1e-5, rtol=0)


def test_teacher_forcing_masks_exactly_the_off_grammar_tokens(tok):
    g = PlanGrammar.from_tokenizer(tok, num_waypoints=2)
    ids = tok.encode(encode_plan(np.array([[3.25, -1.5], [12.0, 45.1]]))).ids + [tok.eos_id]
    target = torch.tensor([ids])
    logits = g.constrain_sequence(torch.zeros(1, len(ids), tok.vocab_size), target)  # (1, L, V)
    allowed = logits[0] > MASKED_LOGIT / 2  # (L, V)
    assert bool(allowed[torch.arange(len(ids)), target[0]].all())  # the target itself is never masked
    assert not bool(allowed[0, tok.eos_id])  # no empty plan
    assert not bool(allowed[0, tok.encode(" and ").ids[0]])
    assert allowed[-1].sum().item() == 1  # after the last waypoint: EOS only
    first_sep = tok.decode(ids).index(" and ")
    before_sep = [i for i in range(len(ids)) if tok.decode(ids[:i]) == tok.decode(ids)[:first_sep]][0]
    assert bool(allowed[before_sep, tok.encode(" and ").ids[0]]) and not bool(allowed[before_sep, tok.eos_id])


def test_a_target_outside_the_language_switches_the_constraint_off_instead_of_minus_inf(tok):
    g = PlanGrammar.from_tokenizer(tok, num_waypoints=2)
    ids = tok.encode("1234.5, 1 and 2.00, 3.00 and 4.00, 5.00").ids + [tok.eos_id]  # 4 digits, 1 decimal, 3 points
    logits = g.constrain_sequence(torch.zeros(1, len(ids), tok.vocab_size), torch.tensor([ids]))
    logp = torch.log_softmax(logits, dim=-1)[0, torch.arange(len(ids)), torch.tensor(ids)]
    assert bool(torch.isfinite(logp).all()) and logp.min().item() > -20
    assert (logits[0, -1] > MASKED_LOGIT / 2).all()  # dead: nothing masked any more


def test_a_kl_between_two_constrained_distributions_is_finite(tok):
    g = PlanGrammar.from_tokenizer(tok, num_waypoints=3)
    ids = tok.encode(encode_plan(np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]))).ids + [tok.eos_id]
    target = torch.tensor([ids])
    p = torch.log_softmax(g.constrain_sequence(torch.randn(1, len(ids), tok.vocab_size), target), -1)
    q = torch.log_softmax(g.constrain_sequence(torch.randn(1, len(ids), tok.vocab_size), target), -1)
    kl = (p.exp() * (p - q)).sum(-1)
    assert bool(torch.isfinite(kl).all()) and bool((kl >= -1e-6).all())


def test_the_plausibility_mask_forbids_a_dropped_digit_and_keeps_a_plausible_plan(tok):
    plan = "25.00, 0.00 and 50.00, 0.00 and 75.00, 0.00 and 100.00, 0.00 and 125.00, 0.00 and 149.01, 0.00 and 159.09, 0.00"
    g = PlanGrammar.from_tokenizer(tok, num_waypoints=7, max_step_m=30.0)  # 60 m/s at 2 Hz
    ids = tok.encode(plan).ids
    pieces = [tok.decode([i]) for i in ids]
    state = g.initial(1, torch.device("cpu"))
    masks = []
    for i in ids:
        masks.append(g.mask(state)[0])
        state = g.advance(state, torch.tensor([i]))
    assert int(state.s[0]) == g.automaton.waypoint_done  # every token of the plausible plan was allowed
    assert bool(masks[0][tok.encode("25").ids[0]]) and not bool(masks[0][tok.encode("45").ids[0]])  # <= 31 m from the ego
    after_15 = pieces.index("15") + 1  # after 149.01 (20 m/s): "15" must go on as 15x, never end as 15.09
    assert bool(masks[after_15][tok.encode("9").ids[0]])
    assert not bool(masks[after_15][tok.encode(".09").ids[0]])
    assert not bool(masks[pieces.index("15")][tok.encode("-1").ids[0]])  # nor jump back behind the ego
    after_12 = pieces.index("12") + 1  # after 100.00: "12" + "5", and 12.xx is 88 m back: masked
    assert pieces[after_12] == "5" and not bool(masks[after_12][tok.encode(".00").ids[0]])


def test_without_a_step_limit_the_grammar_allows_any_jump(tok):
    g = PlanGrammar.from_tokenizer(tok, num_waypoints=3, max_step_m=0.0)
    ids = tok.encode("9.50, 0.00 and 149.01, 0.00 and 15.09, 0.00").ids
    logits = g.constrain_sequence(torch.zeros(1, len(ids), tok.vocab_size), torch.tensor([ids]))
    assert bool((logits[0, torch.arange(len(ids)), torch.tensor(ids)] == 0).all())


def test_integer_values_read_each_token_as_the_number_it_leads_to(tok):
    g = PlanGrammar.from_tokenizer(tok, num_waypoints=3, max_step_m=30.0)
    state = g.initial(1, torch.device("cpu"))
    values = g.integer_values(state)[0]
    one = lambda text: float(values[tok.encode(text).ids[0]])  # noqa: E731
    assert one("14") == pytest.approx(14.5)  # 14.xx; 140-149 is out of reach of the ego
    assert one("1") == pytest.approx(1.5)  # read as 1.xx, the fewest digits (1x would be 2)
    assert one("-3") == pytest.approx(-3.5)
    assert bool(torch.isnan(values[tok.encode(" and ").ids[0]]))  # writes no number
    state = g.advance(state, torch.tensor(tok.encode("14").ids))
    values = g.integer_values(state)[0]
    assert float(values[tok.encode(".25").ids[0]]) == pytest.approx(14.25)
    assert float(values[tok.encode(".2").ids[0]]) == pytest.approx(14.245)
    g = PlanGrammar.from_tokenizer(tok, num_waypoints=7, max_step_m=30.0)
    state = g.initial(1, torch.device("cpu"))
    for i in tok.encode("25.00, 0.00 and 50.00, 0.00 and 75.00, 0.00 and 100.00, 0.00 and 125.00, 0.00 and ").ids:
        state = g.advance(state, torch.tensor([i]))
    values = g.integer_values(state)[0]  # the next x is within 31 m of 125
    assert float(values[tok.encode("14").ids[0]]) == pytest.approx(145.0)  # 140-149: 144.5, plus 0.5
    assert float(values[tok.encode("9").ids[0]]) == pytest.approx(97.0)  # 94-99


def test_median_token_takes_the_weighted_median_not_the_mode():
    from magnified.policy.base import median_token

    nan = float("nan")
    values = torch.tensor([[nan, 10.0, 11.0, 12.0, 13.0, 14.0]] * 3)
    probs = torch.tensor([
        [0.0, 0.40, 0.05, 0.15, 0.20, 0.20],  # mode 10, median 12
        [0.0, 0.10, 0.40, 0.40, 0.05, 0.05],  # the median value 11 (cumulative 0.5 reached at 11)
        [0.6, 0.10, 0.10, 0.10, 0.05, 0.05],  # most mass writes no number: the argmax
    ])
    token = median_token(torch.log(probs), values)
    assert token.tolist() == [3, 2, 0]


def test_median_decoding_writes_parseable_plans_and_differs_from_greedy(tok):
    pol, tok, cfg = policy(4, constrained=True)
    images, prompt, mask = inputs(cfg, 32)
    kw = dict(max_new_tokens=cfg.model.max_output_tokens, greedy=True)
    med = pol.sample(images, prompt, mask, median=True, **kw)
    arg = pol.sample(images, prompt, mask, **kw)
    assert statuses(med, tok, 4) == ["ok"] * 32
    assert not torch.equal(med.tokens, arg.tokens)
