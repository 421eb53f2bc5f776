"""Replays, residuals and bounded least-squares fits of plant parameters (scipy.optimize).

Every fit works in normalised coordinates u in [0, 1] per parameter (u = (x - lo) / (hi - lo))
so one finite-difference step suits every unit. Replays of many parameter sets go through the
plant's optional `simulate_many` (one numpy pass), else through `simulate` one set at a time.
A coarse grid over the bounds comes first because several effects have cost surfaces that are
flat far from the answer (a torque limit above every torque the log needs, a spring at zero
stiffness); least squares then refines from the best grid point. Grids, zooms and scans pick a
point by `segment_cost` (an L1 norm over segments), least squares minimises the SSE; a backlash's
play is searched apart, on the segments where it shows (`play_search`).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from scipy.optimize import least_squares

from lab.gap.checks import GapInputError
from lab.gap.plant import EffectSite, Effects, ParamSpec, Plant, Segment
from lab.gap.replay_memo import remembering

GRID_1D = 9  # grid points for a one-parameter effect
GRID_ND = 4  # per parameter for several
FD_STEP = 0.01  # finite-difference step in normalised units (the firmware's integer ticks make
                # the cost rough at small scales; 1 % of the range sees through that)
MAX_BATCH_ROWS = 12000  # sets x segments per numpy pass (bounds memory)
# Whatever a candidate's replay or fit raises refuses that candidate (a plant that cannot
# replay a parameter set raises ValueError; an overflow, a singular matrix or an index out of
# a table are the same thing said otherwise); only GapInputError, the input's fault, propagates.
SEARCH_ERRORS = (Exception,)


def refusal(exc: Exception) -> str:
    """Why a candidate is refused, from what its replay raised, in one line (input errors are
    not a candidate's: they propagate)."""
    if isinstance(exc, GapInputError):
        raise exc
    text = " ".join(str(exc).split())
    if not isinstance(exc, ValueError):
        text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return text or type(exc).__name__


def replay_many(plant: Plant, segments: Sequence[Segment], calibration: Mapping[str, float],
                effect_sets: Sequence[Effects]) -> list[list[np.ndarray]]:
    many = getattr(plant, "simulate_many", None)
    if many is None:
        return [plant.simulate(segments, calibration, e) for e in effect_sets]
    per = max(1, MAX_BATCH_ROWS // max(1, len(segments)))
    out: list[list[np.ndarray]] = []
    for i in range(0, len(effect_sets), per):
        out.extend(many(segments, calibration, list(effect_sets[i:i + per])))
    return out


def residuals(sim: Sequence[np.ndarray], segments: Sequence[Segment]) -> np.ndarray:
    """(rows, J) simulated minus measured, row 0 of every segment (the start state) left out;
    0 at a reading the segment marks invalid (`valid`: a spike, lab/gap/outliers.py), so no
    sum of squares sees it (`valid_mask` says which, for means)."""
    parts = []
    for p, s in zip(sim, segments):
        r = p[1:] - s.meas[1:]
        valid = getattr(s, "valid", None)
        if valid is not None:
            r = np.where(valid[1:], r, 0.0)
        parts.append(r)
    return np.concatenate(parts)


def valid_mask(segments: Sequence[Segment]) -> np.ndarray | None:
    """(rows, J) True where `residuals` scores a reading; None when every reading counts."""
    if not any(getattr(s, "valid", None) is not None for s in segments):
        return None
    return np.concatenate([np.ones((len(s) - 1, s.meas.shape[1]), dtype=bool) if getattr(s, "valid", None) is None
                           else s.valid[1:] for s in segments])


def residuals_many(plant, segments, calibration, effect_sets) -> list[np.ndarray]:
    return [residuals(sim, segments) for sim in replay_many(plant, segments, calibration, effect_sets)]


def residuals_by_owner(plant, segments, calibration, effect_sets, owner: Sequence[int]):
    """(residuals, refused): residuals of `effect_sets`, each set owned by one candidate. If
    the batched replay fails, each candidate's sets are replayed apart, and a candidate whose
    replay fails is refused: its sets' residuals are None, refused[owner] the reason."""
    try:
        return residuals_many(plant, segments, calibration, effect_sets), {}
    except SEARCH_ERRORS as exc:
        owners = sorted(set(owner))
        if len(owners) == 1:
            return [None] * len(effect_sets), {owners[0]: refusal(exc)}
    out: list = [None] * len(effect_sets)
    refused: dict[int, str] = {}
    for o in owners:
        idx = [i for i, w in enumerate(owner) if w == o]
        try:
            for i, r in zip(idx, residuals_many(plant, segments, calibration, [effect_sets[i] for i in idx])):
                out[i] = r
        except SEARCH_ERRORS as exc:
            refused[o] = refusal(exc)
    return out, refused


def _to_x(specs: Sequence[ParamSpec], u) -> list[float]:
    return [s.lo + float(np.clip(v, 0, 1)) * (s.hi - s.lo) for s, v in zip(specs, u)]


def _to_u(specs: Sequence[ParamSpec], x) -> np.ndarray:
    return np.array([(v - s.lo) / (s.hi - s.lo) for s, v in zip(specs, x)])


def grid_points(specs: Sequence[ParamSpec]) -> list[list[float]]:
    """Starting points over the bounds (and the start values)."""
    if len(specs) == 1:
        s = specs[0]
        pts = sorted(set(np.linspace(s.lo, s.hi, GRID_1D).tolist()) | {s.start})
        return [[p] for p in pts]
    axes = [[s.lo + (i + 0.5) / GRID_ND * (s.hi - s.lo) for i in range(GRID_ND)] for s in specs]
    return [list(p) for p in itertools.product(*axes)] + [[s.start for s in specs]]


def segment_cost(r: np.ndarray, segments: Sequence[Segment]) -> float:
    """What the grids, zooms and scans pick by: the sum over segments of rows x RMS residual
    (an L1 norm over segments). Why not the SSE: a loose joint's limit cycle makes a segment
    either keep its phase or lose it, so one or two lost segments would swing the SSE and pick
    a play that matched them by luck; for effects without cycles every segment's error moves
    alike and the two pick the same point. Least squares still refines on the SSE."""
    n = np.array([len(s) - 1 for s in segments])
    ends = np.cumsum(n)
    sq = np.add.reduceat((r * r).sum(axis=1), np.r_[0, ends[:-1]]) if len(n) else np.zeros(0)
    return float(np.sum(n * np.sqrt(sq / np.maximum(n * r.shape[1], 1))))


@dataclass
class Fitted:
    effects: list[tuple[EffectSite, list[float]]]  # the whole model: base effects + the new ones
    fit_sse: float
    evaluations: int = 0
    fit_cost: float = float("nan")  # segment_cost on the fit segments (picks a candidate's grid, zoom, scan point)
    refused: str | None = None  # why the plant could not replay this candidate (then it is not fitted)

    @property
    def keys(self) -> list[str]:
        return [s.key for s, _ in self.effects]


def least_squares_fit(plant: Plant, segments, calibration, fixed: Effects,
                      sites: Sequence[EffectSite], x0: Sequence[float], max_nfev: int = 10) -> Fitted:
    """Bounded least squares over the parameters of `sites` (jointly), the `fixed` effects kept.
    Each evaluation also replays the point's finite-difference neighbours, in the same pass:
    the Jacobian there follows whenever the step to it is taken, and is then remembered."""
    plant = remembering(plant)
    specs = [p for s in sites for p in s.params]
    sizes = [len(s.params) for s in sites]

    def effects_of(u) -> list:
        x = _to_x(specs, u)
        out, i = list(fixed), 0
        for s, n in zip(sites, sizes):
            out.append((s, x[i:i + n]))
            i += n
        return out

    count = [0]

    def point_and_neighbours(u):
        # forward differences, all parameters in one batched replay; step away from a bound
        steps = [np.where(u[i] + FD_STEP <= 1.0, FD_STEP, -FD_STEP) for i in range(len(u))]
        return [effects_of(u)] + [effects_of(u + np.eye(len(u))[i] * steps[i]) for i in range(len(u))], steps

    def fun(u):
        count[0] += 1
        sets, _ = point_and_neighbours(u)
        return residuals(replay_many(plant, segments, calibration, sets)[0], segments).ravel()

    def jac(u):
        sets, steps = point_and_neighbours(u)
        count[0] += len(sets)
        r = residuals_many(plant, segments, calibration, sets)
        base = r[0].ravel()
        return np.column_stack([(r[i + 1].ravel() - base) / steps[i] for i in range(len(u))])

    u0 = np.clip(_to_u(specs, x0), 0.0, 1.0)
    res = least_squares(fun, u0, jac=jac, bounds=(0.0, 1.0), method="trf", max_nfev=max_nfev,
                        x_scale=1.0, xtol=1e-4, ftol=1e-4)
    u = res.x if 2 * res.cost <= float(np.sum(fun(u0) ** 2)) else u0
    eff = effects_of(u)
    r = residuals_many(plant, segments, calibration, [eff])[0]
    return Fitted([(s, [float(v) for v in vals]) for s, vals in eff], float(np.sum(r * r)), count[0],
                  segment_cost(r, segments))


def grid_search(plant: Plant, segments, calibration, fixed: Effects,
                sites: Sequence[EffectSite]) -> list[Fitted]:
    """The best grid point of each site (one new effect on top of `fixed`), all in few passes."""
    sets, owner = [], []
    for i, site in enumerate(sites):
        for point in grid_points(site.params):
            sets.append(list(fixed) + [(site, point)])
            owner.append(i)
    res, refused = residuals_by_owner(plant, segments, calibration, sets, owner)
    best: dict[int, Fitted] = {}
    for i, eff, r in zip(owner, sets, res):
        if r is None:
            continue
        cost = segment_cost(r, segments)
        if not np.isfinite(cost):
            continue
        if i not in best or cost < best[i].fit_cost:
            best[i] = Fitted([(s, list(v)) for s, v in eff], float(np.sum(r * r)), 0, cost)
    out = []
    for i, site in enumerate(sites):
        n = owner.count(i)
        if i in best and np.isfinite(best[i].fit_cost):
            out.append(Fitted(best[i].effects, best[i].fit_sse, n, best[i].fit_cost))
        else:
            why = refused.get(i, "its replays are not finite anywhere on the grid")
            out.append(_refused(fixed, site, n, why))
    return out


def _refused(fixed: Effects, site: EffectSite, evaluations: int, why: str) -> Fitted:
    start = [(s, list(v)) for s, v in fixed] + [(site, [p.start for p in site.params])]
    return Fitted(start, float("inf"), evaluations, float("inf"), refused=why)


def calibrate(plant: Plant, segments, max_nfev: int = 10) -> tuple[dict[str, float], float]:
    """Least-squares calibration of the plant's calibration parameters on a reference log.
    Returns (calibration, fit SSE)."""
    specs = list(plant.calibration_params())
    if not specs:
        return {}, float("nan")
    names = [p.name for p in specs]

    def cal_of(u):
        return dict(zip(names, _to_x(specs, u)))

    plant = remembering(plant)  # each evaluation also replays the Jacobian's sets (least_squares_fit)

    def point_and_neighbours(u):
        steps = [FD_STEP if u[i] + FD_STEP <= 1.0 else -FD_STEP for i in range(len(u))]
        return [u] + [u + np.eye(len(u))[i] * steps[i] for i in range(len(u))], steps

    def run(u_list, used: int):
        sims = plant.simulate_pairs(segments, [(cal_of(u), []) for u in u_list])  # one batched replay
        return [residuals(sim, segments).ravel() for sim in sims[:used]]

    def fun(u):
        us, _ = point_and_neighbours(u)
        return run(us, 1)[0]

    def jac(u):
        us, steps = point_and_neighbours(u)
        r = run(us, len(us))
        return np.column_stack([(r[i + 1] - r[0]) / steps[i] for i in range(len(u))])

    u0 = _to_u(specs, [p.start for p in specs])
    res = least_squares(fun, u0, jac=jac, bounds=(0.0, 1.0), method="trf", max_nfev=max_nfev, xtol=1e-4, ftol=1e-4)
    cost0 = float(np.sum(fun(u0) ** 2))
    u = res.x if 2 * res.cost <= cost0 else u0
    return cal_of(u), min(2 * float(res.cost), cost0)


def zoom_search(plant: Plant, segments, calibration, fixed: Effects, found: Sequence[Fitted],
                sites: Sequence[EffectSite], points: int = 5) -> list[Fitted]:
    """A finer grid around each found point (one grid spacing either way for one parameter,
    half a spacing for several), all sites in one batched replay; keeps the better point."""
    sets, owner = [], []
    for i, (f, site) in enumerate(zip(found, sites)):
        if f.refused:
            continue
        if len(site.params) == 1:
            s = site.params[0]
            step = (s.hi - s.lo) / (GRID_1D - 1)
            x = f.effects[-1][1][0]
            for v in np.linspace(max(s.lo, x - step), min(s.hi, x + step), points):
                sets.append(list(fixed) + [(site, [float(v)])])
                owner.append(i)
            continue
        # several parameters: 3 per axis at half the grid spacing around the point
        axes = []
        for s, x in zip(site.params, f.effects[-1][1]):
            h = 0.5 * (s.hi - s.lo) / GRID_ND
            axes.append(sorted({float(np.clip(x + d, s.lo, s.hi)) for d in (-h, 0.0, h)}))
        for point in itertools.product(*axes):
            sets.append(list(fixed) + [(site, list(point))])
            owner.append(i)
    out = list(found)
    res, refused = residuals_by_owner(plant, segments, calibration, sets, owner)
    for i, why in refused.items():
        out[i] = _refused(fixed, sites[i], out[i].evaluations, why)
    for i, eff, r in zip(owner, sets, res):
        if r is None:
            continue
        cost = segment_cost(r, segments)
        if cost < out[i].fit_cost:
            out[i] = Fitted([(s, list(v)) for s, v in eff], float(np.sum(r * r)), out[i].evaluations + points, cost)
    return out


SCAN_POINTS = 25  # fine scan of a one-parameter candidate before least squares (1/12 grid step apart)


def fine_scan(plant: Plant, segments, calibration, fixed: Effects, found: Fitted, site: EffectSite,
              points: int = SCAN_POINTS) -> Fitted:
    """A one-parameter candidate scanned over one grid step either side of its point on all
    `segments`, keeping the best. Why: a loose joint's limit cycle makes its cost rugged at a
    few per cent of the play (a replay either keeps the cycle's phase or loses it), so the
    zoom on the grid's few segments can pick a lucky dip, and least squares from there stalls
    in it (docs/gap.md, "Backlash")."""
    if len(site.params) != 1:
        return found
    s = site.params[0]
    half = (s.hi - s.lo) / (GRID_1D - 1)
    x = found.effects[-1][1][0]
    sets = [list(fixed) + [(site, [float(v)])] for v in np.linspace(max(s.lo, x - half), min(s.hi, x + half), points)]
    sets.append(list(fixed) + [(site, [float(x)])])
    res = residuals_many(plant, segments, calibration, sets)
    cost = [segment_cost(r, segments) for r in res]
    cost = [c if np.isfinite(c) else np.inf for c in cost]
    i = int(np.argmin(cost))
    return Fitted([(e, list(v)) for e, v in sets[i]], float(np.sum(res[i] ** 2)), found.evaluations + len(sets), cost[i])


PLAY_GRID = 25  # plays over a backlash candidate's whole range, on the segments where its load reverses
PLAY_ZOOM = 41  # then around each of the best PLAY_STARTS grid minima, one PLAY_GRID step either side
PLAY_STARTS = 2
PLAY_SMOOTH = 5  # zoom points averaged: the cost the play is picked by is smooth in the play


def log_segment_cost(r: np.ndarray, segments: Sequence[Segment], floor_ms: float) -> float:
    """The sum over segments of rows x log RMS residual (the MS plus `floor_ms`, the sensor's
    quantisation noise, so a segment replayed to its noise counts as that, not as 0). Why for a
    play: a loose joint's segment either keeps its limit cycle's phase (a few mrad) or loses it
    (tens, and more for a cycle out of phase than for none at all), so a sum of errors favours
    a play too small to start the cycles. In log terms a segment whose error falls from 9 to 2
    mrad (a ratio of 4.5) outweighs one that rises from 30 to 50, and the segments that keep
    the phase decide (docs/gap.md, "Backlash")."""
    n = np.array([len(s) - 1 for s in segments])
    ends = np.cumsum(n)
    sq = np.add.reduceat((r * r).sum(axis=1), np.r_[0, ends[:-1]]) if len(n) else np.zeros(0)
    ms = sq / np.maximum(n * r.shape[1], 1) + floor_ms
    return float(np.sum(n * 0.5 * np.log(ms)))


def play_search(plant: Plant, segments, calibration, fixed: Effects, site: EffectSite, floor_ms: float,
                grid: int = PLAY_GRID, zoom: int = PLAY_ZOOM, starts: int = PLAY_STARTS,
                smooth: int = PLAY_SMOOTH) -> tuple[float, int]:
    """(play, replays): a one-parameter backlash candidate's play by `log_segment_cost` on
    `segments` (those where the joint's load reverses: only there does a play show). First
    `grid` points over the whole range; then `zoom` points one grid step either side of each
    of the best `starts` grid minima (a multi-start: the best grid point need not sit in the
    deepest basin), each zoom's cost averaged over `smooth` neighbouring points. Why the
    average: a segment that loses its cycle's phase scores at random from one play to the
    next (a few per cent of the play apart), one that keeps it varies smoothly; the average
    keeps the second and evens out the first."""
    s = site.params[0]
    step = (s.hi - s.lo) / (grid - 1)

    def costs(values):
        res = residuals_many(plant, segments, calibration, [list(fixed) + [(site, [float(v)])] for v in values])
        c = np.array([log_segment_cost(r, segments, floor_ms) for r in res])
        return np.where(np.isfinite(c), c, np.inf)

    xs = np.linspace(s.lo, s.hi, grid)
    cs = costs(xs)
    padded = np.r_[np.inf, cs, np.inf]
    minima = [i for i in range(grid) if np.isfinite(cs[i]) and cs[i] <= padded[i] and cs[i] <= padded[i + 2]]
    if not minima:  # no finite replay anywhere: the start value (its held-out replay judges it)
        return float(s.start), grid
    best_x, best_c, n = float(s.start), np.inf, grid
    for i in sorted(minima, key=lambda i: cs[i])[:starts]:
        fine = np.linspace(max(s.lo, xs[i] - step), min(s.hi, xs[i] + step), zoom)
        fc = costs(fine)
        n += len(fine)
        w = min(smooth, len(fine))
        avg = np.convolve(np.pad(fc, w // 2, mode="edge"), np.ones(w) / w, "valid")[:len(fine)]
        k = int(np.argmin(avg))
        if avg[k] < best_c:
            best_x, best_c = float(fine[k]), float(avg[k])
    return best_x, n


def play_fit(plant: Plant, fit_segments, opening, calibration, fixed: Effects, site: EffectSite,
             floor_ms: float) -> Fitted:
    """A backlash candidate fitted by `play_search` on `opening` (the fit segments where its
    load reverses), scored on all `fit_segments` as the other candidates are. No least
    squares after it: the SSE is rugged in the play at 0.001 rad and favours a play too
    small to start the cycles (docs/gap.md, "Backlash")."""
    play, n = play_search(plant, opening, calibration, fixed, site, floor_ms)
    eff = list(fixed) + [(site, [play])]
    r = residuals_many(plant, fit_segments, calibration, [eff])[0]
    return Fitted([(e, list(v)) for e, v in eff], float(np.sum(r * r)), n + 1, segment_cost(r, fit_segments))
