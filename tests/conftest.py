"""Shared pytest fixtures."""
import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """(root, checkpoint): 12 train and 4 eval tiny scenes under root/train and root/eval, and a 2-step SFT run in
    root/sft, made once for the whole suite. Tests read them and write elsewhere (their own tmp_path)."""
    from tests.processes import make_tiny_run

    return make_tiny_run(tmp_path_factory.mktemp("tiny_run"))
