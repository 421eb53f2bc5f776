"""The gap tool's withheld-effect suite in generated test realities (issue 15, item 5).

Per reality: a vanilla reference and the suite's field logs (DESIGN 5.3 effects drawn as in
`lab.gap.withheld`) are made in that reality's world; the diagnosis sees only the logs and
its own leg plant, calibrated on the reference. One case more per reality puts a structure
outside the vocabulary into the field log alone (Stribeck friction, or load-dependent friction
where the reality already has Stribeck): its right answer is `unexplained`, never `none`.

    scarab realities withheld --realities all --json out.json [--markdown table.md] [--jobs 2]
"""
from __future__ import annotations

import dataclasses
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from hal.emulator.world_variant import FrictionLaw
from lab.gap import withheld
from lab.realities.families import Reality

SEED = 20261212  # the suite's own draw (tests/lab/test_gap_withheld.py)
OUTSIDE = "outside"  # the case whose truth is outside the vocabulary


def outside_vocabulary(reality: Reality) -> Reality:
    """The same robot with a friction structure the vocabulary lacks, in the field only."""
    if reality.variant.friction.kind == "stribeck":
        law = FrictionLaw("load", load_coefficient=0.1)
    else:
        law = FrictionLaw("stribeck", static_ratio=2.5, stribeck_speed=0.2)
    return dataclasses.replace(reality, variant=dataclasses.replace(reality.variant, friction=law))


def run_reality(reality: Reality, root: Path, seed: int, draws: int, pairs: int) -> dict:
    here = root / reality.name.replace("#", "_")
    here.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    cal = withheld.calibration_for(here, reality)
    rows = []
    for case in withheld.draw_cases(seed, draws, pairs):
        rows.append(withheld.run_case(case, here, cal, reality))
        _progress(reality, rows[-1])
    outside = withheld.Case(OUTSIDE, (), ("unexplained",), 4001)
    row = withheld.run_case(outside, here, cal, outside_vocabulary(reality))
    row.update(top1_correct=False, named_correct=row["status"] == "unexplained",
               structure=outside_vocabulary(reality).variant.friction.kind)
    rows.append(row)
    _progress(reality, row)
    summary = withheld.summarize([r for r in rows if r["case"] != OUTSIDE])
    summary["outside_status"] = row["status"]
    summary["reference_floor"] = cal.get("reference_gap", {}).get("total")
    return {"reality": reality.as_dict(), "calibration": cal, "rows": rows, "summary": summary,
            "seconds": time.monotonic() - t0}


def _progress(reality: Reality, r: dict) -> None:
    print(f"{reality.name:16s} {r['case']:10s} truth {','.join(r['truth']) or '-':30s} top1 {r['top1']:24s} "
          f"{'OK' if r['top1_correct'] else '--'} {r['status']:18s} gap {1000 * r['gap_before']:.1f} mrad "
          f"{r['seconds']:.0f}s", file=sys.stderr, flush=True)


def markdown_table(out: dict) -> str:
    lines = ["| reality | reference floor (mrad) | visible single logs | top-1 right | pairs named exactly | "
             "shrink when right (min / median) | vanilla | outside the vocabulary |",
             "|---|---|---|---|---|---|---|---|"]
    for fam in out["realities"]:
        s = fam["summary"]
        acc = s["visible_top1_accuracy"]
        right = sum(r["top1_correct"] for r in fam["rows"] if len(r["truth"]) == 1 and r["case"] != OUTSIDE
                    and r["gap_before"] >= out["min_gap"] and not r["truth"][0].startswith("offset"))
        shrink = ("-" if s["shrink_when_correct_min"] is None else
                  f"{s['shrink_when_correct_min']:.2f} / {s['shrink_when_correct_median']:.2f}")
        floor = s["reference_floor"]
        lines.append(f"| {fam['reality']['family']}#{fam['reality']['index']} | "
                     f"{'-' if floor is None else f'{1000 * floor:.1f}'} | {s['visible_single_logs']} | "
                     f"{right} ({'-' if acc is None else f'{100 * acc:.0f} %'}) | {_pairs(s)} | "
                     f"{shrink} | {s['vanilla_status']} | {s['outside_status']} |")
    return "\n".join(lines) + "\n"


def _pairs(s: dict) -> str:
    """"k of n" pairs named exactly, and of the visible ones when some are not."""
    out = f"{s['pairs_named_exactly']} of {s['pairs']}"
    seen = s.get("visible_pairs")
    if seen is not None and seen != s["pairs"]:
        out += f" ({s['visible_pairs_named_exactly']} of {seen} visible)"
    return out


def run_suite(realities: list[Reality], root, seed: int = SEED, draws: int = 1, pairs: int = 2, jobs: int = 1) -> dict:
    """The scarab-realities-withheld/1 document: every reality's rows and summary."""
    from hal.ax12 import RAD_PER_TICK
    from lab.gap.diagnose import MIN_GAP_QUANTA

    root = Path(root)
    t0 = time.monotonic()
    args = [(r, root, seed, draws, pairs) for r in realities]
    if jobs > 1:
        import multiprocessing

        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(pool.map(run_reality, *zip(*args)))
    else:
        results = [run_reality(*x) for x in args]
    return {"schema": "scarab-realities-withheld/1", "seed": seed, "draws": draws, "pairs": pairs,
            "min_gap": MIN_GAP_QUANTA * RAD_PER_TICK, "seconds": time.monotonic() - t0, "realities": results}


def main(argv=None) -> int:
    from lab.cli.toolbox import main as scarab

    return scarab(["realities", "withheld", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    sys.exit(main())
