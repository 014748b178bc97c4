"""Policies rebuilt from disk or the wire: a checkpoint directory, or a weights blob from the learner."""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from magnified.config import Config, ConfigError, load_config
from magnified.inputs.tokenizer import TokenizerError, load_tokenizer
from magnified.io.checkpoint import CheckpointError, load_state_tensors, read_state, verify_checkpoint
from magnified.io.weights import unpack_weights
from magnified.io.weights_integrity import WeightsRefused
from magnified.policy.base import Policy, pick_device
from magnified.policy.registry import build_policy


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A checkpoint's policy (on the requested device), tokenizer, config and state.json."""

    policy: Policy
    tokenizer: Any
    cfg: Config
    state: dict


@dataclass(frozen=True)
class LoadedWeights:
    """A weights blob's policy (in eval mode), tokenizer, config and policy version."""

    policy: Policy
    tokenizer: Any
    cfg: Config
    version: int


def load_checkpoint(directory: str | Path, device: torch.device | str | None = None) -> LoadedCheckpoint:
    """The policy, tokenizer, config and state of a checkpoint directory; the policy is on `device`. Every
    file is checked against the checkpoint's sha256 manifest first."""
    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"checkpoint {d} does not exist")
    verify_checkpoint(d)
    for name in ("model.safetensors", "tokenizer.json", "config.toml", "state.json"):
        if not (d / name).is_file():
            raise CheckpointError(f"checkpoint {d} is incomplete: no {name}")
    try:
        cfg = load_config(d / "config.toml")
    except (ConfigError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{d / 'config.toml'}: {e}") from None
    state = read_state(d)
    try:
        tokenizer = load_tokenizer(str(d))
    except TokenizerError as e:  # names the file
        raise CheckpointError(str(e)) from None
    try:
        policy = build_policy(cfg, tokenizer, checkpoint_dir=str(d), device="cpu")
    except (ValueError, KeyError, TypeError, RuntimeError) as e:  # e.g. a damaged config's impossible shapes
        raise CheckpointError(f"{d}: cannot build the model its config.toml describes: {e}") from None
    try:
        tensors = load_file(str(d / "model.safetensors"))
    except Exception as e:  # safetensors raises its own SafetensorError for a bad header
        raise CheckpointError(f"{d / 'model.safetensors'}: cannot read weights: {e}") from None
    load_state_tensors(policy, tensors, where=str(d / "model.safetensors"))
    return LoadedCheckpoint(policy.to(device if device is not None else pick_device()), tokenizer, cfg, state)


def policy_from_weights(blob: bytes, device: str | None = None) -> LoadedWeights:
    """The policy rebuilt from a pack_weights blob, in eval mode; WeightsRefused if it is damaged."""
    unpacked = unpack_weights(blob)
    cfg, tok_json, version = unpacked.cfg, unpacked.tokenizer_json, unpacked.version
    try:
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / "tokenizer.json").write_text(tok_json, encoding="utf-8")
            tokenizer = load_tokenizer(tmp)
        policy = build_policy(cfg, tokenizer)
        load_state_tensors(policy, unpacked.state)
    except (ValueError, KeyError, TypeError, RuntimeError, CheckpointError) as e:  # TokenizerError is a ValueError
        raise WeightsRefused(f"weights blob does not rebuild a policy ({type(e).__name__}: {e})") from None
    policy.to(device or pick_device())
    policy.eval()
    return LoadedWeights(policy, tokenizer, cfg, version)
