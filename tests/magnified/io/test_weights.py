"""Self-describing weight blobs: round trip, and refusal of anything that is not one."""
import pickle

import pytest
import torch

from magnified.config import load_config
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import build_tokenizer
from magnified.io.weights import WeightsRefused, pack_weights, read_metadata
from magnified.policy.loading import policy_from_weights


def test_pack_then_rebuild_gives_identical_outputs():
    cfg = load_config("configs/tiny.toml")
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu").eval()
    blob = pack_weights(policy, tok, cfg, version=7)
    loaded = policy_from_weights(blob, device="cpu")
    again, tok2, cfg2, version = loaded.policy, loaded.tokenizer, loaded.cfg, loaded.version
    assert version == 7 and cfg2 == cfg and tok2.vocab_size == tok.vocab_size
    images = torch.randint(0, 255, (2, 64, 64, 3), dtype=torch.uint8)
    prompt = torch.randint(0, tok.vocab_size, (2, 9))
    mask = torch.ones(2, 9, dtype=torch.bool)
    target = torch.randint(0, tok.vocab_size, (2, 5))
    with torch.no_grad():
        a = policy(images, prompt, mask, target)
        b = again(images, prompt, mask, target)
    assert torch.equal(a.logits, b.logits) and torch.equal(a.values, b.values)


def test_pickle_and_garbage_are_refused():
    with pytest.raises(WeightsRefused):
        read_metadata(pickle.dumps({"weights": [1, 2, 3]}))
    with pytest.raises(WeightsRefused):
        read_metadata(b"\x00" * 64)
