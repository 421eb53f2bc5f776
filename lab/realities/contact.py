"""The contact benchmark in generated test realities (issue 16, item 5).

Per reality, `lab.experiments.contact_benchmark.run_benchmark` with `world=` that reality:
the datasets, the oe's air swings, the block trials and every walk are made in its world, the
estimators are trained on its vanilla leg only, the Table 3 modifications are applied there,
and the controller is told our robot description. Our own world runs in the same invocation.

    scarab realities contact --realities seed-servo pd-firmware stribeck --json out.json
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from lab.realities.families import Reality

SCHEMA = "scarab-realities-contact/1"
KINDS = ("oe", "linear")  # ours and the seed's linear regressor, in the same run
OURS = "ours"


WALK = 0.5  # m per scored walk: about 50 swings per modification and estimator
WARMUP = 0.3  # m


def plan(quick: bool = False):
    """The full plan's trials and modifications on rough terrain, one terrain seed, shorter
    walks (the must-show's scenarios in a quarter of the full plan's walking)."""
    from lab.experiments.contact_benchmark import PLANS

    full = PLANS["full"]
    if quick:  # the quick plan's small datasets and short walks, on every modification
        return dataclasses.replace(PLANS["quick"], name="realities-quick", modifications=full.modifications)
    return dataclasses.replace(full, name="realities", terrains=(("rough", full.terrains[-1][1][:1]),),
                               mod_seeds=full.mod_seeds[:1], walk_distance=WALK, warmup_distance=WARMUP)


def run_contact(realities: list[Reality], cache: str | Path, *, quick: bool = False, include_ours: bool = True,
                kinds=KINDS, say=None, progress=None, on_reality=None) -> dict:
    """The scarab-realities-contact/1 document; `on_reality(doc so far)` after each world (a
    long run keeps what it has measured)."""
    from lab.experiments.contact_benchmark import run_benchmark

    cache = Path(cache)
    worlds: list[tuple[str, Reality | None]] = ([(OURS, None)] if include_ours else []) + [(r.name, r) for r in realities]
    t0 = time.monotonic()
    out = []
    for i, (name, world) in enumerate(worlds):
        if say:
            say(f"reality {name} ({i + 1} of {len(worlds)})")
        sub = None if progress is None else (lambda f, i=i: progress((i + f) / len(worlds)))
        doc = run_benchmark(plan(quick), list(kinds), cache=cache / name.replace("#", "_"), say=say, progress=sub,
                            world=world)
        out.append({"reality": {"name": name, **({} if world is None else world.as_dict())}, "benchmark": doc})
        if on_reality is not None and i + 1 < len(worlds):
            on_reality(_document(kinds, quick, t0, out, complete=False))
    return _document(kinds, quick, t0, out, complete=True)


def _document(kinds, quick: bool, t0: float, out: list, complete: bool) -> dict:
    return {"schema": SCHEMA, "kinds": list(kinds), "quick": quick, "complete": complete,
            "seconds": time.monotonic() - t0, "realities": list(out)}


def markdown_table(doc: dict) -> str:
    """Per reality and modification: the must-show rows (oe vanilla and adapted, linear), then
    the sudden change (oe changed, and with spikes: scored from the first swing after it, the
    first five swings of each leg apart, premature stops on descents into holes)."""
    pct = lambda v: "-" if v is None else f"{100 * v:.1f} %"  # noqa: E731
    num = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
    lines = ["| reality | modification | estimator | recall | premature / 100 swings | median latency (ticks) | meets |",
             "|---|---|---|---|---|---|---|"]
    for fam in doc["realities"]:
        for row in fam["benchmark"]["must_show"]["rows"]:
            lines.append(f"| {fam['reality']['name']} | {row['scenario'][4:]} | {row['estimator']} ({row['variant']}) | "
                         f"{pct(row['recall'])} | {num(row['premature_per_100_swings'])} | "
                         f"{row['median_latency']} | {'yes' if row['meets']['all'] else 'no'} |")
    lines += ["", "After a sudden change (no warm-up on the modified leg):", "",
              "| reality | modification | variant | swings | recall | premature / 100 swings | median latency (ticks) "
              "| first 5 swings: recall, premature | premature in holes | meets |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for fam in doc["realities"]:
        for row in (fam["benchmark"]["must_show"].get("sudden_change") or {}).get("rows", []):
            first, hole = row.get("first") or {}, row.get("past_nominal") or {}
            lines.append(f"| {fam['reality']['name']} | {row['scenario'][4:]} | {row['variant']} | {row['swings']} | "
                         f"{pct(row['recall'])} | {num(row['premature_per_100_swings'])} | {row['median_latency']} | "
                         f"{pct(first.get('recall'))}, {first.get('premature', '-')} | "
                         f"{hole.get('premature', '-')} of {hole.get('swings', '-')} | "
                         f"{'yes' if row['meets']['all'] else 'no'} |")
    return "\n".join(lines) + "\n"
