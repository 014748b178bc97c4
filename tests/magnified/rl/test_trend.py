"""Sampled cost by policy version, read back from a real MCAP archive."""
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from magnified.io.archive import iter_archive
from magnified.rl.trend import trend, units

from tests.fixtures import costed_rollout as plan, write_archive as archive
from tests.processes import ROOT


def test_a_group_of_plans_is_one_unit():
    rows = units([plan(0, 1, True), plan(0, 1, False), plan(0, -1, True), plan(0, -1, True)])
    assert sorted(rows["overlap_rate"].tolist()) == [0.5, 1.0, 1.0], "one group of 2, two plans without a group"


def test_last_bin_against_the_first_matches_welch_on_group_means(tmp_path):
    rng = np.random.default_rng(0)
    first = rng.random(40) < 0.4  # per group: both plans overlap or neither
    last = rng.random(40) < 0.1
    rollouts = []
    for v, draws in ((0, first), (9, last)):
        for g, hit in enumerate(draws):
            rollouts += [plan(v, g, hit, reward=-float(hit)), plan(v, g, hit, reward=-float(hit))]
    rollouts += [plan(5, g, True) for g in range(3)]  # a middle bin
    t = trend(iter_archive(archive(tmp_path, rollouts)))
    assert t["units"] == 83 and [b["units"] for b in t["bins"]] == [40, 0, 3, 0, 40]
    s = t["last_vs_first"]["overlap_rate"]
    want = stats.ttest_ind(last.astype(float), first.astype(float), equal_var=False)
    assert s.difference == pytest.approx(last.mean() - first.mean())
    assert s.p == pytest.approx(want.pvalue) and s.ci[0] == pytest.approx(want.confidence_interval().low)
    assert s.p < 0.05 and s.ci[1] < 0
    assert t["last_vs_first"]["return"].difference == pytest.approx(first.mean() - last.mean())
    off = t["last_vs_first"]["offroad_rate"]
    assert (off.difference, off.p) == (0.0, 1.0), "no unit ever off road: no change, p = 1"


def test_the_fit_is_the_least_squares_line_over_every_version_and_sees_a_steady_fall_the_bins_miss(tmp_path):
    rng = np.random.default_rng(1)
    versions = np.repeat(np.arange(50), 8)  # 8 groups at each of 50 versions, overlap falling 0.5 -> 0.1
    hits = rng.random(len(versions)) < 0.5 - 0.4 * versions / 49
    rollouts = [plan(int(v), g, bool(h), reward=-float(h)) for g, (v, h) in enumerate(zip(versions, hits))]
    t = trend(iter_archive(archive(tmp_path, rollouts)), bins=5)
    f = t["fit"]["overlap_rate"]
    want = stats.linregress(versions, hits.astype(float))
    assert f.difference == pytest.approx(want.slope * 49) and f.p == pytest.approx(want.pvalue)
    assert f.first == pytest.approx(want.intercept) and f.last == pytest.approx(want.intercept + 49 * want.slope)
    half = stats.t.ppf(0.975, len(hits) - 2) * want.stderr * 49
    assert f.ci == pytest.approx((want.slope * 49 - half, want.slope * 49 + half))
    assert f.p < 0.05 and f.ci[1] < 0, "a fall of four fifths of the rate over 400 groups is seen"
    assert t["fit"]["return"].difference == pytest.approx(-f.difference)
    assert t["fit"]["offroad_rate"].p == 1.0, "never off road: no change"
    assert t["last_vs_first"]["overlap_rate"].p > f.p, "the bins use two fifths of the groups"


def test_the_command_prints_the_table_and_refuses_an_empty_archive(tmp_path):
    path = archive(tmp_path / "run", [plan(v, g, g % 2 == 0) for v in range(4) for g in range(4)])
    out = subprocess.run([sys.executable, "-m", "magnified.rl.trend", str(path.parent), "--bins", "2"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "16 groups of plans, versions 0..3" in out.stdout and "overlap_rate 0.500 -> 0.500" in out.stdout
    assert "least-squares line over every version" in out.stdout
    (tmp_path / "empty").mkdir()
    out = subprocess.run([sys.executable, "-m", "magnified.rl.trend", str(tmp_path / "empty")],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and out.stderr.startswith("error: ") and len(out.stderr.strip().splitlines()) == 1


def test_median_plans_are_their_own_trend_and_stay_out_of_the_samples(tmp_path):
    import dataclasses

    sampled = [plan(v, g, False) for v in (0, 4) for g in range(3)]
    median = [dataclasses.replace(plan(v, g, v == 0), decoding="median") for v in (0, 4) for g in range(3)]
    path = archive(tmp_path / "run", sampled + median)
    assert trend(iter_archive(path))["last_vs_first"]["overlap_rate"].first == 0.0
    t = trend(iter_archive(path), decoding="median")
    assert t["units"] == 6 and (t["last_vs_first"]["overlap_rate"].first, t["bins"][-1]["overlap_rate"]) == (1.0, 0.0)
    out = subprocess.run([sys.executable, "-m", "magnified.rl.trend", str(path.parent), "--median", "--bins", "2"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and "median plans" in out.stdout and "overlap_rate 1.000 -> 0.000" in out.stdout
    with pytest.raises(ValueError, match="no median plans"):
        trend(iter_archive(archive(tmp_path / "plain", sampled)), decoding="median")


def test_a_scene_glob_keeps_one_kind_of_scene(tmp_path):
    import dataclasses

    def kind(r, name):
        return dataclasses.replace(r, scene_id=f"syn-{name}-{r.group_id}")

    # curves never improve; straights stop overlapping: the whole archive shows a fall, each kind its own
    curves = [kind(plan(v, g, True), "curve") for v in (0, 4) for g in range(4)]
    straights = [kind(plan(v, 10 + g, g < 3 if v == 0 else g < 1), "straight") for v in (0, 4) for g in range(4)]
    path = archive(tmp_path / "run", curves + straights)
    assert trend(iter_archive(path))["last_vs_first"]["overlap_rate"].difference == pytest.approx(-0.25)
    t = trend(iter_archive(path), scenes="syn-curve-*")
    assert t["units"] == 8 and t["last_vs_first"]["overlap_rate"].difference == 0.0
    assert trend(iter_archive(path), scenes="syn-[!c]*")["last_vs_first"]["overlap_rate"].difference == pytest.approx(-0.5)
    with pytest.raises(ValueError, match="matching 'syn-merge-\\*'"):
        trend(iter_archive(path), scenes="syn-merge-*")
    out = subprocess.run([sys.executable, "-m", "magnified.rl.trend", str(path.parent), "--scenes", "syn-curve-*",
                          "--bins", "2"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and "scenes syn-curve-*: 8 groups" in out.stdout, out.stderr
