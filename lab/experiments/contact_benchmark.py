"""`scarab experiment contact-benchmark`: every contact estimator on the same scenarios.

`run_benchmark(plan, kinds)` trains (or reuses) each estimator on vanilla data only
(`cb_models`), runs the seed's block trials T1-T6, tripod walks over flat, steps and rough
terrain, and rough walks with each Table 3 leg modification (vanilla and, for estimators that
adapt, adapted after a warm-up walk, and changed: the leg modified after a warm-up walk on the
unmodified leg, scored from the first swing after the change, without and with one-tick reading
spikes), scores them (`cb_metrics`) and returns the
`scarab-contact-benchmark/1` document with the issue's must-show table (`must_show`). Scenarios,
metrics and every JSON field are described where the report renders them
(`cb_report.SCENARIOS_AND_SCHEMA`, in docs/contact-benchmark.md); the protocol's decisions and
the verdict: docs/design/contact-benchmark.md.
"""
from __future__ import annotations

import os
import platform
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from lab import datasets as ds
from lab.experiments import cb_metrics
from lab.experiments.cb_metrics import Scored, summarize, trial_outcome
from lab.experiments.cb_models import KINDS, Candidate, adaptation_updates, prepare_candidates
from lab.experiments.cb_walk import Spikes, commanded_push, scored_walk
from lab.experiments.context import Context
from lab.experiments.replay import replay
from gait.kinematics import robot_kinematics
from gait.robot import LEG_NAMES
from hal.emulator.effects import parse_effect

SCHEMA = "scarab-contact-benchmark/1"
FREE_RUN_HORIZON = 100  # ticks: about one swing


@dataclass(frozen=True)
class Plan:
    name: str
    profile: str  # dataset sizes (lab.experiments.context profiles)
    trials: tuple[str, ...]
    terrains: tuple[tuple[str, tuple[int, ...]], ...]  # (terrain, seeds)
    modifications: tuple[str, ...]  # Table 3 names
    mod_seeds: tuple[int, ...]  # rough terrain seeds of the modification walks
    walk_distance: float
    warmup_distance: float
    warmup_seed: int
    free_rows: int  # rows of free motion for the free-run cRMSE
    air_swings: int
    oe_max_nfev: int
    # the spike case: one-tick reading spikes per leg-tick, and their size in AX-12 ticks (a few
    # to a few tens: the potentiometer's noise to a bus glitch)
    spike_rate: float = 0.01
    spike_ticks: tuple[int, int] = (2, 40)


PLANS = {
    "full": Plan("full", "full", tuple(t[0] for t in ds.TRIALS), (("flat", (0,)), ("steps", (0,)), ("rough", (1, 2))),
                 # two rough seeds per modification, as the rough scenario: ~200 touchdowns, so the
                 # 99 % recall verdict does not hang on one touchdown (docs/design/contact-benchmark.md)
                 tuple(d.name for d in ds.TABLE3[1:]), (1, 2), 1.0, 0.6, 7, 6000, 60, 60),
    "quick": Plan("quick", "tiny", ("T1", "T4"), (("rough", (1,)),), ("weight(t)",), (1,), 0.4, 0.3, 7, 1500, 16, 15),
}


def scenario_list(plan: Plan) -> list[dict]:
    out = [{"id": "trials", "group": "trials", "title": f"seed 5.9 trials {', '.join(plan.trials)} on the block",
            "terrain": None, "seeds": [], "effects": [], "free_motion": plan.trials[0]}]
    for terrain, seeds in plan.terrains:
        out.append({"id": terrain, "group": "terrain", "title": f"tripod, triangle swings, {terrain}",
                    "terrain": terrain, "seeds": list(seeds), "effects": [], "free_motion": "vanilla (test half)"})
    effects = {d.name: d.effects for d in ds.TABLE3}
    for m in plan.modifications:
        out.append({"id": f"mod:{m}", "group": "modification", "title": f"{m}, tripod, triangle swings, rough",
                    "terrain": "rough", "seeds": list(plan.mod_seeds), "effects": list(effects[m]),
                    "free_motion": m})
    return out


def _walk_units(plan: Plan, cands: dict[str, Candidate]) -> float:
    """Walking metres the run will simulate (the progress measure; trials count 0.1 m each)."""
    n = len(cands)
    metres = n * sum(len(s) for _, s in plan.terrains) * plan.walk_distance
    metres += n * len(plan.modifications) * len(plan.mod_seeds) * plan.walk_distance
    adapting = sum(c.adapts for c in cands.values())
    metres += adapting * len(plan.modifications) * (plan.warmup_distance + len(plan.mod_seeds) * plan.walk_distance)
    # changed, without and with spikes: a warm-up on the unmodified leg before each scored walk
    metres += adapting * len(plan.modifications) * 2 * len(plan.mod_seeds) * (plan.warmup_distance + plan.walk_distance)
    return metres + 0.1 * n * len(plan.trials)


class _Meter:
    def __init__(self, total: float, progress: Callable[[float], None] | None):
        self.total, self.done, self.progress = max(total, 1e-9), 0.0, progress

    def add(self, units: float) -> None:
        self.done += units
        if self.progress:
            self.progress(min(self.done / self.total, 1.0))


def _result_row(scenario: str, kind: str, variant: str, swings: list[Scored], **extra) -> dict:
    return {"scenario": scenario, "estimator": kind, "variant": variant, "status": "ok", **summarize(swings), **extra}


def _na_row(scenario: str, kind: str, variant: str) -> dict:
    return {"scenario": scenario, "estimator": kind, "variant": variant, "status": "n/a"}


def run_benchmark(plan: Plan, kinds: list[str], *, cache: str | Path | None = None, model_dir: str | Path | None = None,
                  say: Callable[[str], None] | None = None,
                  progress: Callable[[float], None] | None = None, world=None) -> dict:
    """The whole benchmark; returns the scarab-contact-benchmark/1 document (writes only the
    dataset cache and the model directory). `world`: a test reality (`.robot`, `.variant`):
    every dataset, trial and walk is made in it, the estimators are trained on its vanilla leg
    only and the controller is told our robot description, as a user's would be."""
    say = say or (lambda m: print(m, file=sys.stderr, flush=True))
    unknown = [k for k in kinds if k not in KINDS]
    if unknown or not kinds:
        raise ValueError(f"estimators must be among {', '.join(KINDS)}; got {', '.join(unknown) or 'none'}")
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    ctx = Context.create(plan.profile, cache=cache, jobs=1, say=say, world=world)
    robot = ctx.robot
    mods = list(plan.modifications)
    ctx.prepare(["vanilla", *mods, *plan.trials])
    vanilla_train, vanilla_test = ctx.split("vanilla")
    model_root = Path(model_dir) if model_dir else Path(ctx.cache.root) / "contact-benchmark-models"
    cands = prepare_candidates(list(dict.fromkeys(kinds)), robot, vanilla_train, model_root,
                               relu_max_iter=ctx.profile.relu_max_iter, air_swings=plan.air_swings,
                               oe_max_nfev=plan.oe_max_nfev, say=say, world=world)
    meter = _Meter(_walk_units(plan, cands), progress)
    free_logs = {"vanilla": vanilla_test.take(slice(0, plan.free_rows)), plan.trials[0]: ctx.log(plan.trials[0])}
    for m in mods:
        free_logs[m] = ctx.log(m).take(slice(0, plan.free_rows))
    timing = {k: [] for k in cands}  # per walk: (calls, seconds)
    results: list[dict] = []

    def crmse_of(c: Candidate, free: str, estimator=None):
        return c.free_run_crmse(free_logs[free], FREE_RUN_HORIZON, estimator)

    def walks(est, kind, terrain, seeds, effects):
        swings, info = [], []
        for seed in seeds:
            w = scored_walk(robot, est, terrain=terrain, seed=seed, distance=plan.walk_distance, effects=effects,
                            world=world)
            swings += w.swings
            info.append({"seed": seed, "distance_m": round(w.distance_m, 3), "fell": w.fell,
                         "walk_seconds": round(w.walk_seconds, 2)})
            timing[kind].append((w.update_calls, w.update_seconds))
            meter.add(plan.walk_distance)
        calls = sum(timing[kind][-i][0] for i in range(1, len(seeds) + 1))
        secs = sum(timing[kind][-i][1] for i in range(1, len(seeds) + 1))
        return swings, {"walks": info, "fell": any(i["fell"] for i in info),
                        "prediction_us_per_leg": 1e6 * secs / calls if calls else None}

    def changed_walks(c: Candidate, kind: str, effects, spikes: Spikes | None):
        """The sudden change: per terrain seed, a fresh adapting estimator walks the warm-up on the
        unmodified leg (its adaptation and own levels settle on it), then every leg is modified
        and the walk is scored from its first swing (Scored.index: 1 = the first after the change)."""
        swings, info, est = [], [], None
        fed = {"injected": 0, "during_descent": 0}
        for seed in plan.mod_seeds:
            est = c.make(adapt=True)
            scored_walk(robot, est, terrain="rough", seed=plan.warmup_seed, distance=plan.warmup_distance, world=world)
            meter.add(plan.warmup_distance)
            sp = None if spikes is None else Spikes(spikes.rate, spikes.lo, spikes.hi, seed)
            w = scored_walk(robot, est, terrain="rough", seed=seed, distance=plan.walk_distance, effects=effects,
                            spikes=sp, world=world)
            swings += w.swings
            info.append({"seed": seed, "distance_m": round(w.distance_m, 3), "fell": w.fell,
                         "walk_seconds": round(w.walk_seconds, 2)})
            timing[kind].append((w.update_calls, w.update_seconds))
            meter.add(plan.walk_distance)
            if w.spikes:
                for k in fed:
                    fed[k] += w.spikes[k]
        n = len(plan.mod_seeds)
        calls, secs = sum(t[0] for t in timing[kind][-n:]), sum(t[1] for t in timing[kind][-n:])
        extra = {"walks": info, "fell": any(i["fell"] for i in info),
                 "prediction_us_per_leg": 1e6 * secs / calls if calls else None,
                 "warmup": {"distance_m": plan.warmup_distance, "seed": plan.warmup_seed, "effects": []},
                 "after_change": cb_metrics.by_swing_after_change(swings)}
        if spikes is not None:
            extra["spikes"] = {"rate_per_leg_tick": spikes.rate, "ticks": [spikes.lo, spikes.hi], **fed}
        return swings, extra, est

    # --- T1-T6 on the block -----------------------------------------------------------------------
    kin_lf = robot_kinematics(robot)[LEG_NAMES.index("LF")]
    for kind, c in cands.items():
        say(f"trials {', '.join(plan.trials)}: {c.label}")
        swings, detail = [], {}
        for t in plan.trials:
            log = ctx.log(t)
            r = replay(c.make(), log, "LF")
            out = trial_outcome(r.flag, log.contact)
            push = None if out.latency is None else commanded_push(log.set, kin_lf, out.ground_tick,
                                                                   out.ground_tick + out.latency)
            swings.append(Scored(out, push))
            flags = np.flatnonzero(r.flag)
            detail[t] = {"kind": out.kind, "latency": out.latency, "first_contact_row": out.ground_tick,
                         "first_flag_row": int(flags[0]) if len(flags) else None,
                         "push_mm": None if push is None else round(1000 * push, 2)}
            meter.add(0.1)
        results.append(_result_row("trials", kind, "vanilla", swings, trials=detail,
                                   free_run_crmse=crmse_of(c, plan.trials[0])))

    # --- walking: terrains ------------------------------------------------------------------------
    for terrain, seeds in plan.terrains:
        for kind, c in cands.items():
            say(f"walk {terrain} (seeds {', '.join(map(str, seeds))}, {plan.walk_distance:g} m each): {c.label}")
            swings, extra = walks(c.make(), kind, terrain, seeds, ())
            results.append(_result_row(terrain, kind, "vanilla", swings, free_run_crmse=crmse_of(c, "vanilla"), **extra))
            _say_row(say, results[-1])

    # --- walking: Table 3 modifications, vanilla-trained and adapted -----------------------------
    effects_of = {d.name: tuple(parse_effect(e, robot) for e in d.effects) for d in ds.TABLE3}
    for m in mods:
        sid, eff = f"mod:{m}", effects_of[m]
        for kind, c in cands.items():
            say(f"walk rough with {m} (every leg): {c.label}")
            swings, extra = walks(c.make(adapt=False), kind, "rough", plan.mod_seeds, eff)
            results.append(_result_row(sid, kind, "vanilla", swings, free_run_crmse=crmse_of(c, m), **extra))
            _say_row(say, results[-1])
            if not c.adapts:
                results.append(_na_row(sid, kind, "adapted"))
                continue
            est = c.make(adapt=True)
            say(f"  warm-up {plan.warmup_distance:g} m (rough, seed {plan.warmup_seed}) with adaptation on")
            warm = scored_walk(robot, est, terrain="rough", seed=plan.warmup_seed, distance=plan.warmup_distance,
                               effects=eff, world=world)
            meter.add(plan.warmup_distance)
            after_warmup = adaptation_updates(est)
            swings, extra = walks(est, kind, "rough", plan.mod_seeds, eff)
            results.append(_result_row(sid, kind, "adapted", swings, free_run_crmse=crmse_of(c, m, est),
                                       warmup={"distance_m": round(warm.distance_m, 3), "fell": warm.fell,
                                               "seed": plan.warmup_seed},
                                       adaptation_updates={"after_warmup": after_warmup, "at_end": adaptation_updates(est)},
                                       **extra))
            _say_row(say, results[-1])
            for variant, spikes in (("changed", None), ("spikes", Spikes(plan.spike_rate, *plan.spike_ticks))):
                say(f"  {variant}: warm-up {plan.warmup_distance:g} m on the unmodified leg, then {m}"
                    + ("" if spikes is None else f", one-tick reading spikes ({plan.spike_rate:g} per leg-tick, "
                                                 f"{plan.spike_ticks[0]}-{plan.spike_ticks[1]} ticks)"))
                swings, extra, est = changed_walks(c, kind, eff, spikes)
                results.append(_result_row(sid, kind, variant, swings, free_run_crmse=crmse_of(c, m, est), **extra))
                _say_row(say, results[-1])

    estimators = {}
    for kind, c in cands.items():
        per_walk = [1e6 * s / n for n, s in timing[kind] if n]
        calls, secs = sum(n for n, _ in timing[kind]), sum(s for _, s in timing[kind])
        estimators[kind] = {"label": c.label, "adapts": c.adapts, **c.info, "prediction_us_per_leg": {
            "mean": 1e6 * secs / calls if calls else None,
            "median_of_walks": float(np.median(per_walk)) if per_walk else None,
            "walks": len(per_walk), "calls": calls}}
    doc = {
        "schema": SCHEMA,
        "quick": plan.name == "quick",
        "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "wall_seconds": round(time.perf_counter() - t0, 1),
        "machine": {"cpus": os.cpu_count(), "load_avg_start": [round(v, 2) for v in load0],
                    "load_avg_end": [round(v, 2) for v in os.getloadavg()], "python": platform.python_version(),
                    "platform": platform.platform()},
        "config": {"plan": plan.name, "dataset_profile": plan.profile, "walk_distance_m": plan.walk_distance,
                   "first_swings_after_change": cb_metrics.FIRST_SWINGS, "spike_rate_per_leg_tick": plan.spike_rate,
                   "spike_ticks": list(plan.spike_ticks),
                   "warmup_distance_m": plan.warmup_distance, "warmup_seed": plan.warmup_seed,
                   "gait": "tripod", "swing": "triangle", "mode": "adaptive",
                   "free_run_horizon_ticks": FREE_RUN_HORIZON, "free_run_rows": plan.free_rows,
                   "within_ticks": cb_metrics.WITHIN_TICKS, "late_push_mm": 1000 * cb_metrics.LATE_PUSH_M,
                   "modified_legs": "all six", "train_leg": "LF"},
        "estimators": estimators,
        "scenarios": scenario_list(plan),
        "results": results,
    }
    doc["must_show"] = must_show(doc)
    return doc


def _say_row(say, r: dict) -> None:
    rec = r["recall"]
    say(f"  {r['estimator']} ({r['variant']}): {r['touchdowns']} touchdowns, recall "
        f"{'n/a' if rec is None else f'{100 * rec:.1f} %'}, {r['premature']} premature in {r['swings']} swings, "
        f"median latency {r['latency_ticks']['median']}, late >5 mm {r['late_5mm']}"
        + (" FELL" if r.get("fell") else ""))


def must_show(doc: dict) -> dict:
    """The issue's must-show table: on each modification (rough, tripod, triangle), ours (oe,
    both variants) against the seed's linear regressor, from the same run's results."""
    rows = []
    for r in doc["results"]:
        if not r["scenario"].startswith("mod:") or r["estimator"] not in ("oe", "linear") or r["status"] != "ok":
            continue
        if r["variant"] not in ("vanilla", "adapted"):
            continue  # the sudden change has its own verdict (sudden_change)
        rows.append({"scenario": r["scenario"], "estimator": r["estimator"], "variant": r["variant"],
                     "recall": r["recall"], "premature_per_100_swings": r["premature_per_100_swings"],
                     "median_latency": r["latency_ticks"]["median"], "fell": r.get("fell"),
                     "meets": cb_metrics.meets_must_show(r)})
    summary: dict = {}
    for row in rows:
        key = f"{row['estimator']} ({row['variant']})"
        s = summary.setdefault(key, {"modifications": 0, "meeting_all": 0, "meets_all_on": []})
        s["modifications"] += 1
        if row["meets"]["all"]:
            s["meeting_all"] += 1
            s["meets_all_on"].append(row["scenario"][4:])
    oe_ok = [s["meeting_all"] == s["modifications"] for k, s in summary.items() if k.startswith("oe")]
    lin = summary.get("linear (vanilla)")
    holds, holds_on, fails_on = None, [], []
    if oe_ok and lin:
        holds = any(oe_ok) and lin["meeting_all"] == 0
        ours = {m for k, s in summary.items() if k.startswith("oe") for m in s["meets_all_on"]}
        for m in dict.fromkeys(r["scenario"][4:] for r in rows):
            (holds_on if m in ours and m not in lin["meets_all_on"] else fails_on).append(m)
    return {"criteria": {"min_recall": cb_metrics.MIN_RECALL, "max_premature_per_100_swings": cb_metrics.MAX_PREMATURE_PER_100,
                         "max_median_latency_ticks": cb_metrics.MAX_MEDIAN_LATENCY},
            "rows": rows, "summary": summary, "holds": holds,
            "holds_means": "an oe variant meets all three criteria on every modification and the linear "
                           "regressor on none, in this run",
            "holds_on": holds_on, "fails_on": fails_on, "sudden_change": sudden_change(doc)}


def sudden_change(doc: dict) -> dict:
    """Issue 16's criteria after a sudden change: on each modification, oe with adaptation,
    counted from the first swing after the change (no warm-up on the modified leg), without and
    with one-tick reading spikes; the first five swings of each leg and the later ones apart."""
    rows = []
    for r in doc["results"]:
        if not r["scenario"].startswith("mod:") or r["variant"] not in ("changed", "spikes") or r["status"] != "ok":
            continue
        part = {}
        for key, m in (r.get("after_change") or {}).items():
            if isinstance(m, dict):
                part[key] = {"swings": m["swings"], "recall": m["recall"], "premature": m["premature"],
                             "premature_per_100_swings": m["premature_per_100_swings"],
                             "median_latency": m["latency_ticks"]["median"], "meets": cb_metrics.meets_must_show(m)}
        rows.append({"scenario": r["scenario"], "estimator": r["estimator"], "variant": r["variant"],
                     "swings": r.get("swings"), "recall": r["recall"], "premature": r.get("premature"),
                     "premature_per_100_swings": r["premature_per_100_swings"],
                     "median_latency": r["latency_ticks"]["median"], "past_nominal": r.get("past_nominal"),
                     "spikes": r.get("spikes"), "fell": r.get("fell"), "meets": cb_metrics.meets_must_show(r), **part})
    meets = [row for row in rows if row["meets"]["all"]]
    return {"means": "oe with adaptation meets recall, premature and median latency on every modification "
                     "from the first swing after the change, without and with one-tick reading spikes",
            "rows": rows, "holds": (len(meets) == len(rows)) if rows else None,
            "holds_on": [f"{r['scenario'][4:]} ({r['variant']})" for r in meets],
            "fails_on": [f"{r['scenario'][4:]} ({r['variant']})" for r in rows if not r["meets"]["all"]]}
