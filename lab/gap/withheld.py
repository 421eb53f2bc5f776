"""The withheld-effect suite: logs made in the MuJoCo world on the block with DESIGN 5.3
effects at magnitudes and sites drawn at random, diagnosed blind by the fast leg plant against
a vanilla reference. Used by tests/test_gap_withheld.py and for the table in docs/gap.md:

    .venv/bin/python -m lab.gap.withheld --draws 3 --pairs 4 --json out.json
    .venv/bin/python -m lab.gap.withheld --offset-cases --json offsets.json   # both offsets only

Ranges are what a field robot plausibly meets, not values tuned to the diagnosis (docs/gap.md).
Link offsets (`offset`) are unobservable on the block at these sizes and reported apart; reading
offsets (`reading_offset`) are single effects like the others.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.emulator.effects import format_effect
from hal.emulator.world import LinkInertial, with_point_mass
from lab.datasets import GENERATOR_VERSION, DatasetSpec, collect, parse_effects, write_dataset
from lab.logio import read_log
from gait.robot import JOINT_NAMES, load_robot

EFFECTS = ("payload", "spring", "backlash", "coulomb_friction", "viscous_friction", "gain", "torque_limit", "delay")
# Drawn in every draw after EFFECTS, from a stream of their own (READING_STREAM), so the cases
# above and the pairs stay what the seed always drew.
EXTRA_SINGLES = ("reading_offset",)
READING_STREAM = 1
TARGETS = 30  # random foot targets per log (~55 s at 100 Hz)
REFERENCE_TARGETS = 40


@dataclass(frozen=True)
class Case:
    name: str
    effects: tuple[str, ...]  # world effect specs
    truth: tuple[str, ...]  # effect:site keys the diagnosis should name
    seed: int


# What a field robot plausibly meets, fixed before any diagnosis was run (docs/gap.md has the
# table): effect -> uniform ranges of its world parameters, drawn in this order.
RANGES = {
    "spring": ((0.1, 0.4), (-1.2, 1.2)),  # N*m/rad about a rest angle, rad (rubber bands)
    "backlash": ((0.05, 0.2),),  # rad of play (a loose horn)
    "coulomb_friction": ((0.05, 0.2),),  # N*m added (nominal 0.06: dust, mud, wear)
    "viscous_friction": ((0.1, 0.4),),  # N*m*s/rad added (nominal 0.2)
    "gain": ((0.3, 0.7),),  # torque factor (heat, supply sag)
    "torque_limit": ((0.15, 0.5),),  # N*m cap
    "delay": ((0.01, 0.05),),  # s, all joints
}
PAYLOAD_ADDED = (0.02, 0.08)  # kg (mud, a sensor)
PAYLOAD_REMOVED = (-0.03, -0.01)  # kg (a sawn-off tip), with probability PAYLOAD_P_REMOVED
PAYLOAD_P_REMOVED = 0.25
PAYLOAD_POSITION = (0.3, 1.0)  # along the link, fraction of its length
OFFSET = (0.05, 0.2)  # rad, either sign: a link offset (the horn slipped on its spline)
READING_OFFSET = (0.02, 0.1)  # rad, either sign: a reading offset (a zero calibrated 4-20 ticks off)


def removable(link, position: float, keep: float = 0.5) -> float:
    """The largest mass (kg) the world's link (a rod of its mass and length about its centre of
    mass) can lose at `position` and keep `keep` of its own inertia about its new centre of mass:
    a larger removal is a link the world refuses (its inertia would not stay positive)."""
    rod = link.mass * link.length ** 2 / 12.0
    own = LinkInertial(link.mass, link.com, rod, 0.0)

    def inertia(dm: float) -> float:  # the world's point-mass rule, dm < 0
        return with_point_mass(own, dm, position).perpendicular

    lo, hi = 0.0, 0.9 * link.mass  # removals known to keep it, and not to
    if inertia(-hi) >= keep * rod:
        return hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inertia(-mid) >= keep * rod else (lo, mid)
    return lo


def draw_effect(kind: str, rng: np.random.Generator) -> tuple[str, str]:
    """(world spec, effect:site) for one effect at a random site and magnitude."""
    robot = load_robot()
    joint = str(rng.choice(JOINT_NAMES))  # drawn for every kind: seeded suites stay as they were
    if kind == "payload":
        link = str(rng.choice(("femur", "tibia")))
        L = robot.links[JOINT_NAMES.index(link)]
        mass = rng.uniform(*PAYLOAD_REMOVED) if rng.random() < PAYLOAD_P_REMOVED else rng.uniform(*PAYLOAD_ADDED)
        pos = rng.uniform(*PAYLOAD_POSITION) * L.length
        mass = max(mass, -removable(L, pos))  # the same draws; a removal the link cannot lose is capped
        return f"payload:{link}:{mass:.4f},{pos:.4f}", f"payload:{link}"
    if kind in ("offset", "reading_offset"):
        span = OFFSET if kind == "offset" else READING_OFFSET
        return f"{kind}:{joint}:{rng.choice((-1, 1)) * rng.uniform(*span):.4f}", f"{kind}:{joint}"
    if kind not in RANGES:
        raise ValueError(kind)
    site = "all" if kind == "delay" else joint
    values = [rng.uniform(lo, hi) for lo, hi in RANGES[kind]]
    return f"{kind}:{site}:{','.join(f'{v:.4f}' for v in values)}", f"{kind}:{site}"


def draw_cases(seed: int, draws: int, pairs: int, offsets: int = 1) -> list[Case]:
    """Vanilla, `draws` of every single effect (EFFECTS, then EXTRA_SINGLES), `pairs` pairs of
    EFFECTS and `offsets` link offsets (unobservable on the block: reported apart)."""
    rng = np.random.default_rng(seed)
    extra = np.random.default_rng([seed, READING_STREAM])
    cases = [Case("vanilla", (), (), 1000)]
    n = 0
    for d in range(draws):
        for kind in EFFECTS:
            spec, key = draw_effect(kind, rng)
            cases.append(Case(f"{kind}#{d}", (spec,), (key,), 1001 + n))
            n += 1
        for i, kind in enumerate(EXTRA_SINGLES):
            spec, key = draw_effect(kind, extra)
            cases.append(Case(f"{kind}#{d}", (spec,), (key,), 3101 + d * len(EXTRA_SINGLES) + i))
    for i in range(pairs):
        while True:
            a, b = rng.choice(EFFECTS, 2, replace=False)
            (sa, ka), (sb, kb) = draw_effect(str(a), rng), draw_effect(str(b), rng)
            if ka != kb:
                break
        cases.append(Case(f"pair#{i}", (sa, sb), (ka, kb), 2001 + i))
    for i in range(offsets):
        spec, key = draw_effect("offset", rng)
        cases.append(Case(f"offset#{i}", (spec,), (key,), 3001 + i))
    return cases


def offset_cases(seed: int) -> list[Case]:
    """Both offsets at femur and tibia with both signs (8 logs), magnitudes drawn from their
    ranges: whether the diagnosis tells a reading offset from a link offset and from a spring."""
    rng = np.random.default_rng([seed, READING_STREAM, 2])
    cases = []
    for kind, span in (("offset", OFFSET), ("reading_offset", READING_OFFSET)):
        for joint in ("femur", "tibia"):
            for sign, tag in ((1, "+"), (-1, "-")):
                value = sign * rng.uniform(*span)
                cases.append(Case(f"{kind}:{joint}{tag}", (f"{kind}:{joint}:{value:.4f}",), (f"{kind}:{joint}",),
                                  3201 + len(cases)))
    return cases


def _world(reality) -> tuple:
    """(robot, variant) the logs are made in: our world, or a test reality's (any object with
    `.robot` and `.variant`; the suite never learns more of it than the logs show)."""
    return (None, None) if reality is None else (reality.robot, reality.variant)


def ensure_log(case: Case, root: Path, targets: int = TARGETS, reality=None) -> Path:
    """The case's log in `root`: made there unless a log made for this case (its seed, effects,
    targets and world, as its header records them) is there already."""
    path = root / f"{case.name.replace('#', '_').replace(':', '_')}-{case.seed}.csv"
    robot, variant = _world(reality)
    spec = DatasetSpec(case.name, targets=targets, seed=case.seed, effects=case.effects, variant=variant)
    if not _made_for(path, spec, robot):
        write_dataset(path, collect(spec, robot))
    return path


def ensure_reference(root: Path, reality=None) -> Path:
    path = root / "reference.csv"
    robot, variant = _world(reality)
    spec = DatasetSpec("reference", targets=REFERENCE_TARGETS, seed=999, variant=variant)
    if not _made_for(path, spec, robot):
        write_dataset(path, collect(spec, robot))
    return path


def _made_for(path: Path, spec: DatasetSpec, robot) -> bool:
    """Whether the log at `path` was made by `collect(spec, robot)`'s recipe: its header's
    generator, seed, targets, effects and world variant are this code's and the spec's. A log
    of another draw under the same name (a case's name and seed do not depend on what was
    drawn: the link offset is drawn after the pairs) is made again."""
    if not path.is_file():
        return False
    try:
        meta = read_log(path).meta
    except ValueError:  # a log cut short or damaged: made again
        return False
    effects = ";".join(format_effect(e) for e in parse_effects(spec.effects, robot)) if spec.effects else None
    variant = (json.dumps(spec.variant.as_dict(), separators=(",", ":"))
               if spec.variant is not None and not spec.variant.is_default else None)
    return (meta.get("generator") == str(GENERATOR_VERSION) and meta.get("seed") == str(spec.seed)
            and meta.get("targets") == str(spec.targets)
            and meta.get("effects") == effects and meta.get("world_variant") == variant)


def run_case(case: Case, root: Path, calibration: dict, reality=None) -> dict:
    from lab.gap.diagnose import diagnose
    from lab.gap.leg_plant import LegPlant

    plant = LegPlant()
    log = read_log(ensure_log(case, root, reality=reality))
    t = time.monotonic()
    d = diagnose(plant, log, read_log(root / "reference.csv"), calibration=calibration, target_name=case.name)
    r = d.result
    top = f"{r['candidates'][0]['effect']}:{r['candidates'][0]['site']}" if r["candidates"] else "none"
    named = [f"{e['effect']}:{e['site']}" for e in r["verdict"]["effects"]]
    return {"case": case.name, "effects": list(case.effects), "truth": list(case.truth), "top1": top,
            "top1_correct": bool(case.truth) and top == case.truth[0] if len(case.truth) == 1 else top in case.truth,
            "named": named, "named_params": [e["params"] for e in r["verdict"]["effects"]],
            "status": r["verdict"]["status"], "named_correct": sorted(named) == sorted(case.truth),
            "gap_before": r["gap_before"]["total"], "shrink": r["verdict"]["shrink"],
            "top1_shrink": r["candidates"][0]["shrink"] if r["candidates"] else None,
            "top1_shrink_above_floor": _above_floor(r),
            "seconds": time.monotonic() - t}


def _above_floor(r: dict) -> float | None:
    """Top-1 shrink counted against the gap the calibrated plant leaves on the reference."""
    floor = r["calibration"].get("reference_gap", {}).get("total", 0.0)
    b = r["gap_before"]["total"]
    if not r["candidates"] or b <= floor:
        return None
    return (b - r["candidates"][0]["gap_after"]["total"]) / (b - floor)


def calibration_for(root: Path, reality=None) -> dict:
    from lab.gap.diagnose import calibrate_on
    from lab.gap.leg_plant import LegPlant

    return calibrate_on(LegPlant(), read_log(ensure_reference(root, reality)), reference_name="reference")


def summarize(rows: list[dict], min_gap: float | None = None) -> dict:
    """Accuracy over the single-effect logs (link offsets excluded: unobservable on the block,
    docs/gap.md; reading offsets are in), and
    over the ones whose gap before is at least the diagnosis's own "something to explain"
    threshold (decided from the log, not from the truth); pairs likewise, all and visible."""
    from lab.gap.diagnose import MIN_GAP_QUANTA
    from hal.ax12 import RAD_PER_TICK

    min_gap = MIN_GAP_QUANTA * RAD_PER_TICK if min_gap is None else min_gap
    singles = [r for r in rows if len(r["truth"]) == 1 and r["truth"][0].split(":")[0] != "offset"]
    correct = [r for r in singles if r["top1_correct"]]
    visible = [r for r in singles if r["gap_before"] >= min_gap]
    pairs = [r for r in rows if len(r["truth"]) == 2]
    seen_pairs = [r for r in pairs if r["gap_before"] >= min_gap]
    return {
        "visible_single_logs": len(visible),
        "visible_top1_accuracy": sum(r["top1_correct"] for r in visible) / len(visible) if visible else None,
        "pairs": len(pairs),
        "pairs_top1_in_truth": sum(r["top1_correct"] for r in pairs),
        "pairs_named_exactly": sum(r["named_correct"] for r in pairs),
        "visible_pairs": len(seen_pairs),
        "visible_pairs_named_exactly": sum(r["named_correct"] for r in seen_pairs),
        "single_logs": len(singles),
        "top1_correct": len(correct),
        "top1_accuracy": len(correct) / len(singles) if singles else None,
        "shrink_when_correct_min": min((r["top1_shrink"] for r in correct), default=None),
        "shrink_when_correct_median": float(np.median([r["top1_shrink"] for r in correct])) if correct else None,
        "shrink_above_floor_when_correct_min": min((r["top1_shrink_above_floor"] for r in correct
                                                    if r["top1_shrink_above_floor"] is not None), default=None),
        "vanilla_status": next((r["status"] for r in rows if r["case"] == "vanilla"), None),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lab.gap.withheld")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--dir", default="/tmp/scarab-gap-withheld")
    ap.add_argument("--offset-cases", action="store_true",
                    help="only the offsets: both meanings, femur and tibia, both signs (8 logs), and vanilla")
    ap.add_argument("--json", required=True)
    ap.add_argument("--doc", metavar="MD", help="also rewrite the generated table of this markdown file (docs/gap.md)")
    a = ap.parse_args(argv)
    root = Path(a.dir)
    root.mkdir(parents=True, exist_ok=True)
    cases = [Case("vanilla", (), (), 1000)] + offset_cases(a.seed) if a.offset_cases else draw_cases(a.seed, a.draws, a.pairs)
    started, load0, t0 = time.strftime("%Y-%m-%d %H:%M", time.gmtime()), os.getloadavg()[0], time.monotonic()
    cal = calibration_for(root)
    rows = []
    for c in cases:
        rows.append(run_case(c, root, cal))
        r = rows[-1]
        print(f"{r['case']:22s} truth {','.join(r['truth']) or '-':34s} top1 {r['top1']:24s} "
              f"{'OK ' if r['top1_correct'] else '-- '} {r['status']:10s} shrink {r['shrink'] if r['shrink'] is None else round(r['shrink'], 2)} "
              f"gap {1000 * r['gap_before']:.2f} mrad {r['seconds']:.0f}s", file=sys.stderr, flush=True)
    from hal.ax12 import RAD_PER_TICK
    from lab.gap.diagnose import MIN_GAP_QUANTA

    out = {"schema": "scarab-gap-withheld/1", "seed": a.seed, "draws": a.draws, "pairs": a.pairs,
           "offset_cases": a.offset_cases, "min_gap": MIN_GAP_QUANTA * RAD_PER_TICK, "calibration": cal, "rows": rows,
           "summary": summarize(rows),
           "run": {"started_utc": started, "seconds": time.monotonic() - t0, "loadavg_start": load0,
                   "loadavg_end": os.getloadavg()[0]}}
    Path(a.json).write_text(json.dumps(out, indent=1, default=float))
    if a.doc:
        from lab.gap.withheld_report import render, write_doc

        write_doc(Path(a.doc), render(out))
    print(json.dumps(out["summary"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
