"""Data-parallel learner: 2 gloo ranks under a real torchrun train to the weights 1 rank gets on the whole batch."""
from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch
from safetensors.torch import load_file

import learner.__main__ as learner_main
from learner.distributed import SINGLE, DataParallel, check_world_size
from learner.sft import BatchPositions
from magnified.config import ConfigError, load_config
from magnified.io.checkpoint import latest_checkpoint
from tests.processes import ROOT, TINY, env

ATOL = 1e-5  # fp32: the ranks sum their gradients in another order than one process does


def learner_cmd(ranks: int, *args: str) -> list[str]:
    """`python -m learner ARGS` on 1 rank, or `torchrun --standalone --nproc-per-node N -m learner ARGS`."""
    if ranks == 1:
        return [sys.executable, "-m", "learner", "--config", TINY, *args]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(ranks),
            "-m", "learner", "--config", TINY, *args]


def run_both(*commands: list[str]) -> None:
    """Run the commands side by side; each must succeed."""
    def one(cmd):
        return subprocess.run(cmd, check=False, env=env(), cwd=ROOT, capture_output=True, text=True, timeout=240)

    with ThreadPoolExecutor(len(commands)) as pool:
        for cmd, done in zip(commands, pool.map(one, commands)):
            assert done.returncode == 0, f"{' '.join(cmd)}\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"


def assert_same_files(one_rank, two_ranks, names: tuple[str, ...]) -> None:
    for name in names:
        a, b = load_file(str(one_rank / f"{name}.safetensors")), load_file(str(two_ranks / f"{name}.safetensors"))
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(b[key].float(), a[key].float(), atol=ATOL, rtol=0, msg=f"{name} {key}")


@pytest.fixture(scope="module")
def sft_runs(tmp_path_factory):
    """8 tiny scenes; one SFT step of batch 4 on 1 rank and on 2 ranks (2 scenes each)."""
    root = tmp_path_factory.mktemp("dp")
    subprocess.run([sys.executable, "-m", "sim.make_scenes", "--config", TINY, "--out", str(root / "train"),
                    "--num-scenes", "8", "--seed", "1"], check=True, env=env(), cwd=ROOT, capture_output=True)
    sft = ["--stage", "sft", "--scenes", str(root / "train" / "*"), "--eval-scenes", "", "--set", "sft.steps=1"]
    run_both(learner_cmd(1, *sft, "--out", str(root / "sft1")), learner_cmd(2, *sft, "--out", str(root / "sft2")))
    return root


def test_one_sft_step_on_two_ranks_matches_one_rank(sft_runs):
    one, two = latest_checkpoint(sft_runs / "sft1"), latest_checkpoint(sft_runs / "sft2")
    assert one.name == two.name == "step_0000001"
    assert_same_files(one, two, ("model", "train_weights", "optimizer"))
    assert len(list((sft_runs / "sft2" / "tb").glob("events.out.tfevents.*"))) == 1, "rank 0 alone writes TensorBoard"


def test_one_rlft_update_on_two_ranks_matches_one_rank(sft_runs, tmp_path):
    """Serial RLFT samples the same batch of 4 on rank 0 either way, and 2 ranks train on 2 rows each. The 4 are
    one scene's plans: the group baseline and the whitening of the advantages span both ranks' rows."""
    init = latest_checkpoint(sft_runs / "sft1")
    rl = ["--stage", "rlft", "--serial", "--scenes", str(sft_runs / "train" / "*"), "--init", str(init),
          "--max-steps", "1", "--set", "rl.baseline=group", "--set", "actor.samples_per_scene=4"]
    run_both(learner_cmd(1, *rl, "--out", str(tmp_path / "rl1")), learner_cmd(2, *rl, "--out", str(tmp_path / "rl2")))
    one, two = latest_checkpoint(tmp_path / "rl1"), latest_checkpoint(tmp_path / "rl2")
    assert one.name == two.name == "step_0000001"
    assert_same_files(one, two, ("model", "optimizer"))
    assert len(list((tmp_path / "rl2" / "rollouts").glob("*.mcap"))) == 1, "rank 0 alone archives"


def test_each_rank_takes_its_share_of_every_sft_batch():
    whole = list(BatchPositions(start=8, batch_size=4, num_batches=2))
    shares = [list(BatchPositions(8, 4, 2, rank=r, world=2)) for r in range(2)]
    assert whole == [[8, 9, 10, 11], [12, 13, 14, 15]]
    assert [shares[0][b] + shares[1][b] for b in range(2)] == whole


def test_one_rank_is_a_plain_process(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    dp = DataParallel.start()
    assert dp == SINGLE and dp.is_main
    x = torch.arange(6.0).reshape(3, 2)
    assert dp.whole(x) is x and dp.mine(x) is x and dp.token_share(x > 0) == 1.0
    assert dp.scatter_batch(None) is None and dp.mean_scalars({"a": 1.0}) == {"a": 1.0}


def test_a_batch_that_does_not_split_over_the_ranks_is_an_error(monkeypatch, capsys):
    cfg = load_config(TINY)  # sft.batch_size = rl.batch_size = 4
    monkeypatch.setenv("WORLD_SIZE", "3")
    with pytest.raises(ConfigError, match="rl.batch_size = 4 does not split evenly over 3 ranks"):
        check_world_size(cfg, "rlft")
    assert learner_main.main(["--stage", "sft", "--config", TINY]) == 2
    assert capsys.readouterr().err.startswith("error: sft.batch_size = 4 does not split evenly over 3 ranks")
    monkeypatch.setenv("WORLD_SIZE", "2")
    check_world_size(cfg, "sft")
