"""`python -m sim.compare`: pairing, McNemar counts and p, bootstrap coverage, outputs, the verdict."""
import json
import math

import numpy as np
import pytest
from scipy import stats

from sim import compare
from sim.eval import paired
from tests.fixtures import eval_lines as lines_from, metric_record, scene_line, write_eval

def discordant(n, fixed, broken, both=0):
    """base / other (n,) 0/1 arrays with the given discordant counts; `both` scenes fail on both sides."""
    base, other = np.zeros(n), np.zeros(n)
    base[:fixed] = 1
    other[fixed:fixed + broken] = 1
    base[fixed + broken:fixed + broken + both] = other[fixed + broken:fixed + broken + both] = 1
    return base, other


def test_identical_dirs_show_no_difference(tmp_path):
    rng = np.random.default_rng(1)
    lines = lines_from(rng.integers(0, 2, 80), rng.integers(0, 2, 80), rng.gamma(2.0, 1.0, 80))
    a, b = write_eval(tmp_path / "a", lines), write_eval(tmp_path / "b", lines[::-1])  # any order
    c = compare.compare_dirs(a, b)
    assert c.num_scenes == 80 and c.paired_by == ("scenario_id", "time_index")
    assert set(c.rates) == {"open_loop", "closed_loop"} and set(c.rates["open_loop"]) == set(compare.RATE_KEYS)
    for table in c.rates.values():
        for r in table.values():
            assert r.difference == 0 and r.mcnemar_p == 1.0 and r.fixed == r.broken == 0
            assert r.relative_change in (None, 0.0)
    for table in c.continuous.values():
        for m in table.values():
            assert m.n == 80 and m.difference == 0 and m.difference_ci == (0.0, 0.0)
            assert m.relative_ci in (None, (0.0, 0.0))


def test_mcnemar_counts_and_exact_p(tmp_path):
    base, other = discordant(500, fixed=30, broken=10, both=20)
    a = write_eval(tmp_path / "a", lines_from(base))
    b = write_eval(tmp_path / "b", lines_from(other))
    r = compare.compare_dirs(a, b).rates["open_loop"]["overlap_rate"]
    assert (r.fixed, r.broken, r.both_failed, r.both_passed, r.n) == (30, 10, 20, 440, 500)
    assert r.mcnemar_p == pytest.approx(stats.binomtest(10, 40).pvalue, rel=1e-12)
    assert r.base_rate == pytest.approx(50 / 500) and r.other_rate == pytest.approx(30 / 500)
    assert r.relative_change == pytest.approx(30 / 50 - 1)
    lo, hi = r.relative_ci
    assert lo < r.relative_change < hi < 0  # 30 vs 10 discordant: a clear fall
    assert paired.mcnemar_p(0, 0) == 1.0 and paired.mcnemar_p(7, 3) == paired.mcnemar_p(3, 7)


def test_rate_interval_edges():
    r = paired.paired_rate(*discordant(100, fixed=30, broken=0))  # other never fails
    assert r.relative_change == -1.0 and r.relative_ci[0] == -1.0 and -1.0 < r.relative_ci[1] < 0
    assert paired.paired_rate(*discordant(100, fixed=3, broken=0)).relative_ci[1] > 0  # too few to tell
    r = paired.paired_rate(*discordant(100, fixed=0, broken=5))  # base never fails: no relative change
    assert r.relative_change is None and r.relative_ci is None and r.difference == pytest.approx(0.05)
    with pytest.raises(ValueError, match="0 or 1"):
        paired.paired_rate([0.5, 1.0], [0.0, 1.0])


@pytest.mark.parametrize("where", ["replaced in base", "extra in other"])
def test_mismatched_scenes_are_refused_by_name(tmp_path, capsys, where):
    lines = lines_from(np.zeros(20))
    odd = list(lines)
    if where == "replaced in base":
        odd[7] = scene_line(7, metric_record(), scenario_id="the-odd-one")
    else:
        odd.insert(3, scene_line(20, metric_record(), scenario_id="the-odd-one"))
    a = write_eval(tmp_path / "a", odd if where == "replaced in base" else lines)
    b = write_eval(tmp_path / "b", lines if where == "replaced in base" else odd)
    with pytest.raises(compare.CompareError, match="the-odd-one"):
        compare.compare_dirs(a, b)
    assert compare.main([str(a), str(b)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "the-odd-one" in err and "Traceback" not in err
    with pytest.raises(compare.CompareError):
        compare.main([str(a), str(b), "--debug"])


def test_time_index_is_part_of_the_key(tmp_path):
    lines = lines_from(np.zeros(5))
    shifted = lines_from(np.zeros(5))
    shifted[2]["time_index"] = 11
    with pytest.raises(compare.CompareError, match="'scene-0002' at time_index 1[01]"):
        compare.compare_dirs(write_eval(tmp_path / "a", lines), write_eval(tmp_path / "b", shifted))
    # a file from before time_index existed pairs by scenario_id alone
    old = lines_from(np.zeros(5), time_index=None)
    c = compare.compare_dirs(write_eval(tmp_path / "old", old), tmp_path / "a")
    assert c.paired_by == ("scenario_id",) and c.num_scenes == 5
    twice = lines_from(np.zeros(6))
    twice[5] = dict(twice[0], time_index=20)  # the same scenario at two times cannot pair with an untimed file
    old6 = lines_from(np.zeros(6), time_index=None)
    with pytest.raises(compare.CompareError, match="'scene-0000' appears twice"):
        compare.compare_dirs(write_eval(tmp_path / "old6", old6), write_eval(tmp_path / "twice", twice))


def test_duplicates_and_bad_files_are_refused(tmp_path):
    lines = lines_from(np.zeros(4))
    good = write_eval(tmp_path / "good", lines)
    dup = write_eval(tmp_path / "dup", lines + [lines[1]])
    with pytest.raises(compare.CompareError, match=r"duplicate scene 'scene-0001'.*line 2\), .*per_scene.jsonl:5"):
        compare.load_per_scene(dup)
    with pytest.raises(compare.CompareError, match="no per_scene.jsonl"):
        compare.compare_dirs(good, tmp_path / "missing")
    (tmp_path / "no_metrics").mkdir()
    (tmp_path / "no_metrics" / "per_scene.jsonl").write_text((good / "per_scene.jsonl").read_text())
    with pytest.raises(compare.CompareError, match="no metrics.json"):
        compare.compare_dirs(good, tmp_path / "no_metrics")
    (tmp_path / "empty").mkdir()
    with pytest.raises(compare.CompareError, match="no per_scene.jsonl"):
        compare.compare_dirs(good, tmp_path / "empty")
    short = write_eval(tmp_path / "short", lines, num_scenes=9)
    with pytest.raises(compare.CompareError, match="metrics.json says 9 scenes"):
        compare.compare_dirs(good, short)
    with pytest.raises(compare.CompareError, match="resamples"):
        compare.compare_dirs(good, good, resamples=10)


def test_invalid_and_missing_values_are_dropped(tmp_path):
    base_lines = lines_from(np.zeros(10), closed=False)  # an open-loop-only run: closed_loop is null
    other_lines = lines_from(np.zeros(10))
    base_lines[3]["open_loop"] = metric_record(ade_8s=None)
    other_lines[4]["open_loop"]["ade_8s"] = None
    c = compare.compare_dirs(write_eval(tmp_path / "a", base_lines), write_eval(tmp_path / "b", other_lines))
    assert set(c.rates) == {"open_loop"} and set(c.continuous) == {"open_loop"}
    assert c.continuous["open_loop"]["ade_8s"].n == 8 and c.continuous["open_loop"]["ade_5s"].n == 10


def test_bootstrap_interval_covers_the_true_mean_difference():
    n, true_diff, covered, rel_covered = 60, 0.3, 0, 0
    for trial in range(100):
        rng = np.random.default_rng(1000 + trial)
        base = rng.gamma(2.0, 1.0, n) + 1.0  # mean 3
        other = base + true_diff + rng.normal(0.0, 0.5, n) + 0.3 * (rng.exponential(1.0, n) - 1.0)
        m = paired.paired_mean(base, other, seed=trial, resamples=1000)
        covered += m.difference_ci[0] <= true_diff <= m.difference_ci[1]
        rel_covered += m.relative_ci[0] <= true_diff / 3.0 <= m.relative_ci[1]
    assert covered >= 90 and rel_covered >= 90


def test_paired_mean_constant_shift_and_seed():
    m = paired.paired_mean(np.arange(1.0, 11.0), np.arange(1.0, 11.0) + 0.5)
    assert m.difference == pytest.approx(0.5) and m.difference_ci == (0.5, 0.5) and m.interval_method.startswith("diff")
    x = np.random.default_rng(0).normal(size=(2, 40))
    assert paired.paired_mean(x[0], x[1], seed=3) == paired.paired_mean(x[0], x[1], seed=3)
    assert paired.paired_mean([], []).n == 0


def test_cli_writes_json_and_markdown_and_prints_the_table(tmp_path, capsys):
    base, other = discordant(200, fixed=20, broken=4)
    samples = {"k": 4, "overlap_rate": 0.25, "offroad_rate": 0.0, "ade_8s": 1.5, "overlap_count": 0.5}
    a = write_eval(tmp_path / "sft", lines_from(base, samples=samples))
    b = write_eval(tmp_path / "rlft", lines_from(other, samples=dict(samples, overlap_rate=0.1)))
    assert compare.main([str(a), str(b), "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    assert (b / "compare.json").is_file() and (b / "compare.md").is_file()
    md = (b / "compare.md").read_text()
    assert md in printed and "| open loop | overlap_rate | 200 |" in md and "sampled plans, open loop" in md
    d = json.loads((b / "compare.json").read_text())
    assert {"base", "other", "num_scenes", "rates", "continuous", "verdict", "verdict_checks", "methods"} <= set(d)
    assert d["num_scenes"] == 200 and d["seed"] == 3 and d["resamples"] == compare.MIN_RESAMPLES
    r = d["rates"]["open_loop"]["overlap_rate"]
    assert (r["fixed"], r["broken"]) == (20, 4) and r["mcnemar_p"] == pytest.approx(stats.binomtest(4, 24).pvalue)
    s = d["continuous"]["samples_open_loop"]["overlap_rate"]
    assert s["difference"] == pytest.approx(-0.15) and s["difference_ci"] == pytest.approx([-0.15, -0.15])
    assert d["verdict"] == compare.verdict(d)  # the helper reads a loaded compare.json too
    out = tmp_path / "elsewhere"
    assert compare.main([str(a), str(b), "--out", str(out)]) == 0 and (out / "compare.json").is_file()
    with pytest.raises(SystemExit):
        compare.main(["--help"])
    assert "default: OTHER" in capsys.readouterr().out


def _verdict_dirs(tmp_path, other_overlap, other_offroad, other_ade):
    n = 300
    base_fail = (np.arange(n) < 60).astype(float)  # 20 % fail on both rates
    base = write_eval(tmp_path / "base", lines_from(base_fail, base_fail, np.full(n, 2.0)))
    other = write_eval(tmp_path / "other", lines_from(other_overlap, other_offroad, other_ade))
    return compare.compare_dirs(base, other)


def test_verdict_holds_when_both_rates_fall_and_ade_stays(tmp_path):
    n, rng = 300, np.random.default_rng(5)
    fell = (np.arange(n) < 20).astype(float)  # 60 -> 20 failing scenes, all fixed
    c = _verdict_dirs(tmp_path, fell, fell, 2.0 + rng.normal(0.0, 0.1, n))
    assert compare.verdict_checks(c) == {"overlap_rate": True, "offroad_rate": True, "ade_8s": True}
    assert compare.verdict(c) == compare.HOLDS and c.to_json()["verdict"] == "holds"
    assert "**Verdict (open loop): holds**" in compare.to_markdown(c)


@pytest.mark.parametrize("case", ["offroad_same", "ade_worse", "overlap_rises"])
def test_verdict_not_shown(tmp_path, case):
    n, rng = 300, np.random.default_rng(6)
    fell, same = (np.arange(n) < 20).astype(float), (np.arange(n) < 60).astype(float)
    rose = (np.arange(n) < 100).astype(float)
    ade = 2.0 + rng.normal(0.0, 0.1, n)
    args = {"offroad_same": (fell, same, ade), "ade_worse": (fell, fell, ade * 1.3),
            "overlap_rises": (rose, fell, ade)}[case]
    c = _verdict_dirs(tmp_path, *args)
    assert compare.verdict(c) == compare.NOT_SHOWN
    checks = compare.verdict_checks(c)
    assert not all(checks.values()) and checks[{"offroad_same": "offroad_rate", "ade_worse": "ade_8s",
                                                 "overlap_rises": "overlap_rate"}[case]] is False


def test_verdict_thresholds_are_named():
    assert compare.VERDICT_MAX_P == 0.05 and compare.VERDICT_MAX_ADE_RELATIVE == pytest.approx(0.10)
    assert math.isclose(paired.CONFIDENCE, 0.95)


def test_pooled_comparison_stacks_the_pairs_of_every_seed(tmp_path):
    """compare_pooled over (SFT, RL seed s) pairs counts every (scene, seed) pair: the discordant counts add up."""
    n = 200
    base = write_eval(tmp_path / "sft", lines_from([1 if i < 40 else 0 for i in range(n)]))
    seeds = []
    for s, fixed in enumerate((10, 14, 6)):  # each RL seed fixes `fixed` of the 40 base overlaps, breaks 2
        ov = [0 if i < fixed else 1 if i < 40 else (1 if i in (100 + s, 150 + s) else 0) for i in range(n)]
        seeds.append(write_eval(tmp_path / f"rl{s}", lines_from(ov)))
    pooled = compare.compare_pooled([(base, d) for d in seeds])
    r = pooled.rates["open_loop"]["overlap_rate"]
    assert pooled.num_scenes == 3 * n and (r.fixed, r.broken) == (30, 6)
    assert r.mcnemar_p == pytest.approx(stats.binomtest(6, 36).pvalue)
    single = [compare.compare_dirs(base, d).rates["open_loop"]["overlap_rate"] for d in seeds]
    assert sum(x.fixed for x in single) == r.fixed
    with pytest.raises(compare.CompareError):
        compare.compare_pooled([])


def test_closed_loop_parse_failures_are_a_share_per_drive_compared_as_a_mean(tmp_path):
    """A drive's parse_failure_rate is the share of its plans that failed (1 of 8: 0.125); open loop it is 0/1."""
    def line(i, share):
        return scene_line(i, metric_record(), metric_record(parse_failure_rate=share))

    base = write_eval(tmp_path / "a", [line(i, 0.0) for i in range(40)])
    other = write_eval(tmp_path / "b", [line(i, 0.125 * (i % 3 == 0)) for i in range(40)])
    c = compare.compare_dirs(base, other)
    assert "parse_failure_rate" not in c.rates["closed_loop"] and "parse_failure_rate" in c.rates["open_loop"]
    m = c.continuous["closed_loop"]["parse_failure_rate"]
    assert m.difference == pytest.approx(0.125 * 14 / 40)


def test_where_keeps_the_scenes_chosen_by_the_base_alone(tmp_path, capsys):
    """--where restricts both sides to the scenes where BASE's metric meets the condition: OTHER's own values
    never choose a scene, and a scene whose BASE metric is invalid is left out."""
    n = 120
    def line(i, overlap, progress):
        return scene_line(i, metric_record(overlap), metric_record(overlap, route_progress=progress))
    # BASE overshoots (progress 3) and overlaps in scenes 100-119; OTHER fixes those and drives 1.0 everywhere,
    # and in scenes 0-9 OTHER's own progress is 3 (it must not move them out of the subgroup).
    base = write_eval(tmp_path / "sft", [line(i, i >= 100, None if i == 50 else 3.0 if i >= 100 else 1.0)
                                         for i in range(n)])
    other = write_eval(tmp_path / "rlft", [line(i, 0, 3.0 if i < 10 else 1.0) for i in range(n)])
    low = compare.compare_dirs(base, other, where="closed_loop.route_progress<=2")
    high = compare.compare_dirs(base, other, where="closed_loop.route_progress > 2")
    assert (low.num_scenes, high.num_scenes) == (99, 20), "scene 50's BASE progress is invalid: in neither"
    assert low.rates["closed_loop"]["overlap_rate"].fixed == 0 and high.rates["closed_loop"]["overlap_rate"].fixed == 20
    assert low.continuous["closed_loop"]["route_progress"].difference == pytest.approx(20 / 99)
    assert "only the scenes where its closed_loop.route_progress<=2" in low.base
    pooled = compare.compare_pooled([(base, other), (base, other)], where="closed_loop.route_progress>2")
    assert pooled.num_scenes == 40 and pooled.rates["closed_loop"]["overlap_rate"].fixed == 40
    assert compare.main([str(base), str(other), "--where", "closed_loop.route_progress>2"]) == 0
    assert json.loads((other / "where" / "compare.json").read_text())["num_scenes"] == 20
    assert not (other / "compare.json").exists(), "a subgroup does not overwrite the whole comparison"
    capsys.readouterr()
    for bad in ("route_progress<=2", "closed_loop.route_progress==2", "closed_loop.route_progress>99"):
        assert compare.main([str(base), str(other), "--where", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and "--where" in err and len(err.strip().splitlines()) == 1


def test_where_scenario_id_keeps_the_scenes_whose_id_matches(tmp_path, capsys):
    """--where scenario_id=GLOB compares one kind of scene: OTHER fixes every curve's overlap and breaks every
    straight's, so the whole comparison shows no change and each kind shows its own."""
    def line(i, kind, overlap):
        return scene_line(i, metric_record(overlap), scenario_id=f"syn-{kind}-follow-s7-{i:06d}")
    kinds = ["curve" if i % 2 else "straight" for i in range(80)]
    base = write_eval(tmp_path / "sft", [line(i, k, k == "curve") for i, k in enumerate(kinds)])
    other = write_eval(tmp_path / "rlft", [line(i, k, k == "straight") for i, k in enumerate(kinds)])
    whole = compare.compare_dirs(base, other).rates["open_loop"]["overlap_rate"]
    curves = compare.compare_dirs(base, other, where="scenario_id=syn-curve-*")
    straights = compare.compare_dirs(base, other, where="scenario_id = syn-straight-*")
    assert whole.difference == 0 and (whole.fixed, whole.broken) == (40, 40)
    assert curves.num_scenes == 40 and curves.rates["open_loop"]["overlap_rate"].relative_change == -1.0
    assert (straights.rates["open_loop"]["overlap_rate"].fixed, straights.rates["open_loop"]["overlap_rate"].broken) \
        == (0, 40)
    assert "only the scenes where its scenario_id=syn-curve-*" in curves.base
    capsys.readouterr()
    assert compare.main([str(base), str(other), "--where", "scenario_id=syn-merge-*"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "syn-merge-*" in err and len(err.strip().splitlines()) == 1


def test_capped_route_progress_counts_no_distance_past_the_log(tmp_path):
    """route_progress_capped clips each scene's progress to [0, 1]: BASE driving 3x the log where OTHER drives 1x
    lowers the mean progress by 2 per such scene and the capped progress by nothing; driving short still counts."""
    def line(i, progress):
        return scene_line(i, metric_record(0), metric_record(0, route_progress=progress))
    base = write_eval(tmp_path / "sft", [line(i, 3.0 if i < 30 else 1.0) for i in range(60)])
    other = write_eval(tmp_path / "rlft", [line(i, 1.0 if i < 30 else 0.5 if i < 36 else -0.2 if i < 40 else 1.0)
                                           for i in range(60)])
    m = compare.compare_dirs(base, other).continuous["closed_loop"]
    assert m["route_progress"].difference == pytest.approx((30 * -2.0 + 6 * -0.5 + 4 * -1.2) / 60)
    assert m["route_progress_capped"].base_mean == pytest.approx(1.0)
    assert m["route_progress_capped"].difference == pytest.approx((6 * -0.5 + 4 * -1.0) / 60)
