"""sim.eval.kinds: paired results by scenario kind, and sim.compare --by-kind."""
from __future__ import annotations

import pytest

from sim import compare
from sim.eval.kinds import OTHER_KIND, KIND_RATES, PROGRESS, SECTION, kind_rows, scenario_kind
from tests.fixtures import metric_record, scene_line, write_eval


def test_the_kind_is_the_synthetic_name_without_seed_and_index():
    assert scenario_kind("syn-curve-lead_brake-s1000003-000042") == "curve-lead_brake"
    assert scenario_kind("syn-intersection-signal_red_to_green_left-s7-3") == "intersection-signal_red_to_green_left"
    assert scenario_kind("a1b2c3d4e5f6") == OTHER_KIND


def _lines(spec):
    """spec: (scenario_id, overlap, offroad, progress) per scene."""
    return [scene_line(i, metric_record(ov, off, route_progress=prog), scenario_id=sid)
            for i, (sid, ov, off, prog) in enumerate(spec)]


def test_fixed_and_broken_scenes_and_progress_are_counted_per_kind(tmp_path, capsys):
    base = _lines([("syn-straight-lead_brake-s1-0", 1, 0, 1.1), ("syn-straight-lead_brake-s1-1", 1, 0, 1.0),
                   ("syn-straight-lead_brake-s1-2", 0, 0, 0.9), ("syn-curve-follow-s1-3", 0, 1, 1.0),
                   ("womd-hash", 0, 0, None)])
    other = _lines([("syn-straight-lead_brake-s1-0", 0, 0, 0.9), ("syn-straight-lead_brake-s1-1", 1, 0, 0.9),
                    ("syn-straight-lead_brake-s1-2", 1, 0, 0.9), ("syn-curve-follow-s1-3", 0, 0, 0.8),
                    ("womd-hash", 0, 1, 1.0)])
    columns = {k: (compare._column(base, SECTION, k), compare._column(other, SECTION, k)) for k in KIND_RATES + (PROGRESS,)}
    rows = {r.kind: r for r in kind_rows([x["scenario_id"] for x in base], columns)}
    brake = rows["straight-lead_brake"]
    assert brake.n == 3 and brake.rates["overlap_rate"] == (2, 2, 1, 1) and brake.rates["offroad_rate"] == (0, 0, 0, 0)
    assert brake.progress == pytest.approx((1.0, 0.9))
    assert rows["curve-follow"].rates["offroad_rate"] == (1, 0, 1, 0)
    assert rows[OTHER_KIND].rates["offroad_rate"] == (0, 1, 0, 1) and rows[OTHER_KIND].progress is None
    assert list(rows)[0] == "straight-lead_brake"  # most scenes first
    a, b = write_eval(tmp_path / "sft", base), write_eval(tmp_path / "rlft", other)
    assert compare.main([str(a), str(b), "--by-kind"]) == 0
    md = (b / "compare.md").read_text()
    assert "| straight-lead_brake | 3 | 2 → 2 (1 / 1) | 0 → 0 (0 / 0) | 1.000 → 0.900 |" in md
    assert md in capsys.readouterr().out
    assert compare.main([str(a), str(b)]) == 0 and "By scenario kind" not in (b / "compare.md").read_text()
