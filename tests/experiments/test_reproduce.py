"""python -m experiments.reproduce: the experiment grid as real commands, resumable, and its report."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import grid, grid_report as reproduce_report, reproduce

ROOT = Path(__file__).resolve().parents[2]
TINY = str(ROOT / "configs" / "tiny.toml")


@pytest.fixture(scope="module")
def tiny_scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("reproduce")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    for split, n, seed in (("train", 8, 5), ("eval", 3, 6)):
        subprocess.run([sys.executable, "-m", "sim.make_scenes", "--config", TINY, "--out", str(root / split),
                        "--num-scenes", str(n), "--seed", str(seed)], check=True, env=env, cwd=ROOT,
                       capture_output=True)
    return root


def grid_args(root: Path, out: Path) -> list[str]:
    return ["--out", str(out), "--config", TINY, "--scenes", str(root / "train" / "*"),
            "--eval-scenes", str(root / "eval" / "*"), "--num-eval-scenes", "3", "--set", "sft.steps=2",
            "--set", "sft.eval_every=2", "--set", "rl.steps=2", "--seeds", "0", "--sft-variants", "sft",
            "--rlft-variants", "w_o=0.5", "--jobs", "2"]


def test_grid_runs_real_commands_resumes_and_reports(tiny_scenes, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "rep"
    args = grid_args(tiny_scenes, out)
    assert reproduce.main(args) == 0, capsys.readouterr().out[-3000:]
    first = capsys.readouterr().out
    assert "8 steps, 0 already done, 8 to run" in first  # CV, SFT and RLFT: each run plus open and closed loop
    for step in ("sft/sft_s0", "rlft/w_o0.5_s0", "eval/open/sft_s0", "eval/closed/rlft_w_o0.5_s0"):
        assert (out / step / "DONE").exists(), step
    assert (out / "rlft" / "w_o0.5_s0" / "rollouts").exists(), "RLFT ran and archived its rollouts"
    actors_log = (out / "logs" / "rlft__w_o0.5_s0.actors.log").read_text()
    assert "joined run 'w_o0.5_s0'" in actors_log, "the actors ran as their own processes, over Zenoh"
    assert json.loads((out / "rlft" / "w_o0.5_s0" / "DONE").read_text())["actors"] == 2
    results = json.loads((out / "results.json").read_text())
    assert set(results["metrics"]["open"]) == {"constant_velocity", "sft", "rlft_w_o=0.5"}
    report = (out / "report.md").read_text()
    assert "## Imitation (open loop)" in report and "| SFT | 1 |" in report and "RLFT (w_o = 0.5" in report
    assert "RLFT ran as `python -m learner` + 2 actor processes over Zenoh." in report

    assert reproduce.main(args) == 0
    assert "8 already done, 0 to run" in capsys.readouterr().out, "finished steps are skipped"
    (out / "eval" / "open" / "sft_s0" / "DONE").unlink()
    assert reproduce.main(args) == 0
    again = capsys.readouterr().out
    assert "1 to run" in again and "start eval/open/sft_s0" in again and "start sft/" not in again


def test_plan_counts_the_whole_grid_and_resumes_interrupted_training(tmp_path, capsys):
    args = reproduce.parse_args(["--out", str(tmp_path), "--seeds", "0", "1"])
    steps = reproduce.plan(args)
    names = [s.name for s in steps]
    per_seed = 3 + 4 + 11 + 12  # SFT runs, their evals (SFT closed too), RLFT runs, their evals (default closed too)
    assert len(steps) == 2 + 2 * per_seed and len(set(names)) == len(names)
    by_name = {s.name: s for s in steps}
    assert all(n in by_name and names.index(n) < names.index(s.name) for s in steps for n in s.needs), \
        "every step comes after what it needs"
    rl = by_name["rlft/w_o0.25_s1"]
    assert "--serial" not in rl.argv and "--set=reward.w_o=0.25" in rl.argv and "--set=rl.seed=1" in rl.argv
    assert rl.companion[1:5] == ["-m", "actors", "--n", "2"] and "--set=actor.seed=1" in rl.companion, \
        "RLFT runs as learner + 2 actor processes, as the demo does"
    assert rl.needs == ("sft/sft_s1",)
    serial = {s.name: s for s in reproduce.plan(reproduce.parse_args(["--out", str(tmp_path), "--rlft-mode",
                                                                      "serial"]))}["rlft/w_o0.25_s1"]
    assert "--serial" in serial.argv and serial.companion is None
    sft = by_name["sft/blackout_s0"]
    (sft.out / "checkpoints" / "step_0000002").mkdir(parents=True)
    runner = reproduce.Runner([sft], tmp_path, jobs=1, dry_run=True)
    capsys.readouterr()
    assert runner.start(sft) is None  # dry run
    started = capsys.readouterr().out
    assert "start sft/blackout_s0:" in started and started.rstrip().endswith("--resume"), \
        "a training run with checkpoints but no DONE marker resumes"
    fresh = by_name["sft/sft_s0"]
    runner.start(fresh)
    assert "--resume" not in capsys.readouterr().out, "a run without checkpoints starts fresh"
    # A dry run of a fresh grid shows the RLFT init as @RUN, since that SFT run has no checkpoint yet.
    assert runner.start(rl) is None
    assert f"--init @{by_name['sft/sft_s1'].out}" in capsys.readouterr().out


def fake_eval(root: Path, name: str, seed, loop: str, **metrics) -> None:
    d = grid.eval_dir(root, name, seed, loop)
    d.mkdir(parents=True)
    base = {"ade_8s": 5.0, "overlap_rate": 0.2, "offroad_rate": 0.1, "route_progress": 1.0, "parse_failure_rate": 0.0}
    rec = {**base, **metrics}
    (d / "metrics.json").write_text(json.dumps({"num_scenes": 500, "open_loop": rec, "closed_loop": rec}))


def test_report_gives_mean_and_spread_and_checks_the_claim(tmp_path):
    for seed, (ov, off) in enumerate(((0.20, 0.10), (0.30, 0.14))):
        fake_eval(tmp_path, "sft", seed, "open", overlap_rate=ov, offroad_rate=off)
        fake_eval(tmp_path, "rlft_w_o=0.5", seed, "open", overlap_rate=ov - 0.05, offroad_rate=off - 0.04, ade_8s=5.2)
        fake_eval(tmp_path, "rlft_w_o=0", seed, "open", overlap_rate=ov - 0.08, offroad_rate=off + 0.02)
    report = reproduce_report.write_report(tmp_path, [0, 1]).read_text()
    assert "| SFT | 2 | 5.000 ± 0.000 | 0.250 ± 0.071 |" in report  # overlap (0.2, 0.3): mean 0.25, std 0.0707
    assert "open loop, mean over seeds: overlap rate -20.0%, off-road rate -33.3%, ADE@8s +4.0% → the claim holds" in report
    assert "seed 0: -25.0% / -40.0% / +4.0% (holds); seed 1: -16.7% / -28.6% / +4.0% (holds)" in report
    assert "RLFT, w_o = 0" in report and (tmp_path / "wo_tradeoff.png").stat().st_size > 1000
    for seed in (0, 1):  # ADE 12% worse: the claim fails
        (grid.eval_dir(tmp_path, "rlft_w_o=0.5", seed, "open") / "metrics.json").unlink()
        grid.eval_dir(tmp_path, "rlft_w_o=0.5", seed, "open").rmdir()
        fake_eval(tmp_path, "rlft_w_o=0.5", seed, "open", overlap_rate=0.1, offroad_rate=0.05, ade_8s=5.6)
    assert "does NOT hold" in reproduce_report.write_report(tmp_path, [0, 1]).read_text()


def test_readme_block_is_rewritten_from_the_reports(tmp_path):
    rep, demo, docs = tmp_path / "rep", tmp_path / "demo", tmp_path / "docs" / "results"
    fake_eval(rep, "sft", 0, "open")
    fake_eval(rep, "rlft_w_o=0", 0, "open")
    reproduce_report.write_report(rep, [0])
    demo.mkdir()
    (demo / "report.md").write_text("# demo\n\n## Planning\n\n| a |\n\n![p](planning.png)\n")
    (demo / "planning.png").write_bytes(b"png")
    readme = tmp_path / "README.md"
    readme.write_text(f"# X\n\nintro\n\n{reproduce_report.README_BEGIN}\nold numbers\n{reproduce_report.README_END}\n\n## After\n")
    reproduce_report.update_readme(readme, rep, demo, docs)
    text = readme.read_text()
    assert "old numbers" not in text and text.startswith("# X\n\nintro\n") and text.endswith("## After\n")
    assert "#### Planning" in text and "![p](docs/results/demo_planning.png)" in text
    assert "(docs/results/reproduce_wo_tradeoff.png)" in text and (docs / "reproduce_wo_tradeoff.png").exists()
    reproduce_report.update_readme(readme, rep, demo, docs)
    assert readme.read_text() == text, "regenerating gives the same README"


def test_the_default_cell_is_the_configs_alpha():
    from magnified.config import load_config

    assert float(grid.DEFAULT_ALPHA) == load_config().rl.alpha
    assert load_config().reward.w_o == 0.5 and load_config().reward.level == "token"


def test_the_claim_compares_only_the_seeds_both_rows_have():
    sft = {"seed": [0, 1], "overlap_rate": [0.10, 0.02], "offroad_rate": [0.10, 0.05], "ade_8s": [2.0, 1.0]}
    rlft = {"seed": [0], "overlap_rate": [0.09], "offroad_rate": [0.09], "ade_8s": [2.1]}
    data = {"open": {"sft": sft, f"rlft_{grid.DEFAULT_RLFT}": rlft}, "closed": {}}
    (line,) = reproduce_report.claim_lines(data)
    # against seed 0's SFT alone: -10 % / -10 % / +5 %; against the 2-seed mean it would be +50 % overlap
    assert "seed 0 only" in line and "overlap rate -10.0%" in line and "the claim holds" in line


def test_report_says_how_the_rlft_cells_ran(tmp_path):
    assert reproduce_report.rlft_mode(tmp_path) == ""
    (tmp_path / "rlft" / "w_o0_s0").mkdir(parents=True)
    (tmp_path / "rlft" / "w_o0_s0" / "DONE").write_text(json.dumps({"wall_s": 1.0}))  # before DONE recorded actors
    assert reproduce_report.rlft_mode(tmp_path) == "`python -m learner --serial`"
    (tmp_path / "rlft" / "w_o1_s0").mkdir()
    (tmp_path / "rlft" / "w_o1_s0" / "DONE").write_text(json.dumps({"wall_s": 1.0, "actors": 2}))
    assert reproduce_report.rlft_mode(tmp_path) == \
        "`python -m learner --serial` / `python -m learner` + 2 actor processes over Zenoh"


def test_the_compute_line_splits_sft_rlft_and_evaluation():
    line = reproduce_report.compute_line({"sft/sft_s0": 600.0, "rlft/w_o0.5_s0": 120.0, "rlft/w_o1_s0": 60.0, "eval/open/sft_s0": 30.0})
    assert "4 finished steps" in line and "14 min" in line
    assert "SFT 10 min" in line and "RLFT 3 min" in line and "evaluation 0 min" in line


def test_report_sets_rlft_beside_the_no_reward_control(tmp_path):
    for seed in (0, 1):
        fake_eval(tmp_path, "sft", seed, "open", overlap_rate=0.20, offroad_rate=0.10)
        fake_eval(tmp_path, "rlft_w_o=0.5", seed, "open", overlap_rate=0.15, offroad_rate=0.08)
    assert "no reward" not in reproduce_report.write_report(tmp_path, [0, 1]).read_text()  # no control run: no section
    for seed in (0, 1):
        fake_eval(tmp_path, f"rlft_{grid.NO_REWARD}", seed, "open", overlap_rate=0.16, offroad_rate=0.11)
    report = reproduce_report.write_report(tmp_path, [0, 1]).read_text()
    assert "## Control: the same RLFT with no reward (open loop)" in report
    assert "| RLFT, no reward (control) | 2 | 5.000 ± 0.000 | 0.160 ± 0.000 | 0.110 ± 0.000 |" in report
    assert "open loop, mean over seeds: overlap rate -20.0%, off-road rate +10.0%, ADE@8s +0.0% → read as RLFT's, " \
           "the claim does NOT hold" in report


def test_the_no_reward_cell_zeroes_every_reward():
    from magnified.config import load_config
    from magnified.rl.rewards import Reward

    cfg = load_config(None, list(grid.RLFT_VARIANTS[grid.NO_REWARD]))
    assert cfg.reward.scale == 0.0 and Reward(cfg.reward).weights == {} and Reward(cfg.reward).parse_failure_penalty == 0
