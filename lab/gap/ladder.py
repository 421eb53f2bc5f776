"""The reference's ladder of plant structures: the nominal model is learned, not assumed.

On the reference (`scarab gap --reference REF`), structures of increasing complexity are fitted
on the reference's fit segments and scored on its own held-out segments (the diagnosis' split,
lab/gap/segments.py `split`: every third segment held out). The ladder starts from the plant's
calibration (the bench plant: BAM's Coulomb-viscous model M1) and climbs one rung at a time;
each rung adds its structure to the best model so far, all parameters refitted jointly (bounded
least squares from the best of a few starting points, the rung's neutral point among them, so a
rung never fits worse than the model below it). A rung stays only if it lowers the held-out
criterion

    C = n ln(MSE_held) + k ln(n),      n = held-out segments x joints, k = parameters fitted

(BIC with one effective observation per held-out segment and joint, as the diagnosis' AIC:
residuals within a segment are far from independent). Why BIC on held-out data and what it asks
of a rung: docs/design/gap-ladder.md. The winner is the nominal plant of the diagnosis: its
parameters go into the calibration dict (the bench plant's `_resolve` reads the structure keys,
lab/gap/bench_plant.py STRUCTURE_DEFAULTS), so `diagnose` runs unchanged on top, every effect
acting on the learned structure.

Rungs of the bench plant (`bench_rungs`), in this order: Stribeck friction (BAM M2's term),
load-dependent friction (M3), direction-asymmetric load friction (M5's directional term: motor
side and external side weighted apart), gear play, the firmware as fitted (p-duty: its duty per
error, BAM's `error_gain_ratio`; ax12-compliance: margin, slope and punch, integer registers
searched on a grid), the servo's torque (current) limit, transport delay, and the encoder's
offset. The encoder's resolution is the plant's and is checked against the reference (the
smallest step of its readings), its noise measured on still stretches; neither is fitted.

Rungs of the leg plant (`leg_rungs`, per servo type, shared by the three joints), on top of its
M1 (torque scale, gear damping and friction, transport delay): the compliance curve as fitted
(first: a wrong curve is otherwise absorbed by the friction rungs), the rotor's inertia as
fitted (a factor on the robot description's), Stribeck friction,
load-dependent friction, its direction asymmetry, gear play on every joint (refused below one
tick of the reading). A rung may ask for its own search (`Rung.grid`, `nfev`, `starts`,
`profile`, `companion`, `fit_segments`): a leg replay costs ~50x a bench one, and the leg's
registers move the M1 optimum far. The leg plant's ladder and its measurements:
docs/design/gap-ladder.md, "The leg plant's ladder".

The floor: the winner's held-out RMSE on the reference, next to the reading's quantisation
floor resolution / sqrt(12). A floor above PROVISIONAL_RATIO times the quantisation floor is a
plant that cannot fit its reference: said in one line (`line`), and every verdict on top of it
is provisional (lab/gap/diagnose.py).
"""
from __future__ import annotations

import itertools
import math
import threading
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy.optimize import least_squares

from hal.ax12 import quantize_slope
from lab.gap.fit import FD_STEP, residuals, valid_mask
from lab.gap.lockstep import side_by_side
from lab.gap.plant import ParamSpec, Plant, Segment
from lab.gap.replay_memo import ReplayMemo
from lab.gap.segments import split, subsample

PROVISIONAL_RATIO = 5.0  # floor / quantisation floor above which the plant cannot fit its reference
LS_NFEV = 12  # least-squares evaluations per rung
MAX_FIT_SEGMENTS = 160  # every fit segment of a bench reference (replays are cheap; a subsample changed the winner)
MAX_HELD_SEGMENTS = 120
GRID_1D = 9  # starting points of a one-parameter rung (plus its neutral point)
GRID_ND = 4  # per parameter for several
STARTS = 2  # least squares runs from this many of the best starting points
GRID_STARTS = 64  # starting points replayed in one pass, at least
GRID_ROWS = 8192  # or as many as make this many rows (points x fit segments): fewer, larger passes
MIN_HELD_SEGMENTS = 4  # fewer held-out segments cannot choose a structure: the base is kept
DISCRETE_ROUNDS = 3  # register grid and continuous refit alternate at most this often
STILL_ROWS = 20  # a still stretch: the set-point constant this many rows (encoder noise)
M1 = "M1"


@dataclass(frozen=True)
class Rung:
    """One structure: its continuous parameters (calibration keys the plant reads, `start` is
    the neutral value that leaves the model below unchanged) and its integer registers searched
    on a grid (`discrete`: key, candidate values, the neutral value first)."""

    name: str
    title: str
    params: tuple[ParamSpec, ...] = ()
    discrete: tuple[tuple[str, tuple[float, ...]], ...] = ()
    neutral_from: Mapping[str, str] = field(default_factory=dict)  # param -> key whose value is its neutral start
    needs: tuple[ParamSpec, ...] = ()  # parameters freed with it when the model lacks them
    grid: int = 0  # starting points per new parameter (0: GRID_1D for one, GRID_ND for several)
    nfev: int = 0  # least-squares evaluations (0: the ladder's); a costly rung asks for fewer
    starts: int = 0  # least squares from this many best starts (0: STARTS)
    # more starts per grid point, the model's other values moved to match it (a register that
    # trades off against continuous parameters): (point, model's values) -> points
    companion: Callable[[dict, dict], list[dict]] | None = None
    # least squares from the best start of every value of this register (a profile over it),
    # instead of from the `starts` best: the best start by its SSE at the model's continuous
    # values favours the register the model below was fitted with
    profile: str | None = None
    fit_segments: int = 0  # grid and least squares on at most this many fit segments (0: all); scored on all
    # (key, least value): a fit below it is not a structure the reading can show, and the rung
    # is not kept whatever its criterion (a play under one tick buys its score elsewhere)
    resolvable: tuple[str, float] | None = None

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params) + tuple(k for k, _ in self.discrete)


def bench_rungs(plant) -> tuple[Rung, ...]:
    """The bench plant's ladder (lab/gap/bench_plant.py STRUCTURE_DEFAULTS are the keys)."""
    P = ParamSpec
    load = P("load_mu", 0.0, 0.5, 0.0, "")
    rungs = [
        Rung("stribeck", "Stribeck friction (BAM M2)",
             (P("stribeck", 0.0, 0.2, 0.0, "N.m"), P("stribeck_v", 0.02, 3.0, 0.2, "rad/s"))),
        Rung("load", "load-dependent friction (BAM M3)", (load,)),
        Rung("directional", "direction-asymmetric load friction (BAM M5: external side apart from the motor side)",
             (P("load_mu_ext", 0.0, 0.5, 0.0, ""),), neutral_from={"load_mu_ext": "load_mu"}, needs=(load,)),
        Rung("backlash", "gear play", (P("backlash", 0.0, 0.1, 0.0, "rad"),)),
    ]
    if getattr(plant, "compliance_firmware", False):
        margin, slope, punch, _ = plant.compliance
        rungs.append(Rung("compliance", "the AX-12 compliance curve as fitted (margin, slope, punch)", discrete=(
            ("compliance_margin", _first(margin, (0, 1, 2, 3, 4))),
            ("compliance_slope", _first(slope, (4, 8, 16, 32, 64, 128))),
            ("punch", _first(punch, (0, 8, 16, 32, 48, 64, 96, 128))))))
    else:
        rungs.append(Rung("firmware_gain", "the firmware's duty per error as fitted (BAM's error_gain_ratio)",
                          (P("duty_gain", 0.3, 3.0, 1.0, ""),)))
    rungs += [
        Rung("torque_limit", "the servo's torque (current) limit", (P("torque_limit", 0.05, 3.0, 3.0, "N.m"),)),
        Rung("delay", "transport delay", (P("delay", 0.0, 0.05, 0.0, "s"),)),
        Rung("offset", "encoder offset (gravity's zero against the reading's)", (P("offset", -0.2, 0.2, 0.0, "rad"),)),
    ]
    return tuple(rungs)


def leg_rungs(plant) -> tuple[Rung, ...]:
    """The leg plant's ladder (lab/gap/leg_plant.py STRUCTURE_DEFAULTS are the keys), every
    number per servo type, shared by the three joints: the firmware's compliance curve as
    fitted (margin, slope, punch: integer registers on a grid; first, as a wrong curve is
    otherwise absorbed by the friction rungs), the rotor's inertia (a factor on the robot
    description's reflected inertia: a unit's own, which a loose joint's limit cycle depends
    on), Stribeck gear friction (the world's Stribeck
    law), load-dependent gear friction (the world's load law: per N*m of motor torque), its
    direction asymmetry (the links' load on the joint weighted apart, BAM M5's directional
    term), gear play on every joint (last: with play every replay runs at 1 kHz with the
    start-state fit). The base M1 is the plant's calibration (torque scale, gear damping and
    friction, transport delay); the encoder is checked, not fitted."""
    P = ParamSpec
    load = P("load_mu", 0.0, 0.3, 0.0, "")
    margin, slope, punch = plant.compliance
    scale = next(p for p in plant.calibration_params() if p.name == "torque_scale")
    nominal = {p.name: p.start for p in plant.calibration_params()}

    def register_starts(point: dict, values: dict) -> list[dict]:
        """Registers move the M1 optimum far (a softer curve reads as a delay, a stiffer as
        torque scale): the grid point also from the plant's nominal M1 values, and with the
        torque scale that keeps the model's drive per tick of error (the slope's register
        and the scale trade off), with the model's delay and with none (the leg's delay is
        whole 2 ms steps: least squares does not move it)."""
        below = values.get("compliance_slope", math.nan)
        below = slope if math.isnan(below) else below
        ratio = quantize_slope(point["compliance_slope"]) / quantize_slope(below)
        kept = float(np.clip(values["torque_scale"] * ratio, scale.lo, scale.hi))
        return [dict(point, **nominal)] + [dict(point, torque_scale=kept, delay=d) for d in dict.fromkeys((point["delay"], 0.0))]

    def inertia_starts(point: dict, values: dict) -> list[dict]:
        """A rotor's inertia trades off against the drive and the gear (the rotor dominates the
        leg's inertia, so torque, damping and friction all over the inertia is nearly the same
        leg): the grid point also with the model's torque scale, damping and friction scaled as
        the inertia is, so the fit starts in that valley."""
        ratio = point["armature"] / values.get("armature", 1.0)
        moved = {}
        for p in plant.calibration_params():
            if p.name in ("torque_scale", "damping", "friction"):
                moved[p.name] = float(np.clip(values[p.name] * ratio, p.lo, p.hi))
        return [dict(point, **moved)]

    return (
        # first: the firmware's curve is the leg's largest structural unknown, and the friction
        # rungs absorb a wrong one (docs/design/gap-ladder.md, "The leg plant's ladder")
        Rung("compliance", "the AX-12 compliance curve as fitted (margin, slope, punch)", discrete=(
            ("compliance_margin", _first(margin, (0, 1, 2, 3, 4))),
            ("compliance_slope", _first(slope, (8, 16, 32, 64, 128))),
            ("punch", _first(punch, (0, 16, 32, 48, 64, 96, 128)))),
             companion=register_starts, profile="compliance_slope", nfev=10),
        Rung("armature", "the servo's rotor inertia as fitted (times the robot description's)",
             (P("armature", 0.5, 2.0, 1.0, ""),), companion=inertia_starts),
        Rung("stribeck", "Stribeck gear friction (BAM M2)",
             (P("stribeck", 0.0, 0.3, 0.0, "N*m"), P("stribeck_v", 0.02, 1.0, 0.1, "rad/s"))),
        Rung("load", "load-dependent gear friction (BAM M3: per N*m of motor torque)", (load,)),
        Rung("directional", "direction-asymmetric load friction (BAM M5: the links' load apart from the motor's torque)",
             (P("load_mu_ext", -0.3, 0.3, 0.0, ""),), needs=(load,)),
        # with play every replay runs at 1 kHz with the start-state fit (~10x a rigid one):
        # a coarse grid and a short refit from the best start, on 12 fit segments; a play
        # under one tick is refused (on our own world's reference 0.4 mrad won by the 1 kHz
        # step's accuracy, not by any play)
        Rung("backlash", "gear play (every joint)", (P("backlash", 0.0, 0.03, 0.0, "rad"),), grid=3, nfev=4, starts=1,
             fit_segments=12, resolvable=("backlash", float(plant.resolution))),
    )


def _first(value, values) -> tuple[float, ...]:
    return (float(value),) + tuple(float(v) for v in values if v != value)


def rungs_for(plant) -> tuple[Rung, ...]:
    """The plant's structure rungs: its own `structure_rungs()`, the bench plant's, else none
    (the plant is calibrated as before, lab/gap/fit.py `calibrate`)."""
    base = getattr(plant, "plant", plant)  # through a ReplayMemo
    own = getattr(base, "structure_rungs", None)
    if own is not None:
        return tuple(own())
    from lab.gap.bench_plant import BenchPlant

    return bench_rungs(base) if isinstance(base, BenchPlant) else ()


@dataclass
class _Model:
    rungs: tuple[str, ...]
    specs: list[ParamSpec]  # continuous parameters fitted
    values: dict[str, float]  # every fitted value (continuous and discrete)
    discrete: tuple[str, ...] = ()
    fit_sse: float = math.inf
    fit_rmse: float = math.nan
    held_rmse: float = math.nan
    held_mse: float = math.nan
    criterion: float = math.inf

    @property
    def k(self) -> int:
        return len(self.specs) + len(self.discrete)


class _Scorer:
    """Replays, residuals and the criterion on the fit and held-out parts."""

    def __init__(self, plant: Plant, fit: Sequence[Segment], held: Sequence[Segment]):
        self.plant = ReplayMemo(getattr(plant, "plant", plant))  # its own memo, freed with the ladder
        self.fit, self.held = list(fit), list(held)
        self.held_valid = valid_mask(self.held)
        self.fit_valid = valid_mask(self.fit)
        self.n_eff = len(self.held) * len(tuple(plant.joints))
        self.replays = 0
        self._counting = threading.Lock()  # fits side by side count into the same scorer

    def residuals(self, segments, calibrations: Sequence[Mapping[str, float]]) -> list[np.ndarray]:
        self.count(len(calibrations))
        sims = self.plant.simulate_pairs(segments, [(c, []) for c in calibrations])
        return [residuals(s, segments) for s in sims]

    @staticmethod
    def mse(r: np.ndarray, valid) -> float:
        n = r.size if valid is None else max(int(valid.sum()), 1)
        return float(np.sum(r * r) / n)

    def criterion(self, held_mse: float, k: int) -> float:
        n = max(self.n_eff, 1)
        return n * math.log(max(held_mse, 1e-18)) + k * math.log(n)

    def on(self, n: int) -> "_Scorer":
        """The same scorer with its fit part subsampled to at most n segments (0: all)."""
        if not n or n >= len(self.fit):
            return self
        sub = _Scorer.__new__(_Scorer)
        sub.__dict__.update(self.__dict__)
        sub.fit = subsample(self.fit, n)
        sub.fit_valid = valid_mask(sub.fit)
        sub.parent, sub._counting = self, threading.Lock()
        return sub

    def through(self, plant) -> "_Scorer":
        """The same scorer replaying through `plant` (a fit's view in `side_by_side`),
        counting its replays here too."""
        own = _Scorer.__new__(_Scorer)
        own.__dict__.update(self.__dict__)
        own.plant, own.parent, own.replays, own._counting = plant, self, 0, threading.Lock()
        return own

    def count(self, k: int) -> None:
        with self._counting:
            self.replays += k
        if getattr(self, "parent", None) is not None:
            self.parent.count(k)

    def score(self, m: _Model) -> _Model:
        r_fit = self.residuals(self.fit, [m.values])[0]
        r_held = self.residuals(self.held, [m.values])[0]
        m.fit_sse = float(np.sum(r_fit * r_fit))
        m.fit_rmse = math.sqrt(self.mse(r_fit, self.fit_valid))
        m.held_mse = self.mse(r_held, self.held_valid)
        m.held_rmse = math.sqrt(m.held_mse)
        m.criterion = self.criterion(m.held_mse, m.k) if np.isfinite(m.held_mse) else math.inf
        return m


def _least_squares(sc: _Scorer, specs: list[ParamSpec], values: dict[str, float], nfev: int) -> dict[str, float]:
    """Bounded least squares of `specs` on the fit part from `values` (normalised coordinates,
    forward differences batched in one replay, as lab/gap/fit.py); never returns a point worse
    than its start."""
    if not specs:
        return dict(values)
    lo = np.array([s.lo for s in specs])
    span = np.array([s.hi - s.lo for s in specs])

    def cal(u):
        out = dict(values)
        out.update({s.name: float(x) for s, x in zip(specs, lo + np.clip(u, 0, 1) * span)})
        return out

    def points(u):
        steps = [FD_STEP if u[i] + FD_STEP <= 1.0 else -FD_STEP for i in range(len(u))]
        return [u] + [u + np.eye(len(u))[i] * steps[i] for i in range(len(u))], steps

    def run(u, all_points: bool):
        us, steps = points(u)
        rs = sc.residuals(sc.fit, [cal(x) for x in us])  # the Jacobian's sets replayed with the point
        return [r.ravel() for r in (rs if all_points else rs[:1])], steps

    def fun(u):
        r = run(u, True)[0][0]
        return np.where(np.isfinite(r), r, 1e3)

    def jac(u):
        rs, steps = run(u, True)
        rs = [np.where(np.isfinite(r), r, 1e3) for r in rs]
        return np.column_stack([(rs[i + 1] - rs[0]) / steps[i] for i in range(len(u))])

    u0 = np.clip(np.array([(values[s.name] - s.lo) / (s.hi - s.lo) for s in specs]), 0.0, 1.0)
    c0 = float(np.sum(fun(u0) ** 2))
    try:
        res = least_squares(fun, u0, jac=jac, bounds=(0.0, 1.0), method="trf", max_nfev=nfev,
                            xtol=1e-4, ftol=1e-4)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return cal(u0)
    return cal(res.x) if 2 * res.cost <= c0 else cal(u0)


def _starts(rung: Rung, new: list[ParamSpec], values: dict[str, float], companions: bool = True) -> list[dict[str, float]]:
    """Starting points of a rung: its neutral point (the model below, unchanged) first, then a
    coarse grid over its new parameters, the others at the model's values."""
    neutral = dict(values)
    for p in new:
        neutral[p.name] = values.get(rung.neutral_from.get(p.name, ""), p.start) if p.name in rung.neutral_from else p.start
        neutral[p.name] = float(np.clip(neutral[p.name], p.lo, p.hi))
    for key, options in rung.discrete:
        neutral[key] = options[0]
    axes = []
    for p in new:
        n = rung.grid or (GRID_1D if len(new) == 1 else GRID_ND)
        axes.append([p.lo + (i + 0.5) / n * (p.hi - p.lo) for i in range(n)])
    for key, options in rung.discrete:
        axes.append(list(options))
    names = [p.name for p in new] + [k for k, _ in rung.discrete]
    out = [neutral]
    for point in itertools.product(*axes):
        v = dict(neutral)
        v.update(dict(zip(names, point)))
        out.append(v)
        if companions and rung.companion is not None:
            out.extend(c for c in rung.companion(v, values) if c != v)
    return out


def _climb(sc: _Scorer, below: _Model, rung: Rung, nfev: int) -> _Model:
    """`below` with `rung` added: the best start by fit SSE, then every continuous parameter
    refitted jointly (discrete registers kept at the start's). The refits from the chosen
    starts run side by side (`side_by_side`: each fit's own results, their replays in one pass)."""
    have = {p.name for p in below.specs}
    new = [p for p in rung.needs if p.name not in have] + [p for p in rung.params if p.name not in have]
    starts = _starts(rung, new, below.values)
    part = sc.on(rung.fit_segments)  # grid and least squares; the model is scored on all of sc
    sse = []
    chunk = max(GRID_STARTS, GRID_ROWS // max(len(part.fit), 1))
    for i in range(0, len(starts), chunk):
        for r in part.residuals(part.fit, starts[i:i + chunk]):
            s = float(np.sum(r * r))
            sse.append(s if np.isfinite(s) else math.inf)
    specs = below.specs + new
    discrete = below.discrete + tuple(k for k, _ in rung.discrete)
    nfev = rung.nfev or nfev
    order = np.argsort(sse, kind="stable")
    if rung.profile:  # the best start of each value of the profiled register
        seen: dict = {}
        for i in order:
            seen.setdefault(starts[i][rung.profile], i)
        chosen = sorted(seen.values(), key=lambda i: sse[i])
    else:
        chosen = order[:rung.starts or STARTS]

    def refit(start: dict[str, float]) -> Callable:
        def fit(plant) -> _Model:
            values = _least_squares(part.through(plant), specs, start, nfev)
            return sc.through(plant).score(_Model(below.rungs + (rung.name,), specs, values, discrete))
        return fit

    best = None
    for model in side_by_side(sc.plant, [refit(starts[i]) for i in chosen if np.isfinite(sse[i])]):
        if best is None or model.fit_sse < best.fit_sse:
            best = model
    if best is None:
        raise ArithmeticError("no starting point replays finitely")
    for _ in range(DISCRETE_ROUNDS if rung.discrete else 0):
        # integer registers and continuous parameters trade off: search the registers again
        # around the refitted continuous values, refit, until the registers stay
        grid = _starts(rung, [], dict(best.values), companions=False)
        sse = [float(np.sum(r * r)) for r in part.residuals(part.fit, grid)]
        pick = grid[int(np.nanargmin(sse))]
        if all(pick[k] == best.values[k] for k, _ in rung.discrete):
            break
        model = sc.score(_Model(best.rungs, specs, _least_squares(part, specs, pick, nfev), discrete))
        if model.fit_sse >= best.fit_sse:
            break
        best = model
    return best


def encoder_check(segments: Sequence[Segment], resolution: float) -> dict:
    """The reading as the reference shows it: the share of readings on the encoder's grid (a
    resampled log's are not, and then its resolution cannot be checked here), their smallest
    step, and the noise on still stretches (the set-point constant for STILL_ROWS rows: the
    median standard deviation; None without such stretches)."""
    meas = np.concatenate([s.meas[:, 0] for s in segments]) if segments else np.zeros(0)
    on_grid = None
    if resolution > 0 and meas.size:
        off = np.abs(meas / resolution - np.round(meas / resolution))
        on_grid = float(np.mean(off < 0.01))
    steps, noise = [], []
    for s in segments:
        m = s.meas[:, 0]
        d = np.abs(np.diff(m))
        d = d[d > 1e-9]
        if d.size:
            steps.append(float(d.min()))
        still = np.r_[True, np.abs(np.diff(s.set[:, 0])) < 1e-12]
        run = 0
        for i, ok in enumerate(still):
            run = run + 1 if ok else 0
            if run == STILL_ROWS:
                noise.append(float(np.std(m[i - STILL_ROWS + 1:i + 1])))
                run = 0
    return {"resolution_rad": resolution, "on_grid_share": on_grid,
            "observed_step_rad": min(steps) if steps else None,
            "rest_noise_rad": float(np.median(noise)) if noise else None, "still_windows": len(noise)}


def fit_ladder(plant: Plant, fit: Sequence[Segment], held: Sequence[Segment], *,
               rungs: Sequence[Rung] | None = None, nfev: int | None = None,
               progress: Callable[[float], None] | None = None) -> dict:
    """Climb the ladder on the reference's fit part, choose on its held-out part. Returns the
    JSON-ready record (`calibration.ladder`); `params` is the winner's calibration dict."""
    tick = progress or (lambda f: None)
    base = getattr(plant, "plant", plant)  # through a ReplayMemo
    # a plant may ask for a longer base fit (unless the caller sets the budget): a rung must not
    # win by refitting an M1 that had not converged
    m1_nfev = nfev or getattr(base, "ladder_m1_nfev", 0) or LS_NFEV
    nfev = nfev or LS_NFEV
    rungs = list(rungs_for(plant) if rungs is None else rungs)
    resolution = float(getattr(plant, "resolution", 0.0) or 0.0)
    sc = _Scorer(plant, fit, held)
    base_specs = list(plant.calibration_params())
    m1 = _Model((M1,), base_specs, {p.name: p.start for p in base_specs})
    m1.values = _least_squares(sc, base_specs, m1.values, m1_nfev)
    best = sc.score(m1)
    rows = [_row(best, M1, getattr(base, "m1_title", "the plant's calibration (bench: Coulomb + viscous friction, BAM M1)"), True,
                 "the base of the ladder", sc)]
    too_few = len(sc.held) < MIN_HELD_SEGMENTS
    for i, rung in enumerate(rungs):
        tick((i + 1) / (len(rungs) + 1))
        if too_few:
            rows.append({"rung": rung.name, "title": rung.title, "accepted": False,
                         "why": f"not tried: {len(sc.held)} held-out segments cannot choose a structure "
                                f"(at least {MIN_HELD_SEGMENTS})"})
            continue
        try:
            cand = _climb(sc, best, rung, nfev)
        except (ValueError, ArithmeticError, IndexError, np.linalg.LinAlgError) as exc:
            rows.append({"rung": rung.name, "title": rung.title, "accepted": False,
                         "why": f"refused: {' '.join(str(exc).split()) or type(exc).__name__}"})
            continue
        ok = cand.criterion < best.criterion
        why = (f"C {best.criterion:.1f} -> {cand.criterion:.1f} (held-out RMSE {1000 * best.held_rmse:.2f} -> "
               f"{1000 * cand.held_rmse:.2f} mrad, k {best.k} -> {cand.k})")
        if ok and rung.resolvable and cand.values.get(rung.resolvable[0], 0.0) < rung.resolvable[1]:
            ok = False
            why += (f"; not kept: {rung.resolvable[0]} {cand.values[rung.resolvable[0]]:.4g} is below "
                    f"{rung.resolvable[1]:.4g}, less than the reading can show")
        rows.append(_row(cand, rung.name, rung.title, ok, why, sc))
        if ok:
            best = cand
    quant = resolution / math.sqrt(12) if resolution > 0 else 0.0
    floor = best.held_rmse
    ratio = floor / quant if quant > 0 else math.inf
    provisional = bool(ratio > PROVISIONAL_RATIO)
    structure = "+".join(best.rungs)
    gap = math.sqrt(max(best.held_mse - quant ** 2, 0.0))
    line = (f"the nominal plant ({structure}) leaves a held-out floor of {1000 * floor:.2f} mrad on the reference, "
            f"{ratio:.1f}x the reading's quantisation floor {1000 * quant:.3f} mrad")
    line += (f": the plant cannot fit its reference; every verdict is provisional" if provisional
             else f" (within {PROVISIONAL_RATIO:g}x)")
    tick(1.0)
    m1_row = rows[0]
    return {
        "criterion": "n ln(MSE_held) + k ln(n), n = held-out segments x joints; a rung stays if it lowers it",
        "segments": {"fit": len(sc.fit), "held_out": len(sc.held), "n_eff": sc.n_eff},
        "structures": rows,
        "winner": {"structure": structure, "rungs": list(best.rungs), "k": best.k,
                   "params": dict(best.values),
                   "structure_params": {k: v for k, v in best.values.items() if k not in {p.name for p in base_specs}},
                   "fit_rmse_rad": best.fit_rmse, "held_rmse_rad": best.held_rmse},
        "m1": {"params": m1_row["params"], "held_rmse_rad": m1_row["held_rmse_rad"]},
        "params": dict(best.values),
        "floor_rad": floor,
        "floor_gap_rad": gap,
        "quantisation_floor_rad": quant,
        "floor_ratio": ratio if math.isfinite(ratio) else None,
        "provisional_ratio": PROVISIONAL_RATIO,
        "provisional": provisional,
        "encoder": encoder_check(list(fit) + list(held), resolution),
        "replays": sc.replays,
        "line": line,
    }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _row(m: _Model, name: str, title: str, accepted: bool, why: str, sc: _Scorer) -> dict:
    return {"rung": name, "title": title, "structure": "+".join(m.rungs), "k": m.k, "params": dict(m.values),
            "fit_rmse_rad": _finite(m.fit_rmse), "held_rmse_rad": _finite(m.held_rmse),
            "criterion": _finite(m.criterion), "accepted": accepted, "why": why}


def ladder_calibration(plant: Plant, ref_segments: Sequence[Segment], *, fit_limit: int = MAX_FIT_SEGMENTS,
                       held_limit: int = MAX_HELD_SEGMENTS,
                       rungs: Sequence[Rung] | None = None) -> tuple[dict, list[Segment], dict] | None:
    """For `calibrate_on`: (winner's calibration, the held-out segments its floor is measured
    on, the ladder record), or None for a plant without structure rungs."""
    rungs = list(rungs_for(plant) if rungs is None else rungs)
    if not rungs:
        return None
    fit_limit, held_limit = getattr(getattr(plant, "plant", plant), "ladder_segments", (fit_limit, held_limit))  # a costly plant's
    fit_part, held_part = split(list(ref_segments))
    fit_part, held_part = subsample(fit_part, fit_limit), subsample(held_part, held_limit)
    record = fit_ladder(plant, fit_part, held_part, rungs=rungs)
    return record["params"], held_part, record
