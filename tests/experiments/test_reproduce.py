"""python -m experiments.reproduce: the experiment grid as real commands, resumable, and its report."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import grid, grid_report as reproduce_report, reproduce
from sim import compare
from tests.fixtures import EVAL_KEYS, eval_lines, write_eval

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
            "--eval-scenes", str(root / "eval" / "*"), "--num-eval-scenes", "3", "--num-closed-scenes", "2",
            "--set", "sft.steps=2",
            "--set", "sft.eval_every=2", "--set", "rl.steps=2", "--seeds", "0", "--sft-variants", "sft",
            "--rlft-variants", "w_o=0.5", "--rl-seeds", "1", "--samples", "2", "--jobs", "2"]


def test_grid_runs_real_commands_resumes_and_reports(tiny_scenes, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "rep"
    args = grid_args(tiny_scenes, out)
    assert reproduce.main(args) == 0, capsys.readouterr().out[-3000:]
    first = capsys.readouterr().out
    assert "8 steps, 0 already done, 8 to run" in first  # CV, SFT and RLFT: each run plus open and closed loop
    for step in ("sft/sft_s0", "rlft/w_o0.5_s0_r0", "eval/open/sft_s0", "eval/closed/rlft_w_o0.5_s0_r0"):
        assert (out / step / "DONE").exists(), step
    assert (out / "rlft" / "w_o0.5_s0_r0" / "rollouts").exists(), "RLFT ran and archived its rollouts"
    actors_log = (out / "logs" / "rlft__w_o0.5_s0_r0.actors.log").read_text()
    assert "joined run 'w_o0.5_s0_r0'" in actors_log, "the actors ran as their own processes, over Zenoh"
    assert json.loads((out / "rlft" / "w_o0.5_s0_r0" / "DONE").read_text())["actors"] == 2
    sampled = (out / "eval" / "open" / "rlft_w_o0.5_s0_r0" / "per_scene.jsonl").read_text().splitlines()
    assert all(json.loads(x)["samples"]["k"] == 2 for x in sampled), "the claim's cells score sampled plans"
    results = json.loads((out / "results.json").read_text())
    assert set(results["metrics"]["open"]) == {"constant_velocity", "sft", "rlft_w_o=0.5"}
    report = (out / "report.md").read_text()
    assert "## Imitation (open loop)" in report and "| SFT | 1 |" in report and "RLFT (w_o = 0.5" in report
    assert "RLFT ran as `python -m learner` + 2 actor processes over Zenoh." in report
    assert "- RLFT vs SFT (pooled over 1 runs), open loop, 3 paired scenes:" in report
    assert (out / "compare" / "rlft_w_o=0.5_vs_sft_open" / "compare.json").exists()
    assert "## Sampled cost on the training scenes, by policy version" in report
    assert any(x.startswith("- RLFT (w_o = 0.5") and ", SFT seed 0, RL seed 0, " in x and "groups of plans" in x
               for x in report.splitlines()), "the RLFT run's sampled cost by version, read from its archive"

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
    rl_runs = 11 + 4 * 3  # the ablations once, the claim's cells (w_o = 0.5, both controls, closed loop) on 3 RL seeds
    # SFT runs, their evals (SFT closed loop with log and IDM agents too), RLFT runs, their evals (the open- and
    # the closed-loop cell closed loop too, with log and IDM agents)
    per_seed = 3 + 5 + rl_runs + rl_runs + 2 * 2 * 3
    assert len(steps) == 2 + 2 * per_seed and len(set(names)) == len(names)
    by_name = {s.name: s for s in steps}
    assert all(n in by_name and names.index(n) < names.index(s.name) for s in steps for n in s.needs), \
        "every step comes after what it needs"
    rl = by_name["rlft/w_o0.25_s1_r0"]
    assert "--serial" not in rl.argv and "--set=reward.w_o=0.25" in rl.argv and "--set=rl.seed=1000" in rl.argv
    assert rl.companion[1:5] == ["-m", "actors", "--n", "2"] and "--set=actor.seed=1000" in rl.companion, \
        "RLFT runs as learner + 2 actor processes, as the demo does"
    assert not any("reward." in a for a in rl.companion), "the learner's reward config wins: actors get none"
    assert rl.needs == ("sft/sft_s1",)
    claim = [by_name[f"rlft/{v}_s1_r{r}"] for v in ("w_o0.5", "no_reward", "shuffled") for r in range(3)]
    assert len({a for s in claim for a in s.argv if a.startswith("--set=rl.seed=")}) == 3, "3 RL seeds per cell"
    assert "--set=reward.shuffle=true" in by_name["rlft/shuffled_s0_r2"].argv
    assert "--samples" in by_name["eval/open/rlft_shuffled_s0_r2"].argv and "--samples" in by_name["eval/open/sft_s0"].argv
    assert "--samples" not in by_name["eval/open/rlft_w_o0.25_s0_r0"].argv
    counterfactual = by_name["rlft/counterfactual3_s0_r0"]  # rl.* flags go to the learner and its actors alike
    assert "--set=rl.counterfactual=3" in counterfactual.argv and "--set=rl.counterfactual=3" in counterfactual.companion
    sampled = by_name["rlft/sampled_s0_r0"]  # the sampled gradient's cells undo the default's alternatives
    assert "--set=rl.pg_tokens=all" in sampled.companion and "--set=actor.median_plans=false" in sampled.companion
    assert "--set=reward.imitation=0.0" in sampled.argv and not any("reward." in a for a in sampled.companion)
    assert "--set=rl.counterfactual=0" in by_name["rlft/sequence_s0_r0"].argv
    closed = by_name["eval/closed/sft_s0"].argv
    assert closed[closed.index("--num-scenes") + 1] == "500" and "--replan-every" not in closed
    assert "--agents" not in closed and "--agents" in by_name["eval/closed_idm/rlft_closed_loop_s1_r2"].argv
    closed_rl = by_name["rlft/closed_loop_s0_r1"]
    assert "--set=actor.mode=closed_loop" in closed_rl.argv and "--set=actor.mode=closed_loop" in closed_rl.companion
    serial = {s.name: s for s in reproduce.plan(reproduce.parse_args(["--out", str(tmp_path), "--rlft-mode",
                                                                      "serial"]))}["rlft/w_o0.25_s1_r0"]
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


N = 300  # scenes of the fake evaluations


def fake_eval(root: Path, name: str, seed, loop: str, rl_seed=None, overlap=30, offroad=20, ade=5.0, shift=0) -> None:
    """An eval directory with per-scene lines: the first `overlap` / `offroad` scenes (from `shift`) fail."""
    d = grid.eval_dir(root, name, seed, loop, rl_seed)
    ov, off = np.zeros(N), np.zeros(N)
    ov[shift:shift + overlap], off[shift:shift + offroad] = 1, 1
    lines = eval_lines(ov, off, np.full(N, ade))
    write_eval(d, lines)
    loop_means = {k: float(np.mean([x["open_loop"][k] for x in lines])) for k in EVAL_KEYS}
    (d / "metrics.json").write_text(json.dumps({"num_scenes": N, "open_loop": loop_means, "closed_loop": loop_means}))


def test_report_pools_the_claim_over_runs_and_judges_it_against_the_controls(tmp_path):
    for seed in (0, 1):
        fake_eval(tmp_path, "sft", seed, "open", overlap=60, offroad=40)
        for r in (0, 1):
            fake_eval(tmp_path, "rlft_w_o=0.5", seed, "open", r, overlap=30 + r, offroad=20, ade=5.1)
            fake_eval(tmp_path, f"rlft_{grid.SHUFFLED}", seed, "open", r, overlap=58, offroad=41)
        fake_eval(tmp_path, "rlft_w_o=0", seed, "open", 0, overlap=50, offroad=45)
    report = reproduce_report.write_report(tmp_path, [0, 1], rl_seeds=2).read_text()
    assert "| SFT | 2 | 5.000 ± 0.000 | 0.200 ± 0.000 |" in report
    line = next(x for x in report.splitlines() if x.startswith("- RLFT vs SFT (pooled over 4 runs), open loop"))
    pooled = compare.compare_pooled([(grid.eval_dir(tmp_path, "sft", s, "open"),
                                      grid.eval_dir(tmp_path, "rlft_w_o=0.5", s, "open", r)) for s in (0, 1) for r in (0, 1)])
    r = pooled.rates["open_loop"]["overlap_rate"]
    assert r.fixed == 4 * 60 - (30 + 31) * 2 and r.broken == 0 and pooled.num_scenes == 4 * N
    assert f"McNemar p = {r.mcnemar_p:.2g}" in line and "→ **holds**" in line
    assert "spread over the 4 runs: overlap rate -50.0 … -48.3 %" in report
    vs_control = next(x for x in report.splitlines() if x.startswith("- RLFT vs the shuffled-reward control"))
    assert "→ **holds**" in vs_control
    sham = next(x for x in report.splitlines() if x.startswith("- the shuffled-reward control vs SFT"))
    assert "**not shown**" in sham
    assert "## Controls (open loop)" in report and "RLFT, shuffled reward (control)" in report
    assert "RLFT, w_o = 0" in report and (tmp_path / "wo_tradeoff.png").stat().st_size > 1000
    for seed in (0, 1):  # ADE 12 % worse: the claim is not shown
        for r in (0, 1):
            d = grid.eval_dir(tmp_path, "rlft_w_o=0.5", seed, "open", r)
            (d / "metrics.json").unlink()
            (d / "per_scene.jsonl").unlink()
            d.rmdir()
            fake_eval(tmp_path, "rlft_w_o=0.5", seed, "open", r, overlap=10, offroad=5, ade=5.6)
    report = reproduce_report.write_report(tmp_path, [0, 1], rl_seeds=2).read_text()
    line = next(x for x in report.splitlines() if x.startswith("- RLFT vs SFT (pooled over 4 runs), open loop"))
    assert "**not shown** (ADE@8s's interval reaches past +10 %)" in line


def test_the_closed_loop_cell_is_judged_against_sft_and_the_open_loop_cell_with_log_and_idm_agents(tmp_path):
    for loop in ("open", "closed", "closed_idm"):
        fake_eval(tmp_path, "sft", 0, loop, overlap=60, offroad=40)
        for r in (0, 1):
            fake_eval(tmp_path, "rlft_w_o=0.5", 0, loop, r, overlap=50, offroad=40)
            fake_eval(tmp_path, f"rlft_{grid.CLOSED_LOOP}", 0, loop, r, overlap=20 if loop != "open" else 50, offroad=40)
    report = reproduce_report.write_report(tmp_path, [0], rl_seeds=2).read_text().splitlines()
    idm = next(x for x in report if x.startswith("- closed-loop RLFT vs open-loop RLFT, IDM agents (pooled over 2 runs), "
                                                   "closed loop"))
    assert "overlap rate 0.167 → 0.067" in idm
    assert any(x.startswith("- closed-loop RLFT vs SFT (pooled over 2 runs), open loop") for x in report)
    assert any(x.startswith("- closed-loop RLFT vs SFT, IDM agents (pooled over 2 runs), closed loop") for x in report)


def test_the_claim_pools_only_the_runs_both_sides_have(tmp_path):
    fake_eval(tmp_path, "sft", 0, "open", overlap=60)
    fake_eval(tmp_path, "sft", 1, "open", overlap=10)
    fake_eval(tmp_path, "rlft_w_o=0.5", 0, "open", 0, overlap=30)  # seed 1 not finished
    c, runs = reproduce_report.pooled(tmp_path, "sft", "rlft_w_o=0.5", [0, 1], "open", 3)
    assert len(runs) == 1 and c.num_scenes == N and c.rates["open_loop"]["overlap_rate"].fixed == 30


def test_readme_block_is_rewritten_from_the_reports(tmp_path):
    rep, demo, docs = tmp_path / "rep", tmp_path / "demo", tmp_path / "docs" / "results"
    fake_eval(rep, "sft", 0, "open")
    fake_eval(rep, "rlft_w_o=0", 0, "open", 0, overlap=20)
    reproduce_report.write_report(rep, [0])
    demo.mkdir()
    (demo / "report.md").write_text("# demo\n\nEmbedded default.\n\n## Planning, open loop\n\n| a |\n\n"
                                    "## RLFT against SFT and against the control\n\n- RLFT vs SFT: p = 0.01\n\n"
                                    "## Imitation, open loop\n\n| b |\n\n![p](planning.png)\n")
    (demo / "planning.png").write_bytes(b"png")
    readme = tmp_path / "README.md"
    readme.write_text(f"# X\n\nintro\n\n{reproduce_report.README_BEGIN}\nold numbers\n{reproduce_report.README_END}\n\n## After\n")
    reproduce_report.update_readme(readme, rep, demo, docs)
    text = readme.read_text()
    assert "old numbers" not in text and text.startswith("# X\n\nintro\n") and text.endswith("## After\n")
    assert "#### Planning, open loop" in text and "- RLFT vs SFT: p = 0.01" in text and "| b |" not in text
    assert "[docs/results.md](docs/results.md)" in text
    full = (tmp_path / "docs" / "results.md").read_text()
    assert "| b |" in full and "![p](results/demo_planning.png)" in full and (docs / "demo_planning.png").exists()
    assert "(results/reproduce_wo_tradeoff.png)" in full and (docs / "reproduce_wo_tradeoff.png").exists()
    reproduce_report.update_readme(readme, rep, demo, docs)
    assert readme.read_text() == text, "regenerating gives the same README"
    empty = tmp_path / "empty"
    empty.mkdir()
    reproduce_report.write_report(empty, [0])  # a grid with nothing evaluated yet
    reproduce_report.update_readme(readme, empty, demo, docs)
    assert "## The experiments" not in (tmp_path / "docs" / "results.md").read_text()


def test_the_default_cell_is_the_configs_alpha():
    from magnified.config import load_config

    assert float(grid.DEFAULT_ALPHA) == load_config().rl.alpha
    assert load_config().reward.w_o == 0.5 and load_config().reward.level == "token"


@pytest.mark.parametrize("variant", sorted(grid.RLFT_VARIANTS))
def test_every_rlft_cell_is_a_valid_config(variant):
    """Each cell's overrides load on the default config (a cell that turns the weight average off must also stop
    the actors sampling it)."""
    from magnified.config import load_config

    load_config(None, list(grid.RLFT_VARIANTS[variant]))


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


def test_the_no_reward_cell_zeroes_every_reward():
    from magnified.config import load_config
    from magnified.rl.rewards import Reward

    cfg = load_config(None, list(grid.RLFT_VARIANTS[grid.NO_REWARD]))
    assert cfg.reward.scale == 0.0 and Reward(cfg.reward).weights == {} and Reward(cfg.reward).parse_failure_penalty == 0


def test_the_shuffled_cell_permutes_the_rewards():
    from magnified.config import load_config

    assert load_config(None, list(grid.RLFT_VARIANTS[grid.SHUFFLED])).reward.shuffle is True
    assert grid.SHUFFLED in grid.CLAIM_CELLS and grid.NO_REWARD in grid.CLAIM_CELLS
