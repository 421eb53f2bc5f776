"""The diagnosis: replay, localise, fit every candidate effect, rank on held-out data, name.

Gap: per joint, the held-out replay RMSE with the plant's sensor quantisation noise taken out,
gap_j = sqrt(max(MSE_j - resolution^2 / 12, 0)) (a perfect simulator still differs from a
10-bit reading by that much, and no effect can explain it); total = sqrt(mean_j gap_j^2);
shrink = 1 - gap_after.total / gap_before.total. The plain RMSE is reported next to it.

Ranking: candidates by an information criterion on held-out MSE, AIC with an effective sample
size of one observation per held-out segment and joint (the residuals within a segment are far
from independent): score = n_eff * ln(MSE) + 2 k. Naming: an effect is named only if it shrinks
the held-out gap by at least MIN_SHRINK of a gap that is at least MIN_GAP_QUANTA sensor quanta,
and the runner-up (another effect or site) leaves at least CLEAR_RATIO times its remaining gap
(both above the floor the calibrated plant reaches on the reference, when there is one);
otherwise the verdict is `none` or `ambiguous` with the ranked contenders. Combinations are
greedy: with the best effect in, every other candidate is added and refitted jointly; the best
addition stays if it shrinks the remaining gap by MIN_SHRINK again; repeat up to MAX_EFFECTS.
A candidate the plant cannot replay (it raises for a parameter set, e.g. an unphysical one)
is refused: it leaves the ranking and is listed in `refused` with the plant's reason.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from lab.gap import checks
from lab.gap.fit import (SEARCH_ERRORS, Fitted, calibrate, fine_scan, grid_search, least_squares_fit, refusal,
                         replay_many, residuals, residuals_by_owner, zoom_search)
from lab.gap.localize import localize
from lab.gap.lockstep import side_by_side
from lab.gap.plant import Plant, nominal_calibration
from lab.gap.replay_memo import remembering
from lab.gap.segments import SEGMENT_LENGTH, make_segments, split, subsample
from lab.logio import JointLog

SCHEMA = "scarab-gap/1"
MIN_SHRINK = 0.30
MIN_GAP_QUANTA = 0.15  # RMS gap in sensor quanta below which there is nothing to explain
CLEAR_RATIO = 1.5
MAX_EFFECTS = 3
REFINE_TOP = 2  # candidates refined by least squares after the grids (the rest keep grid values)
LS_NFEV = 8
MAX_FIT_SEGMENTS = 48  # fit on at most this many segments (spread over the log)
MAX_HELD_SEGMENTS = 120
RIVALS = 3  # candidates tried in place of a combination's first effect
GRID_SEGMENTS = 24  # the grids only rank and start; least squares sees all fit segments
GREEDY_POOL = 6  # candidates (by single score) tried as additions to the combination


@dataclass
class Diagnosis:
    result: dict
    segments_held: list = field(default_factory=list)
    sim_before: list = field(default_factory=list)
    sim_after: list = field(default_factory=list)
    localization_table: dict = field(default_factory=dict)


def gap_of(r: np.ndarray, joints, resolution: float) -> dict:
    mse = np.mean(r * r, axis=0)
    floor = resolution ** 2 / 12.0
    gap = np.sqrt(np.maximum(mse - floor, 0.0))
    return {"per_joint": {j: float(g) for j, g in zip(joints, gap)},
            "total": float(np.sqrt(np.mean(gap ** 2))),
            "rmse_per_joint": {j: float(v) for j, v in zip(joints, np.sqrt(mse))}}


def _score(r: np.ndarray, n_eff: int, k: int) -> float:
    return n_eff * math.log(max(float(np.mean(r * r)), 1e-18)) + 2 * k


def _effects_json(effects) -> list[dict]:
    return [{"effect": s.effect, "site": s.site,
             "params": {p.name: float(v) for p, v in zip(s.params, vals)},
             "units": {p.name: p.unit for p in s.params}} for s, vals in effects]


def diagnose(plant: Plant, target: JointLog, reference: JointLog | None = None, *,
             segment_length: int = SEGMENT_LENGTH, progress: Callable[[float], None] | None = None,
             target_name: str = "TARGET", reference_name: str = "REF",
             calibration: dict | None = None) -> Diagnosis:
    """Diagnose `target`; with `reference`, calibrate on it first (or pass a `calibration`
    made earlier by `calibrate_on` for that reference, to reuse it across targets)."""
    t_start = time.monotonic()
    tick = progress or (lambda f: None)
    plant = remembering(plant)  # the search repeats some replays (lab/gap/replay_memo.py)
    resolution = float(getattr(plant, "resolution", 0.0) or 0.0)
    joints = tuple(plant.joints)
    target = checks.conform(target, joints, plant.period, target_name)
    warnings = checks.signal_warnings(target, resolution, target_name)
    plant_check = getattr(plant, "check_log", None)
    if plant_check:
        warnings += [f"{target_name}: {w}" for w in plant_check(target)]
    segs = make_segments(target, segment_length)
    checks.check_counts(len(segs), target_name, segment_length)
    fit_all, held_all = split(segs)
    fit_segs = subsample(fit_all, MAX_FIT_SEGMENTS)
    held = subsample(held_all, MAX_HELD_SEGMENTS)

    given = calibration
    calibration = nominal_calibration(plant)
    cal_info = {"reference": None, "params": dict(calibration)}
    if reference is not None:
        reference = checks.conform(reference, joints, plant.period, reference_name)
        warnings += checks.signal_warnings(reference, resolution, reference_name)
        warnings += checks.reference_warnings(target, reference)
        if plant_check:
            warnings += [f"{reference_name}: {w}" for w in plant_check(reference)]
        cal_info = dict(given) if given is not None else calibrate_on(
            plant, reference, segment_length, reference_name)
        calibration = cal_info["params"]
    tick(0.15)

    n_eff = len(held) * len(joints)
    sites = list(plant.effect_sites())
    sites_by_key = {s.key: s for s in sites}

    def held_res(effect_sets):
        return [residuals(s, held) for s in replay_many(plant, held, calibration, effect_sets)]

    sim_before_all = replay_many(plant, segs, calibration, [[]])[0]
    loc = localize(plant, segs, sim_before_all)
    r0 = held_res([[]])[0]
    before = gap_of(r0, joints, resolution)
    tick(0.25)

    # --- single candidates: grid on the fit part, least squares for the most promising ---
    coarse = subsample(fit_segs, GRID_SEGMENTS)
    grid = grid_search(plant, coarse, calibration, [], sites)
    tick(0.4)
    grid = zoom_search(plant, coarse, calibration, [], grid, sites)
    order = np.argsort([g.fit_sse for g in grid])  # which candidates are refined: by SSE
    fitted: list[Fitted] = list(grid)

    def refine(i):
        def fit(pl):
            g = fine_scan(pl, fit_segs, calibration, [], grid[i], sites[i])
            return least_squares_fit(pl, fit_segs, calibration, [], [sites[i]], g.effects[0][1], max_nfev=LS_NFEV)
        return _or_refused(fit, grid[i])

    refine_top = [int(i) for i in order if not grid[i].refused][:REFINE_TOP]
    for i, f in zip(refine_top, side_by_side(plant, [refine(i) for i in refine_top])):
        fitted[i] = f
    tick(0.7)
    live = [i for i, f in enumerate(fitted) if not f.refused]
    held_r, why = residuals_by_owner(plant, held, calibration, [fitted[i].effects for i in live], live)
    for i, w in why.items():
        fitted[i] = replace(fitted[i], refused=w)
    refused = [{"effect": sites[i].effect, "site": sites[i].site, "stage": "single", "reason": f.refused}
               for i, f in enumerate(fitted) if f.refused]
    candidates = []
    for i, r in zip(live, held_r):
        site, f = sites[i], fitted[i]
        if f.refused:
            continue
        after = gap_of(r, joints, resolution)
        candidates.append({
            "effect": site.effect, "site": site.site,
            "params": {p.name: float(v) for p, v in zip(site.params, f.effects[0][1])},
            "units": {p.name: p.unit for p in site.params},
            "gap_after": after,
            "shrink": _shrink(before, after),
            "score": _score(r, n_eff, len(site.params)),
            "fit_sse": f.fit_sse,
            "_fitted": f,
        })
    candidates.sort(key=lambda c: c["score"])
    tick(0.75)

    # --- greedy combination from the best single candidate ---
    min_gap = MIN_GAP_QUANTA * resolution
    floor = cal_info.get("reference_gap", {}).get("total", 0.0)  # what the plant reaches on the reference
    chosen = candidates[0]["_fitted"].effects if candidates else []
    chosen_after = candidates[0]["gap_after"] if candidates else before
    steps = []
    if candidates and _significant(before, chosen_after, min_gap):
        steps.append({"effects": _effects_json(chosen), "gap_after": chosen_after,
                      "shrink": _shrink(before, chosen_after)})
        while len(chosen) < MAX_EFFECTS and _excess(chosen_after, floor) >= min_gap:
            taken = {s.key for s, _ in chosen}
            pool = [sites_by_key[f"{c['effect']}:{c['site']}"] for c in candidates[:GREEDY_POOL + len(chosen)]]
            rest = [s for s in pool if s.key not in taken]
            if not rest:
                break
            g2 = grid_search(plant, subsample(fit_segs, GRID_SEGMENTS), calibration, chosen, rest)
            refused += [{"effect": s.effect, "site": s.site, "stage": f"added to {'+'.join(sorted(taken))}",
                         "reason": g.refused} for s, g in zip(rest, g2) if g.refused]
            top = [i for i in np.argsort([g.fit_sse for g in g2]) if not g2[i].refused][:1]
            best_combo, best_r = None, None
            for i in top:
                x0 = [v for _, vals in g2[i].effects for v in vals]
                try:
                    combo = least_squares_fit(plant, fit_segs, calibration, [], [s for s, _ in g2[i].effects], x0,
                                              max_nfev=LS_NFEV)
                    r = held_res([combo.effects])[0]
                except SEARCH_ERRORS as exc:
                    refused.append({"effect": rest[i].effect, "site": rest[i].site,
                                    "stage": f"added to {'+'.join(sorted(taken))}", "reason": refusal(exc)})
                    continue
                if best_r is None or np.mean(r * r) < np.mean(best_r * best_r):
                    best_combo, best_r = combo, r
            if best_combo is None:
                break
            after = gap_of(best_r, joints, resolution)
            if not _significant(chosen_after, after, min_gap):
                break
            chosen, chosen_after = best_combo.effects, after
            steps.append({"effects": _effects_json(chosen), "gap_after": after, "shrink": _shrink(before, after)})
    tick(0.85)

    # A combination's first effect is contested only by a rival that does as well in its
    # place (the others kept, refitted jointly), not by one that explains part of the same gap.
    rival_gaps = {}
    if len(chosen) >= 2:
        keys = {s.key for s, _ in chosen}
        rivals = [c for c in candidates[1:1 + RIVALS] if f"{c['effect']}:{c['site']}" not in keys]

        def swap(c):
            start = c["_fitted"].effects + chosen[1:]
            x0 = [v for _, vals in start for v in vals]
            return lambda pl: least_squares_fit(pl, fit_segs, calibration, [], [s for s, _ in start], x0,
                                                max_nfev=LS_NFEV)

        swaps = side_by_side(plant, [_or_refused(swap(c), c["_fitted"]) for c in rivals])
        live = [i for i, f in enumerate(swaps) if not f.refused]
        held_r, why = residuals_by_owner(plant, held, calibration, [swaps[i].effects for i in live], live)
        for i, r in zip(live, held_r):
            if r is not None:
                rival_gaps[f"{rivals[i]['effect']}:{rivals[i]['site']}"] = gap_of(r, joints, resolution)
        refused += [{"effect": rivals[i]["effect"], "site": rivals[i]["site"], "stage": "in place of the first effect",
                     "reason": swaps[i].refused or why[i]} for i in range(len(rivals)) if swaps[i].refused or i in why]
    tick(0.9)

    verdict = _verdict(before, candidates, chosen, chosen_after, steps, min_gap, warnings, floor, rival_gaps)
    if floor and before["total"] > floor:
        # the part of the gap the calibrated plant cannot remove even on the reference is no effect's
        verdict["shrink_above_reference_floor"] = (before["total"] - verdict["gap_after"]["total"]) / (before["total"] - floor)
    elapsed = time.monotonic() - t_start
    for c in candidates:
        c.pop("_fitted")
    result = {
        "schema": SCHEMA,
        "plant": plant.name,
        "plant_description": getattr(plant, "describe", lambda: plant.name)(),
        "target": target_name,
        "calibration": cal_info,
        "segments": {"length_rows": segment_length, "total": len(segs), "fit": len(fit_all), "held_out": len(held_all),
                     "fit_used": len(fit_segs), "held_out_used": len(held)},
        "resolution_rad": resolution,
        "gap_before": before,
        "localization": _localization_rows(loc),
        "lag": {j: l for j, l in zip(joints, loc["lag"])},
        "candidates": candidates,
        "refused": refused,
        "combination_steps": steps,
        "verdict": verdict,
        "warnings": warnings,
        "elapsed_s": elapsed,
    }
    final = verdict["effects_fitted"] if verdict["effects"] else []
    sims = replay_many(plant, held, calibration, [[], final])
    tick(1.0)
    verdict.pop("effects_fitted")
    return Diagnosis(result, held, sims[0], sims[1], loc)


def _or_refused(fit: Callable[[Plant], Fitted], fallback: Fitted) -> Callable[[Plant], Fitted]:
    """fit, or `fallback` refused with the reason if the plant cannot replay a set it tries."""
    def guarded(pl: Plant) -> Fitted:
        try:
            return fit(pl)
        except SEARCH_ERRORS as exc:
            return replace(fallback, refused=refusal(exc))
    return guarded


def calibrate_on(plant: Plant, reference: JointLog, segment_length: int = SEGMENT_LENGTH,
                 reference_name: str = "REF") -> dict:
    """Calibration of the plant on a reference log (already conformed to the plant's joints):
    {"reference", "params", "reference_gap"}."""
    resolution = float(getattr(plant, "resolution", 0.0) or 0.0)
    ref_segs = make_segments(reference, segment_length)
    checks.check_counts(len(ref_segs), reference_name, segment_length)
    ref_fit = subsample(ref_segs, MAX_FIT_SEGMENTS)
    params, _ = calibrate(plant, ref_fit)
    r_ref = residuals(replay_many(plant, ref_fit, params, [[]])[0], ref_fit)
    return {"reference": reference_name, "params": params,
            "reference_gap": gap_of(r_ref, tuple(plant.joints), resolution)}


def _shrink(before: dict, after: dict) -> float | None:
    return None if before["total"] <= 0 else 1.0 - after["total"] / before["total"]


def _significant(before: dict, after: dict, min_gap: float) -> bool:
    return before["total"] >= min_gap and after["total"] <= (1 - MIN_SHRINK) * before["total"]


def _excess(gap: dict, floor: float) -> float:
    return math.sqrt(max(gap["total"] ** 2 - floor ** 2, 0.0))


def _verdict(before, candidates, chosen, chosen_after, steps, min_gap, warnings, floor=0.0,
             rival_gaps=None) -> dict:
    none = {"status": "none", "effects": [], "effects_fitted": [], "gap_after": before, "shrink": 0.0}
    if not candidates or not steps:
        why = ("the replay already matches within the sensor's resolution" if before["total"] < min_gap
               else f"no candidate shrinks the held-out gap by {100 * MIN_SHRINK:.0f} %")
        return {**none, "reason": why}
    best = candidates[0]
    chosen_keys = {s.key for s, _ in chosen}
    # contenders: other single candidates, not part of the chosen combination, nearly as good
    if len(chosen) >= 2:  # rivals judged in the combination (rival_gaps), against its gap
        rival_gaps = rival_gaps or {}
        rivals = [c for c in candidates[1:] if (k := f"{c['effect']}:{c['site']}") in rival_gaps
                  and _excess(rival_gaps[k], floor) < CLEAR_RATIO * _excess(chosen_after, floor)]
    else:
        rivals = [c for c in candidates[1:] if f"{c['effect']}:{c['site']}" not in chosen_keys
                  and _excess(c["gap_after"], floor) < CLEAR_RATIO * _excess(best["gap_after"], floor)
                  and _significant(before, c["gap_after"], min_gap)]
    if rivals:
        ranked = [{"effect": c["effect"], "site": c["site"], "params": c["params"],
                   "shrink": c["shrink"]} for c in [best] + rivals[:3]]
        return {**none, "status": "ambiguous", "ambiguous": ranked,
                "reason": f"{best['effect']}:{best['site']} does not clearly beat "
                          f"{', '.join(c['effect'] + ':' + c['site'] for c in rivals[:3])}"}
    out = {"status": "named", "effects": _effects_json(chosen), "effects_fitted": chosen,
           "gap_after": chosen_after, "shrink": _shrink(before, chosen_after)}
    if warnings:
        out["status"] = "named_with_warnings"
        out["reason"] = "the input has warnings (see warnings); treat the verdict with care"
    return out


def _localization_rows(loc: dict) -> list[dict]:
    rows = [{"regime": "all", "share": 1.0, "rmse": dict(zip(loc["joints"], loc["rmse"]))}]
    for reg in loc["regimes"]:
        rows.append({"regime": reg["regime"], "share": dict(zip(loc["joints"], reg["share"])),
                     "rmse": dict(zip(loc["joints"], reg["rmse"]))})
    return rows
