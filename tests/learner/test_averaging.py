"""learner.averaging.WeightAverage: the moving average SFT and RLFT save."""
from __future__ import annotations

import pytest
import torch

from learner.averaging import WeightAverage


def test_the_average_follows_the_ramped_decay():
    model = torch.nn.Linear(2, 1)
    with torch.no_grad():
        model.weight.fill_(0.0)
    average = WeightAverage(model, 0.5)
    for step, value in ((1, 1.0), (20, 3.0)):
        with torch.no_grad():
            model.weight.fill_(value)
        average.update(model, step)
    first = 1.0 * (1 - 2 / 11)  # step 1: decay (1 + 1) / (10 + 1), under 0.5
    assert torch.allclose(average.model.weight, torch.full_like(model.weight, first * 0.5 + 3.0 * 0.5))
    assert not average.model.weight.requires_grad


def test_a_decay_outside_the_unit_interval_is_refused():
    with pytest.raises(ValueError, match="decay"):
        WeightAverage(torch.nn.Linear(1, 1), 1.0)
