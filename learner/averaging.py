"""An exponential moving average of trained weights: the model a stage evaluates and saves (sft.ema_decay,
rl.ema_decay), while training goes on from the raw weights."""
from __future__ import annotations

import copy

import torch


class WeightAverage:
    """An exponential moving average of the trained weights.

    SFT: with a high, slowly decaying learning rate the raw iterate is noisy; its average writes well-formed plans
    far more reliably. RLFT: the raw iterate carries each batch's gradient noise; the average is what checkpoints
    save, while the actors sample from the raw weights, or from the average with rl.sample_average (docs/notebook.md,
    "Weight averaging", for what each did).
    The decay ramps up as (1 + step) / (10 + step) so the first steps are not dominated by the initialisation.
    """

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"weight-average decay must be in (0, 1), not {decay}")
        self.decay = decay
        self.model = copy.deepcopy(model)
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for avg, new in zip(self.model.state_dict().values(), model.state_dict().values()):
            if avg.dtype.is_floating_point:
                avg.lerp_(new, 1.0 - d)
            else:
                avg.copy_(new)
