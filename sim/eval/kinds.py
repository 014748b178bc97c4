"""Paired results by scenario kind: which kinds of scene a policy fixed or broke, and how far it drove there.

The synthetic generator names its scenes `syn-<road>-<behaviour>-s<seed>-<index>` (sim.scenes); their kind is
`<road>-<behaviour>`. Scenes named otherwise (WOMD's hashed ids) form one kind, OTHER_KIND."""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

SYNTHETIC_ID = re.compile(r"^syn-(?P<kind>.+)-s\d+-\d+$")
OTHER_KIND = "(not synthetic)"
KIND_RATES = ("overlap_rate", "offroad_rate")
PROGRESS = "route_progress"
SECTION = "open_loop"  # the records the columns come from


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


def kind_rows(scenario_ids: list[str], columns: dict[str, tuple[tuple, tuple]]) -> list[KindRow]:
    """Paired scenes grouped by kind, the kinds with most scenes first. columns: for each of KIND_RATES and
    "route_progress", ((base values, base valid), (other values, other valid)), each (n,) in scene order (as
    sim.compare reads the open-loop records)."""
    groups: dict[str, list[int]] = {}
    for i, sid in enumerate(scenario_ids):
        groups.setdefault(scenario_kind(str(sid)), []).append(i)
    rows = []
    for kind, idx in sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        i = np.asarray(idx)
        rates = {}
        for key in KIND_RATES:
            (bv, bok), (ov, ook) = columns[key]
            ok = bok[i] & ook[i]
            b, o = bv[i][ok] > 0, ov[i][ok] > 0
            rates[key] = (int(b.sum()), int(o.sum()), int((b & ~o).sum()), int((o & ~b).sum()))
        (bv, bok), (ov, ook) = columns[PROGRESS]
        ok = bok[i] & ook[i]
        progress = (float(bv[i][ok].mean()), float(ov[i][ok].mean())) if ok.any() else None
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
