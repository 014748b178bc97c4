"""Self-describing weight blobs: safetensors bytes whose metadata carry the config and tokenizer."""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from magnified.config import Config, load_config, to_toml


class WeightsError(ValueError):
    """A weights blob is not a safetensors file made by pack_weights."""


def pack_weights(policy: torch.nn.Module, tokenizer, cfg: Config, version: int) -> bytes:
    """The policy's state dict as safetensors bytes, with the config (TOML), the tokenizer (JSON)
    and the policy version in the header metadata, so an actor on another machine needs nothing else."""
    with tempfile.TemporaryDirectory() as tmp:
        tokenizer.save(tmp)
        tok_json = (Path(tmp) / "tokenizer.json").read_text()
    state = {k: v.detach().to("cpu").contiguous() for k, v in policy.state_dict().items()}
    meta = {"config_toml": to_toml(cfg), "tokenizer_json": tok_json, "policy_version": str(int(version)),
            "format": "magnified-weights-1"}
    return st_save(state, metadata=meta)


def read_metadata(blob: bytes) -> dict[str, str]:
    """The safetensors header metadata, checking the framing (8-byte little-endian length + JSON)."""
    if len(blob) < 8:
        raise WeightsError("weights blob shorter than a safetensors header")
    n = int.from_bytes(blob[:8], "little")
    if n <= 0 or 8 + n > len(blob):
        raise WeightsError(f"weights blob declares a {n}-byte header in {len(blob)} bytes: not safetensors")
    try:
        header = json.loads(blob[8:8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise WeightsError(f"weights header is not JSON: not safetensors ({e})") from None
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or meta.get("format") != "magnified-weights-1":
        raise WeightsError("weights blob lacks magnified metadata")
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
    from magnified.policy import build_policy, pick_device
    from magnified.tokenizer import load_tokenizer

    state, cfg, tok_json, version = unpack_weights(blob)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "tokenizer.json").write_text(tok_json)
        tokenizer = load_tokenizer(tmp)
    policy = build_policy(cfg, tokenizer)
    policy.load_state_dict(state)
    policy.to(device or pick_device())
    policy.eval()
    return policy, tokenizer, cfg, version
