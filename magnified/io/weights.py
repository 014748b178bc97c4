"""Self-describing weight blobs: safetensors bytes whose metadata carry the config and tokenizer."""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from magnified.config import Config, load_config, to_toml
from magnified.io.checkpoint import state_tensors
from magnified.io.weights_integrity import WeightsRefused, safetensors_header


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


@dataclass(frozen=True)
class UnpackedWeights:
    """A pack_weights blob's contents: the state dict, the config, the tokenizer's JSON and the policy version."""

    state: dict[str, torch.Tensor]
    cfg: Config
    tokenizer_json: str
    version: int


def unpack_weights(blob: bytes) -> UnpackedWeights:
    """The contents of a pack_weights blob; WeightsRefused if it is damaged."""
    meta = read_metadata(blob)
    try:
        cfg = _config_from_toml(meta["config_toml"])
        return UnpackedWeights(st_load(blob), cfg, meta["tokenizer_json"], int(meta["policy_version"]))
    except (KeyError, ValueError, SafetensorError) as e:  # ValueError: ConfigError, UnicodeError, a bad int
        raise WeightsRefused(f"weights blob is damaged ({type(e).__name__}: {e})") from None


def _config_from_toml(text: str) -> Config:
    """load_config of TOML text (load_config reads files)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.toml"
        path.write_text(text, encoding="utf-8")
        return load_config(path)
