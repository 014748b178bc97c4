"""Self-describing weight blobs: safetensors bytes whose metadata carry the config and tokenizer."""
from __future__ import annotations

import tempfile
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from magnified.checkpoint import state_tensors
from magnified.config import Config, load_config, to_toml
from magnified.weights_integrity import WeightsRefused, safetensors_header


def pack_weights(policy: torch.nn.Module, tokenizer, cfg: Config, version: int) -> bytes:
    """The policy's state dict as safetensors bytes, with the config (TOML), the tokenizer (JSON)
    and the policy version in the header metadata, so an actor on another machine needs nothing else."""
    with tempfile.TemporaryDirectory() as tmp:
        tokenizer.save(tmp)
        tok_json = (Path(tmp) / "tokenizer.json").read_text()
    state = state_tensors(policy)  # tied tensors (an HF LM head) kept once, as safetensors requires
    meta = {"config_toml": to_toml(cfg), "tokenizer_json": tok_json, "policy_version": str(int(version)),
            "format": "magnified-weights-1"}
    return st_save(state, metadata=meta)


def read_metadata(blob: bytes) -> dict[str, str]:
    """The magnified metadata of a safetensors blob (framing checked by weights_integrity)."""
    meta = safetensors_header(blob).get("__metadata__")
    if not isinstance(meta, dict) or meta.get("format") != "magnified-weights-1":
        raise WeightsRefused("weights blob lacks magnified metadata")
    return meta


def unpack_weights(blob: bytes) -> tuple[dict[str, torch.Tensor], Config, str, int]:
    """(state_dict, config, tokenizer_json, version) from a pack_weights blob."""
    meta = read_metadata(blob)
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(meta["config_toml"])
    try:
        cfg = load_config(f.name)
    finally:
        Path(f.name).unlink(missing_ok=True)
    return st_load(blob), cfg, meta["tokenizer_json"], int(meta["policy_version"])


def policy_from_weights(blob: bytes, device: str | None = None):
    """(policy, tokenizer, cfg, version) rebuilt from a pack_weights blob."""
    from magnified.checkpoint import load_state_tensors
    from magnified.policy import build_policy, pick_device
    from magnified.tokenizer import load_tokenizer

    state, cfg, tok_json, version = unpack_weights(blob)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "tokenizer.json").write_text(tok_json)
        tokenizer = load_tokenizer(tmp)
    policy = build_policy(cfg, tokenizer)
    load_state_tensors(policy, state)
    policy.to(device or pick_device())
    policy.eval()
    return policy, tokenizer, cfg, version
