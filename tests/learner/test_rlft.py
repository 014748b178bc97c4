"""learner/rlft.py's process set-up: the learner's CPU threads."""
from __future__ import annotations

import os

import torch

from learner.rlft import learner_threads


def test_the_distributed_learner_takes_rl_threads_and_the_serial_one_every_core(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        torch.set_num_threads(2)
        assert learner_threads(1, serial=False) == 1 == torch.get_num_threads()
        assert learner_threads(0, serial=False) == torch.get_num_threads() == (os.cpu_count() or 1)
        torch.set_num_threads(1)
        assert learner_threads(1, serial=True) == (os.cpu_count() or 1)
    finally:
        torch.set_num_threads(before)
