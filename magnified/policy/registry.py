"""The policy backends by name (`model.backend`), and `build_policy`, which builds the configured one."""
from __future__ import annotations

from typing import Any, Callable

import torch

from magnified.config import ConfigError
from magnified.policy.base import Policy, pick_device
from magnified.policy.builtin import BuiltinPolicy
from magnified.policy.hf import HFPolicy

def _build_builtin(cfg: Any, tokenizer: Any, checkpoint_dir: str | None) -> Policy:
    return BuiltinPolicy.from_config(cfg, tokenizer)


def _build_hf(cfg: Any, tokenizer: Any, checkpoint_dir: str | None) -> Policy:
    return HFPolicy.from_config(cfg, tokenizer, checkpoint_dir=checkpoint_dir)


class Registry(dict):
    """A plain dict that refuses to overwrite a name."""

    def register(self, name: str, builder: Callable[..., Policy]) -> None:
        if name in self:
            raise KeyError(f"policy backend {name!r} is already registered")
        self[name] = builder


BACKENDS: Registry = Registry()
BACKENDS.register("builtin", _build_builtin)
BACKENDS.register("hf", _build_hf)


def build_policy(cfg: Any, tokenizer: Any, checkpoint_dir: str | None = None,
                 device: torch.device | str | None = None) -> Policy:
    """Build the policy named by cfg.model.backend (randomly initialised; see checkpoint.py to load)."""
    name = cfg.model.backend
    if name not in BACKENDS:
        raise ConfigError(f"unknown model.backend {name!r} (known: {', '.join(sorted(BACKENDS))})")
    policy = BACKENDS[name](cfg, tokenizer, checkpoint_dir)
    return policy.to(device if device is not None else pick_device())
