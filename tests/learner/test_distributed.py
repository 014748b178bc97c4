"""Data-parallel learner: 2 gloo ranks under a real torchrun train to the weights 1 rank gets on the whole batch,
and a job whose rank dies is restarted by torchrun and resumes."""
from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import psutil
import pytest
import torch
from safetensors.torch import load_file

import learner.__main__ as learner_main
from learner.distributed import SINGLE, DataParallel, check_world_size
from learner.sft import BatchPositions
from magnified.config import ConfigError, load_config
from magnified.io.checkpoint import latest_checkpoint, read_state
from magnified.errors import run_command
from tests.processes import ROOT, TINY, Drained, env, finish, stop, wait_for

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
    assert run_command(learner_main.main, ["--stage", "sft", "--config", TINY]) == 2
    assert capsys.readouterr().err.startswith("error: sft.batch_size = 4 does not split evenly over 3 ranks")
    monkeypatch.setenv("WORLD_SIZE", "2")
    check_world_size(cfg, "sft")


def test_a_dead_rank_takes_the_job_down_and_a_restart_resumes(sft_runs, tmp_path):
    """kill -9 rank 1 mid-run: rank 0 fails in its next collective, torchrun (--max-restarts 1) starts both
    ranks again, and they resume from the newest checkpoint to the end."""
    out = tmp_path / "rl"
    cmd = learner_cmd(2, "--stage", "rlft", "--serial", "--scenes", str(sft_runs / "train" / "*"), "--init",
                      str(latest_checkpoint(sft_runs / "sft1")), "--out", str(out), "--max-steps", "12",
                      "--set", "rl.steps=12")
    cmd.insert(cmd.index("--standalone"), "--max-restarts=1")
    job = Drained(cmd)
    try:
        wait_for(lambda: latest_checkpoint(out) is not None, 120, "the first checkpoint")
        ranks = [p for p in psutil.Process(job.pid).children(recursive=True) if "learner" in p.cmdline()]
        [rank1] = [p for p in ranks if p.environ().get("LOCAL_RANK") == "1"]
        rank1.kill()
        log = finish(job, 180)
    finally:
        stop(job)
    assert job.returncode == 0, log[-4000:]
    assert "resuming from" in log, log[-4000:]
    assert read_state(latest_checkpoint(out))["step"] == 12
