"""The diagnosis: replay, localise, fit every candidate effect, rank on held-out data, name.

Gap: per joint, the held-out replay RMSE with the plant's sensor quantisation noise and the
reading's own noise taken out, gap_j = sqrt(max(MSE_j - resolution^2 / 12 - sigma_j^2, 0)) (a
perfect simulator still differs from a noisy 10-bit reading by that much, and no effect can
explain it; sigma_j is measured on the reference where the joint rests, lab/gap/reading_noise.py,
and 0 without a reference); total = sqrt(mean_j gap_j^2);
shrink = 1 - gap_after.total / gap_before.total. The plain RMSE is reported next to it.

Ranking: candidates by an information criterion on held-out MSE, AIC with an effective sample
size of one observation per held-out segment and joint (the residuals within a segment are far
from independent): score = n_eff * ln(MSE) + 2 k. Naming: an effect is named only if it shrinks
the held-out gap by at least MIN_SHRINK of a gap that is at least MIN_GAP_QUANTA sensor quanta,
and the runner-up (another effect or site) leaves at least CLEAR_RATIO times its remaining gap
(both above the floor the calibrated plant reaches on the reference, when there is one);
otherwise the verdict is `none` or `ambiguous` with the ranked contenders, or `unexplained`
when the gap is at least UNEXPLAINED_GAP x the "something to explain" gap above the reference
floor and the best the vocabulary does explains less than EXPLAINED_SHARE of that part: then
the verdict says where the residual sits and what it goes with (lab/gap/residual_structure.py).
Combinations are greedy: with the best effect in, the best candidates by score and, for every
joint still open, those that shrank that joint most are tried as additions, refitted jointly
(the grid's three best by the whole error and, per open joint, the best for that joint); the
best addition stays if it shrinks the remaining gap above the reference floor by MIN_SHRINK
again; repeat up to MAX_EFFECTS. Spikes (lab/gap/outliers.py) are masked out of every gap and
fit. Whatever fails inside one candidate's search (a plant that raises for a parameter set,
e.g. an unphysical one, or a non-finite replay) refuses that candidate: it leaves the ranking
and is listed in `refused` with the reason. Rules and measurements: docs/gap.md, docs/design/gap-verdict.md.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from lab.gap import checks
from lab.gap.checks import GapInputError
from lab.gap.fit import (SEARCH_ERRORS, Fitted, calibrate, fine_scan, grid_search, least_squares_fit, play_fit,
                         refusal, replay_many, residuals, residuals_by_owner, valid_mask, zoom_search)
from lab.gap.ladder import ladder_calibration
from lab.gap.localize import localize
from lab.gap.lockstep import side_by_side
from lab.gap.outliers import find_spikes, masked_segments, repaired
from lab.gap.outliers import summary as outlier_summary
from lab.gap.outliers import warning as spike_warning
from lab.gap.residual_structure import describe, features_of, structure
from lab.gap.plant import Plant, nominal_calibration
from lab.gap.reading_noise import noise_variance, reading_noise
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
PLAY_SEGMENTS = 24  # a play is searched on at most this many fit segments: where its joint's load reverses most
GREEDY_POOL = 6  # candidates (by single score) tried as additions to the combination
GRID_BEST_REFINED = 3  # of them, the best by the grid's whole SSE refined by least squares
PER_JOINT_POOL = 2  # and per joint still open, the candidates that shrank its gap most
UNEXPLAINED_GAP = 2.0  # times MIN_GAP_QUANTA above the reference floor: a gap a verdict must account for
EXPLAINED_SHARE = 0.5  # ... and the best the vocabulary does must explain this share of it, else `unexplained`
NOT_FINITE = "its held-out replay is not finite"


@dataclass
class Diagnosis:
    result: dict
    segments_held: list = field(default_factory=list)
    sim_before: list = field(default_factory=list)
    sim_after: list = field(default_factory=list)
    localization_table: dict = field(default_factory=dict)


def gap_of(r: np.ndarray, joints, resolution: float, valid: np.ndarray | None = None,
           noise: dict | None = None) -> dict:
    """Gap per joint and total of residuals r (rows, J); with `valid`, over the valid readings
    only (r is 0 at the others: lab/gap/fit.py `residuals`); `noise`, the reading's noise record
    (lab/gap/reading_noise.py), taken out with the quantisation."""
    if valid is None:
        mse = np.mean(r * r, axis=0)
    else:
        mse = np.sum(r * r, axis=0) / np.maximum(valid.sum(axis=0), 1)
    floor = resolution ** 2 / 12.0 + noise_variance(noise, joints)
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
    made earlier by `calibrate_on` for that reference, to reuse it across targets).
    Raises GapInputError (one line) for input it cannot diagnose; whatever else goes wrong
    inside one candidate's search refuses that candidate (result["refused"])."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # non-finite replays are checked
        return _diagnose(plant, target, reference, segment_length, progress, target_name, reference_name,
                         calibration)


def _diagnose(plant, target, reference, segment_length, progress, target_name, reference_name,
              calibration) -> Diagnosis:
    t_start = time.monotonic()
    tick = progress or (lambda f: None)
    plant = remembering(plant)  # the search repeats some replays (lab/gap/replay_memo.py)
    resolution = float(getattr(plant, "resolution", 0.0) or 0.0)
    joints = tuple(plant.joints)
    target, t_spikes = _clean(target, joints, plant.period, resolution, target_name)
    outliers = {"target": outlier_summary(target, t_spikes, target_name), "reference": None}
    warnings = [w for w in [spike_warning(outliers["target"])] if w]
    warnings += checks.signal_warnings(target, resolution, target_name)
    plant_check = getattr(plant, "check_log", None)
    if plant_check:
        warnings += [f"{target_name}: {w}" for w in plant_check(target)]
    segs = masked_segments(make_segments(target, segment_length), t_spikes)
    checks.check_counts(len(segs), target_name, segment_length)
    fit_all, held_all = split(segs)
    fit_segs = subsample(fit_all, MAX_FIT_SEGMENTS)
    held = subsample(held_all, MAX_HELD_SEGMENTS)
    held_valid = valid_mask(held)

    given = calibration
    calibration = nominal_calibration(plant)
    cal_info = {"reference": None, "params": dict(calibration)}
    if reference is not None:
        reference, r_spikes = _clean(reference, joints, plant.period, resolution, reference_name)
        outliers["reference"] = outlier_summary(reference, r_spikes, reference_name)
        warnings += [w for w in [spike_warning(outliers["reference"])] if w]
        warnings += checks.signal_warnings(reference, resolution, reference_name)
        warnings += checks.reference_warnings(target, reference)
        if plant_check:
            warnings += [f"{reference_name}: {w}" for w in plant_check(reference)]
        cal_info = dict(given) if given is not None else calibrate_on(
            plant, reference, segment_length, reference_name, r_spikes)
        calibration = cal_info["params"]
        if cal_info.get("ladder", {}).get("provisional"):  # the plant cannot fit its reference
            warnings.append(f"{reference_name}: {cal_info['ladder']['line']}")
    tick(0.15)

    n_eff = len(held) * len(joints)
    sites = list(plant.effect_sites())
    sites_by_key = {s.key: s for s in sites}

    noise = cal_info.get("reading_noise")  # the reference's, where the joints rest

    def gap(r):
        return gap_of(r, joints, resolution, held_valid, noise)

    def held_res(effect_sets):
        return [residuals(s, held) for s in replay_many(plant, held, calibration, effect_sets)]

    try:
        sim_before_all = replay_many(plant, segs, calibration, [[]])[0]
        r0 = held_res([[]])[0]
    except SEARCH_ERRORS as exc:
        raise GapInputError(f"{target_name}: the plant cannot replay it: {refusal(exc)}") from None
    if not all(np.isfinite(p).all() for p in sim_before_all):
        raise GapInputError(f"{target_name}: the plant's replay of it is not finite (the plant's numbers or the "
                            "log's are out of any physical range)")
    loc = localize(plant, segs, sim_before_all)
    before = gap(r0)
    tick(0.25)

    # --- single candidates: grid on the fit part, least squares for the most promising ---
    coarse = subsample(fit_segs, GRID_SEGMENTS)
    grid = grid_search(plant, coarse, calibration, [], sites)
    tick(0.4)
    grid = zoom_search(plant, coarse, calibration, [], grid, sites)
    order = np.argsort([g.fit_sse for g in grid])  # which candidates are refined: by SSE
    fitted: list[Fitted] = list(grid)

    def refine(i):
        opening = _play_segments(plant, fit_segs, sites[i])

        def fit(pl):
            if opening:  # a play: searched where it opens (lab/gap/fit.py play_fit)
                return play_fit(pl, fit_segs, opening, calibration, [], sites[i], resolution ** 2 / 12)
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
    for i, r in zip(live, held_r):
        if r is not None and not np.isfinite(r).all():
            fitted[i] = replace(fitted[i], refused=NOT_FINITE)
    refused = [{"effect": sites[i].effect, "site": sites[i].site, "stage": "single", "reason": f.refused}
               for i, f in enumerate(fitted) if f.refused]
    candidates = []
    for i, r in zip(live, held_r):
        site, f = sites[i], fitted[i]
        if f.refused:
            continue
        after = gap(r)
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
    floor_pj = cal_info.get("reference_gap", {}).get("per_joint") or {}
    chosen = candidates[0]["_fitted"].effects if candidates else []
    chosen_after = candidates[0]["gap_after"] if candidates else before
    steps, tried = [], []  # the combination's steps; every addition refined and held out, kept or not
    if candidates and _significant(before, chosen_after, min_gap):
        steps.append({"effects": _effects_json(chosen), "gap_after": chosen_after,
                      "shrink": _shrink(before, chosen_after)})
        # while the whole remaining gap is worth explaining (as for the first effect: a joint
        # just above the threshold after a good first effect would otherwise invite a spurious
        # addition, the backlash candidate's better start state)
        while len(chosen) < MAX_EFFECTS and _excess(chosen_after, floor) >= min_gap:
            taken = {s.key for s, _ in chosen}
            rest = _pool(candidates, chosen_after, floor_pj, min_gap, taken, GREEDY_POOL + len(chosen))
            rest = [sites_by_key[k] for k in rest]
            if not rest:
                break
            stage = f"added to {'+'.join(sorted(taken))}"
            g2 = grid_search(plant, coarse, calibration, chosen, rest)
            refused += [{"effect": s.effect, "site": s.site, "stage": stage, "reason": g.refused}
                        for s, g in zip(rest, g2) if g.refused]
            tries = _additions_to_try(plant, coarse, calibration, g2, rest, candidates, chosen, chosen_after,
                                      floor_pj, min_gap, joints)

            def joint_fit(start):
                x0 = [v for _, vals in start for v in vals]
                return lambda pl: least_squares_fit(pl, fit_segs, calibration, [], [s for s, _ in start], x0,
                                                    max_nfev=LS_NFEV)

            combos = side_by_side(plant, [_or_refused(joint_fit(start), g2[i]) for i, start in tries])
            best = None  # (held MSE, combo, gap after)
            for (i, _), combo in zip(tries, combos):
                try:
                    if combo.refused:
                        raise ValueError(combo.refused)
                    r = held_res([combo.effects])[0]
                    if not np.isfinite(r).all():
                        raise ArithmeticError(NOT_FINITE)
                except SEARCH_ERRORS as exc:
                    refused.append({"effect": rest[i].effect, "site": rest[i].site, "stage": stage,
                                    "reason": refusal(exc)})
                    continue
                after = gap(r)
                passes = _shrinks_above_floor(chosen_after, after, floor)
                tried.append({"added_to": sorted(taken), "effect": rest[i].effect, "site": rest[i].site,
                              "params": {p.name: float(v) for p, v in zip(rest[i].params, combo.effects[-1][1])},
                              "gap_after": after, "shrink_of_remaining": _shrink(chosen_after, after),
                              "passes": passes, "kept": False})
                if passes and (best is None or float(np.mean(r * r)) < best[0]):
                    best = (float(np.mean(r * r)), combo, after, tried[-1])
            if best is None:
                break
            _, combo, chosen_after, record = best
            record["kept"] = True  # of those that pass, the one with the least held-out error
            chosen = combo.effects
            steps.append({"effects": _effects_json(chosen), "gap_after": chosen_after,
                          "shrink": _shrink(before, chosen_after)})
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
            if r is not None and not np.isfinite(r).all():
                why[i] = NOT_FINITE
            elif r is not None:
                rival_gaps[f"{rivals[i]['effect']}:{rivals[i]['site']}"] = gap(r)
        refused += [{"effect": rivals[i]["effect"], "site": rivals[i]["site"], "stage": "in place of the first effect",
                     "reason": swaps[i].refused or why[i]} for i in range(len(rivals)) if swaps[i].refused or i in why]
    tick(0.9)

    # the best the vocabulary does: the combination, else the single candidate that leaves least
    attempt, attempt_after = [], before
    if steps:
        attempt, attempt_after = chosen, chosen_after
    elif candidates:
        top = min(candidates, key=lambda c: c["gap_after"]["total"])
        attempt, attempt_after = top["_fitted"].effects, top["gap_after"]
    try:
        sim_attempt = replay_many(plant, held, calibration, [attempt])[0]
    except SEARCH_ERRORS:  # replayed before, so it does not fail; if it did, describe the gap before
        attempt, attempt_after = [], before
        sim_attempt = replay_many(plant, held, calibration, [[]])[0]
    r_attempt = residuals(sim_attempt, held)
    feats, deltas = features_of(held, sim_attempt, plant.period, getattr(plant, "gravity_load", None))
    shape = structure(r_attempt, feats, deltas, joints, held_valid, plant.period)
    shape["after"] = _effects_json(attempt)

    verdict = _verdict(before, candidates, chosen, chosen_after, steps, min_gap, warnings, floor, rival_gaps)
    large = before["total"] - floor >= UNEXPLAINED_GAP * min_gap > 0
    explained = (before["total"] - attempt_after["total"]) / (before["total"] - floor) if large else None
    if large and (explained < EXPLAINED_SHARE or verdict["status"] == "none"):  # a large gap is never `none`
        verdict = _unexplained(before, attempt, attempt_after, explained, floor, shape, verdict)
    if "ladder" in cal_info:  # a nominal plant that cannot fit its reference makes the verdict provisional
        verdict["provisional"] = bool(cal_info["ladder"]["provisional"])
        if verdict["provisional"]:
            verdict["provisional_reason"] = cal_info["ladder"]["line"]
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
        "outliers": outliers,
        "gap_before": before,
        "localization": _localization_rows(loc),
        "lag": {j: l for j, l in zip(joints, loc["lag"])},
        "candidates": candidates,
        "refused": refused,
        "combination_steps": steps,
        "combination_tried": tried,
        "verdict": verdict,
        "residual_structure": shape,
        "warnings": warnings,
        "elapsed_s": elapsed,
    }
    final = verdict["effects_fitted"] if verdict["effects"] else []
    if verdict["status"] == "unexplained":
        final = attempt  # the report shows what the best attempt leaves
    sims = replay_many(plant, held, calibration, [[], final])
    tick(1.0)
    verdict.pop("effects_fitted")
    return Diagnosis(result, held, sims[0], sims[1], loc)


def _clean(log: JointLog, joints, period: float, resolution: float, what: str) -> tuple[JointLog, np.ndarray]:
    """The log conformed to the plant, its spikes found (lab/gap/outliers.py) and repaired for
    the replay's start states only, its values checked; and the spike mask."""
    log = checks.conform(log, joints, period, what)
    spikes = find_spikes(log, resolution)
    checks.check_values(log, spikes, what)
    return repaired(log, spikes), spikes


def _open_joints(gap: dict, floor_pj: dict, min_gap: float) -> list[str]:
    """Joints whose remaining gap is still min_gap above their reference floor."""
    return [j for j, g in gap["per_joint"].items() if _excess_1(g, floor_pj.get(j, 0.0)) >= min_gap]


def _excess_1(g: float, floor: float) -> float:
    return math.sqrt(max(g * g - floor * floor, 0.0))


def _pool(candidates, after: dict, floor_pj: dict, min_gap: float, taken: set, size: int) -> list[str]:
    """The keys tried as the next addition: the `size` best single candidates by score, and
    for every joint whose gap is still open, the PER_JOINT_POOL single candidates that shrank
    that joint's gap most (so an effect on another joint is tried even when the effects in
    leave that joint untouched and rank far below the first joint's variants in total)."""
    keys = [f"{c['effect']}:{c['site']}" for c in candidates]
    pool = [k for k in keys[:size] if k not in taken]
    for j in _open_joints(after, floor_pj, min_gap):
        by_joint = sorted((c["gap_after"]["per_joint"][j], k) for c, k in zip(candidates, keys)
                          if k not in taken and k not in pool)
        pool += [k for g, k in by_joint[:PER_JOINT_POOL] if g < after["per_joint"][j]]
    return pool


def _additions_to_try(plant, segments, calibration, grid: list[Fitted], rest, candidates, chosen, after: dict,
                      floor_pj: dict, min_gap: float, joints) -> list[tuple[int, list]]:
    """(index in `rest`, start effects) of the additions least squares refines: the
    GRID_BEST_REFINED best grid points by the whole SSE, and for every joint whose gap is still
    open the addition that lowers that joint's SSE most on the grid (its replays are remembered), or, where no grid
    point lowers it (a small effect falls between the grid's points), the addition whose own
    single fit shrank that joint's gap most, started from that fit's values."""
    live = [i for i, g in enumerate(grid) if not g.refused]
    if not live:
        return []
    tries = sorted(live, key=lambda i: grid[i].fit_sse)[:GRID_BEST_REFINED]
    starts = {i: grid[i].effects for i in tries}
    open_j = [joints.index(j) for j in _open_joints(after, floor_pj, min_gap)]
    if open_j:
        per = residuals_by_owner(plant, segments, calibration, [grid[i].effects for i in live] + [list(chosen)],
                                 live + [-1])[0]
        base = per[-1]
        sse = {i: None if r is None else np.sum(r * r, axis=0) for i, r in zip(live, per[:-1])}
        single = {f"{c['effect']}:{c['site']}": c for c in candidates}
        for j in open_j:
            now = None if base is None else float(np.sum(base[:, j] ** 2))
            ok = [i for i in live if sse[i] is not None and np.isfinite(sse[i][j])]
            lower = [i for i in ok if now is not None and sse[i][j] < (1 - 1e-6) * now]
            if lower:
                pick = min(lower, key=lambda i: sse[i][j])
                start = grid[pick].effects
            else:
                name = joints[j]
                by_single = [i for i in live if rest[i].key in single]
                if not by_single:
                    continue
                pick = min(by_single, key=lambda i: single[rest[i].key]["gap_after"]["per_joint"][name])
                start = list(chosen) + [single[rest[pick].key]["_fitted"].effects[-1]]
            if pick not in starts:
                tries.append(pick)
                starts[pick] = start
    return [(i, [(s, list(v)) for s, v in starts[i]]) for i in tries]


def _unexplained_reason(what: str, before: dict, after: dict, explained: float, floor: float) -> str:
    plain = _shrink(before, after) or 0.0
    if explained < EXPLAINED_SHARE:
        above = " above the reference floor" if floor else ""
        return f"the best the vocabulary does ({what}) explains {100 * max(explained, 0.0):.0f} % of the gap{above}"
    # most of the part above the floor, but too little of the gap to name (the floor is most of it)
    return (f"the best the vocabulary does ({what}) shrinks the gap by {100 * max(plain, 0.0):.0f} %, under the "
            f"{100 * MIN_SHRINK:.0f} % that names an effect, though {100 * min(explained, 1.0):.0f} % of the part above "
            f"the reference floor ({1000 * floor:.2f} of {1000 * before['total']:.2f} mrad is the plant's own error on "
            "the reference)")


def _unexplained(before, attempt, attempt_after, explained, floor, shape, verdict) -> dict:
    """The verdict for a large gap the vocabulary leaves most of (or names nothing for): where
    the residual sits and what it goes with (lab/gap/residual_structure.py)."""
    what = "+".join(f"{s.effect}:{s.site}" for s, _ in attempt) or "no candidate"
    out = {"status": "unexplained", "effects": [], "effects_fitted": [], "gap_after": before, "shrink": 0.0,
           "best_attempt": {"effects": _effects_json(attempt), "gap_after": attempt_after,
                            "shrink": _shrink(before, attempt_after), "explained_share": explained},
           "residual": shape["summary"],
           "reason": _unexplained_reason(what, before, attempt_after, explained, floor) + "; " + describe(shape["summary"])}
    if verdict.get("status") == "ambiguous":
        out["ambiguous"] = verdict["ambiguous"]
    return out


def _play_segments(plant: Plant, segments: list, site) -> list:
    """The segments where a backlash candidate's play opens: those where its joint's load
    changes sign (the plant's `load_reversal`), at most PLAY_SEGMENTS with the largest swing,
    in log order. Elsewhere the link rests on one tooth and the play does not show, so a search
    on other segments picks a play by chance (docs/gap.md, "Backlash"). Empty for any other
    candidate, a plant that cannot tell, or a log in which the load never reverses (then the
    play is searched as any other parameter)."""
    reversal = getattr(plant, "load_reversal", None)
    if reversal is None or site.effect != "backlash" or len(site.params) != 1:
        return []
    swing = np.asarray(reversal(segments, site.site), dtype=float)
    return [segments[i] for i in sorted(i for i in np.argsort(-swing)[:PLAY_SEGMENTS] if swing[i] > 0)]


def _or_refused(fit: Callable[[Plant], Fitted], fallback: Fitted) -> Callable[[Plant], Fitted]:
    """fit, or `fallback` refused with the reason if the plant cannot replay a set it tries."""
    def guarded(pl: Plant) -> Fitted:
        try:
            return fit(pl)
        except SEARCH_ERRORS as exc:
            return replace(fallback, refused=refusal(exc))
    return guarded


def calibrate_on(plant: Plant, reference: JointLog, segment_length: int = SEGMENT_LENGTH,
                 reference_name: str = "REF", spikes: np.ndarray | None = None) -> dict:
    """Calibration of the plant on a reference log (already conformed to the plant's joints):
    {"reference", "params", "reference_gap"}. Its spikes (`spikes`, else found here) are left
    out of the fit and the floor. A plant that cannot be calibrated on it is an input error."""
    resolution = float(getattr(plant, "resolution", 0.0) or 0.0)
    if spikes is None:
        spikes = find_spikes(reference, resolution)
        reference = repaired(reference, spikes)
    ref_segs = masked_segments(make_segments(reference, segment_length), spikes)
    checks.check_counts(len(ref_segs), reference_name, segment_length)
    ref_fit = subsample(ref_segs, MAX_FIT_SEGMENTS)
    ladder = None
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        try:
            # a plant with structure rungs learns its nominal structure (lab/gap/ladder.py); its
            # floor is then the winner's on the reference's held-out segments
            learned = ladder_calibration(plant, ref_segs)
            if learned is None:
                params, _ = calibrate(plant, ref_fit)
            else:
                params, ref_fit, ladder = learned
            r_ref = residuals(replay_many(plant, ref_fit, params, [[]])[0], ref_fit)
        except SEARCH_ERRORS as exc:
            raise GapInputError(f"{reference_name}: the plant cannot be calibrated on it: {refusal(exc)}") from None
    if not np.isfinite(r_ref).all():
        raise GapInputError(f"{reference_name}: the plant's replay of it is not finite after calibration (the plant's "
                            "numbers or the log's are out of any physical range)")
    noise = reading_noise(reference, resolution, spikes)
    out = {"reference": reference_name, "params": params, "reading_noise": noise,
           "reference_gap": gap_of(r_ref, tuple(plant.joints), resolution, valid_mask(ref_fit), noise)}
    if ladder is not None:
        out["ladder"] = ladder
    return out


def _shrink(before: dict, after: dict) -> float | None:
    return None if before["total"] <= 0 else 1.0 - after["total"] / before["total"]


def _significant(before: dict, after: dict, min_gap: float) -> bool:
    return before["total"] >= min_gap and after["total"] <= (1 - MIN_SHRINK) * before["total"]


def _shrinks_above_floor(before: dict, after: dict, floor: float) -> bool:
    """An addition to a combination stays if it shrinks the remaining gap above the reference
    floor (the part an effect can explain) by MIN_SHRINK; with no floor, the plain rule."""
    return _excess(after, floor) <= (1 - MIN_SHRINK) * _excess(before, floor)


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
