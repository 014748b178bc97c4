"""Paired results by scenario kind: which kinds of scene a policy fixed or broke, and how far it drove there.

The synthetic generator names its scenes `syn-<road>-<behaviour>-s<seed>-<index>` (sim.scenes); their kind is
`<road>-<behaviour>`. Scenes named otherwise (WOMD's hashed ids) form one kind, OTHER_KIND."""
from __future__ import annotations

import re
from dataclasses import dataclass

SYNTHETIC_ID = re.compile(r"^syn-(?P<kind>.+)-s\d+-\d+$")
OTHER_KIND = "(not synthetic)"
KIND_RATES = ("overlap_rate", "offroad_rate")
SECTION = "open_loop"


def scenario_kind(scenario_id: str) -> str:
    m = SYNTHETIC_ID.match(scenario_id)
    return m.group("kind") if m else OTHER_KIND


@dataclass(frozen=True)
class KindRow:
    """One kind's scenes: n, and for each rate in KIND_RATES the failing scenes (base, other, fixed, broken);
    the mean route progress of each side over the scenes where both have it (None where none has)."""
    kind: str
    n: int
    rates: dict[str, tuple[int, int, int, int]]
    progress: tuple[float, float] | None


def _fails(line: dict, key: str) -> bool | None:
    rec = line.get(SECTION) or {}
    if rec.get(key) is None or rec.get(key + "_valid", True) is False:
        return None
    return float(rec[key]) > 0


def _progress(line: dict) -> float | None:
    rec = line.get(SECTION) or {}
    ok = rec.get("route_progress") is not None and rec.get("route_progress_valid", True) is not False
    return float(rec["route_progress"]) if ok else None


def kind_rows(b_lines: list[dict], o_lines: list[dict]) -> list[KindRow]:
    """Paired lines (b_lines[i] and o_lines[i] one scene) grouped by kind, the kinds with most scenes first."""
    groups: dict[str, list[int]] = {}
    for i, line in enumerate(b_lines):
        groups.setdefault(scenario_kind(str(line["scenario_id"])), []).append(i)
    rows = []
    for kind, idx in sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        rates = {}
        for key in KIND_RATES:
            pairs = [(b, o) for i in idx if (b := _fails(b_lines[i], key)) is not None
                     and (o := _fails(o_lines[i], key)) is not None]
            rates[key] = (sum(b for b, _ in pairs), sum(o for _, o in pairs), sum(b and not o for b, o in pairs),
                          sum(o and not b for b, o in pairs))
        both = [(b, o) for i in idx if (b := _progress(b_lines[i])) is not None
                and (o := _progress(o_lines[i])) is not None]
        progress = (sum(b for b, _ in both) / len(both), sum(o for _, o in both) / len(both)) if both else None
        rows.append(KindRow(kind, len(idx), rates, progress))
    return rows


def kinds_markdown(rows: list[KindRow]) -> str:
    """The by-kind table: each rate as failing scenes base -> other (fixed / broken), then route progress."""
    lines = ["By scenario kind (open loop): failing scenes base → other (fixed / broken); mean route progress.", "",
             "| kind | n | " + " | ".join(KIND_RATES) + " | route_progress |",
             "|---|---:|" + "---:|" * (len(KIND_RATES) + 1)]
    for r in rows:
        cells = [f"{b} → {o} ({f} / {k})" for b, o, f, k in (r.rates[key] for key in KIND_RATES)]
        prog = "—" if r.progress is None else f"{r.progress[0]:.3f} → {r.progress[1]:.3f}"
        lines.append(f"| {r.kind} | {r.n} | " + " | ".join(cells) + f" | {prog} |")
    return "\n".join(lines) + "\n"
