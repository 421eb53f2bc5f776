"""The BAM protocol on the bench plant: fit on some logs, test on a log the fit never saw.

    python -m lab.gap.bench_study RUN.json ... [--plant lab/gap/plants/xl330-pendulum.toml]
        [--held-kp 800] [--json PATH] [--plot PNG]

Unlike `scarab gap`, which fits and tests within one target, this fits the whole model
(nominal and effect parameters) on runs at some P gains and tests on runs at a P gain never
seen (the runs at `held_kp`), so a model that only curve-fits the training gains is found out.
Models: nominal (BAM's M1), each effect alone, then a greedy combination. A model the plant
cannot replay (a parameter set its fit tries is not physical) is refused, with the plant's
reason in the JSON's `refused`, and the study goes on without it.

Segments, models and model selection: docs/design/bench-plant.md ("The study").
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import least_squares

from lab.gap.bam import BamFormatError, BamRun, read_bam_run, runs_to_log
from lab.gap.bench_plant import BenchPlant, BenchPlantError, load_bench_plant
from lab.gap.fit import SEARCH_ERRORS, grid_points, refusal, residuals
from lab.gap.plant import EffectSite, ParamSpec, Segment

SCHEMA = "scarab-gap-bench/1"
DEFAULT_PLANT = Path(__file__).with_name("plants") / "xl330-pendulum.toml"
WINDOW_S = 1.0  # free-run segment length
MIN_GAIN = 0.05  # a combination step must cut the test RMSE by 5 %
MAX_EFFECTS = 3
FD_STEP = 1e-3  # finite-difference step in normalised parameter units
FRICTION_LADDER = (("stribeck_friction",), ("load_friction",), ("stribeck_friction", "load_friction"))


@dataclass
class ModelFit:
    effects: tuple[str, ...]
    calibration: dict[str, float]
    params: list[tuple[EffectSite, list[float]]]
    fit_rmse: float
    test_rmse: float
    test_mae: float
    test_per_run: dict[str, float]
    evaluations: int
    seconds: float
    select_rmse: float  # what the greedy combination compares (see study's `selection`)

    @property
    def name(self) -> str:
        return "nominal" if not self.effects else "+".join(self.effects)

    def as_json(self, nominal_rmse: float) -> dict:
        return {
            "model": self.name, "effects": list(self.effects),
            "calibration": self.calibration,
            "params": [{"effect": s.effect, "site": s.site,
                        "params": {p.name: v for p, v in zip(s.params, vals)},
                        "units": {p.name: p.unit for p in s.params}} for s, vals in self.params],
            "fit_rmse_rad": self.fit_rmse, "test_rmse_rad": self.test_rmse, "test_mae_rad": self.test_mae,
            "test_rmse_per_run_rad": self.test_per_run, "select_rmse_rad": self.select_rmse,
            "shrink": 1.0 - self.test_rmse / nominal_rmse if nominal_rmse > 0 else None,
            "evaluations": self.evaluations, "fit_seconds": self.seconds,
        }


def run_segments(runs: Sequence[BamRun], period: float, window_s: float = WINDOW_S) -> list[Segment]:
    """Free-run windows of every run's torque-on samples; each carries its run's header."""
    out = []
    length = max(2, int(round(window_s / period)))
    for run in runs:
        log = runs_to_log([run])
        if abs(log.period - period) > 1e-9:
            raise BamFormatError(f"{run.path}: step {log.period:g} s, the plant runs at {period:g} s")
        meta = dict(log.meta, run=Path(run.path).name)
        for a, b in log.segment_bounds():
            for s in range(a, b, length):
                e = min(s + length, b)
                if e - s >= length // 2:
                    out.append(Segment(log.set[s:e], log.meas[s:e], float(log.t[s]), meta))
    return out


class _Problem:
    """Calibration + effect parameters in normalised units, replayed in batched passes."""

    def __init__(self, plant: BenchPlant, sites: Sequence[EffectSite]):
        self.plant, self.sites = plant, list(sites)
        self.specs: list[ParamSpec] = list(plant.calibration_params()) + [p for s in sites for p in s.params]
        self.lo = np.array([p.lo for p in self.specs])
        self.span = np.array([p.hi - p.lo for p in self.specs])
        self.evaluations = 0

    def to_u(self, x) -> np.ndarray:
        return np.clip((np.asarray(x, float) - self.lo) / self.span, 0.0, 1.0)

    def unpack(self, u):
        x = self.lo + np.clip(u, 0.0, 1.0) * self.span
        n_cal = len(self.plant.calibration_params())
        cal = {p.name: float(v) for p, v in zip(self.plant.calibration_params(), x[:n_cal])}
        effects, i = [], n_cal
        for s in self.sites:
            effects.append((s, [float(v) for v in x[i:i + len(s.params)]]))
            i += len(s.params)
        return cal, effects

    def residuals(self, us, segments) -> list[np.ndarray]:
        self.evaluations += len(us)
        sims = self.plant.simulate_variants(segments, [self.unpack(u) for u in us])
        return [residuals(sim, segments).ravel() for sim in sims]


def fit_model(plant: BenchPlant, fit: Sequence[Segment], effects: Sequence[str],
              start_cal: dict[str, float] | None = None, max_nfev: int = 40,
              start_effects: dict[str, list[float]] | None = None) -> tuple[dict, list, float, int]:
    """Jointly fit the calibration and `effects` on `fit`, starting from `start_cal` and, for
    effects already fitted in a smaller model, from `start_effects`. Returns (calibration,
    effects with values, fit RMSE rad, replays)."""
    by_name = {s.effect: s for s in plant.effect_sites()}
    sites = [by_name[e] for e in effects]
    prob = _Problem(plant, sites)
    cal0 = start_cal or {p.name: p.start for p in plant.calibration_params()}
    x_cal = [cal0[p.name] for p in plant.calibration_params()]
    # coarse grid over the effects' parameters at the starting calibration (flat cost surfaces
    # far from the answer: a torque limit above every torque, a spring at zero stiffness)
    known = start_effects or {}
    starts = [[]]
    for s in sites:
        options = [list(known[s.effect])] if s.effect in known else grid_points(s.params)
        starts = [a + b for a in starts for b in options]
    us = [prob.to_u(x_cal + pt) for pt in starts]
    costs = [float(np.sum(r * r)) for r in prob.residuals(us, fit)]
    u0 = us[int(np.argmin(costs))]

    def fun(u):
        return prob.residuals([u], fit)[0]

    def jac(u):
        steps = np.where(u + FD_STEP <= 1.0, FD_STEP, -FD_STEP)
        rs = prob.residuals([u] + [u + np.eye(len(u))[i] * steps[i] for i in range(len(u))], fit)
        return np.column_stack([(rs[i + 1] - rs[0]) / steps[i] for i in range(len(u))])

    res = least_squares(fun, u0, jac=jac, bounds=(0.0, 1.0), method="trf", max_nfev=max_nfev,
                        xtol=1e-5, ftol=1e-5)
    u = res.x if 2 * res.cost <= min(costs) else u0
    cal, eff = prob.unpack(u)
    r = fun(u)
    return cal, eff, float(np.sqrt(np.mean(r * r))), prob.evaluations


def evaluate(plant: BenchPlant, segments: Sequence[Segment], cal, effects) -> tuple[float, float, dict[str, float]]:
    sims = plant.simulate(segments, cal, effects)
    r = residuals(sims, segments)[:, 0]
    per_run: dict[str, list[np.ndarray]] = {}
    for sim, seg in zip(sims, segments):
        per_run.setdefault(str(seg.info.get("run", "?")), []).append(sim[1:, 0] - seg.meas[1:, 0])
    return (float(np.sqrt(np.mean(r * r))), float(np.mean(np.abs(r))),
            {k: float(np.sqrt(np.mean(np.concatenate(v) ** 2))) for k, v in per_run.items()})


def study(plant: BenchPlant, runs: Sequence[BamRun], held_kp: float = 800, *, window_s: float = WINDOW_S,
          singles: Sequence[str] | None = None, combine: bool = True, max_nfev: int = 40,
          selection: str = "test", progress: Callable[[float], None] | None = None) -> dict:
    """Fit on the runs whose kp differs from `held_kp`, test on the others; JSON-ready dict.

    `selection` is what the greedy combination compares models on: "test" (default) compares
    their test RMSE, BAM's own practice of comparing validation errors across its models (no
    parameter is ever fitted on the test runs); "inner" fits each model again on the fit runs
    but the highest-gain ones and validates it on those, so the test runs are seen by nothing
    but the final evaluation (on the XL-330 logs this misses the torque limit, which only
    shows at the highest gain: docs/gap-xl330.md)."""
    if selection not in ("inner", "test"):
        raise ValueError(f"selection must be 'inner' or 'test', got {selection!r}")
    tick = progress or (lambda f: None)
    fit_runs = [r for r in runs if r.kp != held_kp]
    test_runs = [r for r in runs if r.kp == held_kp]
    if not test_runs:
        raise BamFormatError(f"no run at the held-out kp={held_kp:g} (kp present: "
                             f"{', '.join(sorted({f'{r.kp:g}' for r in runs}))})")
    if not fit_runs:
        raise BamFormatError(f"every run is at kp={held_kp:g}; nothing is left to fit on")
    fit = run_segments(fit_runs, plant.period, window_s)
    test = run_segments(test_runs, plant.period, window_s)
    inner_kp = max(r.kp for r in fit_runs)
    inner_fit = run_segments([r for r in fit_runs if r.kp != inner_kp], plant.period, window_s)
    inner_val = run_segments([r for r in fit_runs if r.kp == inner_kp], plant.period, window_s)
    if selection == "inner" and not inner_fit:
        raise BamFormatError(f"selection on an inner split needs fit runs at two P-gains at least "
                             f"(all fit runs are at kp={inner_kp:g})")
    names = list(singles) if singles is not None else [s.effect for s in plant.effect_sites()]
    unknown = set(names) - {s.effect for s in plant.effect_sites()}
    if unknown:
        raise ValueError(f"unknown effect(s) {', '.join(sorted(unknown))}")

    results: dict[tuple[str, ...], ModelFit] = {}

    order = {s.effect: i for i, s in enumerate(plant.effect_sites())}

    def run_model(effects: tuple[str, ...], start_from: ModelFit | None = None) -> ModelFit:
        effects = tuple(sorted(set(effects), key=order.__getitem__))  # one key per set of effects
        if effects in results:
            return results[effects]
        t0 = time.monotonic()
        # start from every smaller model already fitted that lacks one of these effects (the
        # joint cost has local minima; which start wins is decided on the fit runs)
        bases = [results[sub] for sub in (tuple(e for e in effects if e != drop) for drop in effects)
                 if sub in results] if len(effects) > 1 else []
        if start_from is not None and start_from not in bases:
            bases.append(start_from)
        bases = bases or [nominal_fit]
        best_fit, n = None, 0
        for base in bases:
            known = {s.effect: vals for s, vals in base.params} if base else {}
            got = fit_model(plant, fit, effects, base.calibration if base else None, max_nfev, known)
            n += got[3]
            if best_fit is None or got[2] < best_fit[2]:
                best_fit = got
        cal, eff, fit_rmse, _ = best_fit
        rmse, mae, per_run = evaluate(plant, test, cal, eff)
        select = rmse
        if selection == "inner":
            ical, ieff, _, n_inner = fit_model(plant, inner_fit, effects, cal, max_nfev,
                                               {s.effect: vals for s, vals in eff})
            select = evaluate(plant, inner_val, ical, ieff)[0]
            n += n_inner
        results[effects] = ModelFit(effects, cal, eff, fit_rmse, rmse, mae, per_run, n,
                                    time.monotonic() - t0, select)
        return results[effects]

    refused: dict[tuple[str, ...], str] = {}

    def try_model(effects: tuple[str, ...], start_from: ModelFit | None = None) -> ModelFit | None:
        """run_model, or None with the model refused if the plant cannot replay a set its fit tries."""
        key = tuple(sorted(set(effects), key=order.__getitem__))
        if key in refused:
            return None
        try:
            return run_model(effects, start_from)
        except SEARCH_ERRORS as exc:
            refused[key] = refusal(exc)
            return None

    nominal_fit = None
    try:
        nominal = nominal_fit = run_model(())
    except SEARCH_ERRORS as exc:
        raise BenchPlantError(f"bench plant {plant.name} cannot replay its nominal model: {refusal(exc)}") from None
    total = len(names) + (len(FRICTION_LADDER) if combine else 0) + (MAX_EFFECTS * len(names) if combine else 0)
    done = 1
    for name in names:
        try_model((name,))
        done += 1
        tick(done / total)
    steps = []
    if combine:
        for ladder in FRICTION_LADDER:
            if all(e in names for e in ladder):
                try_model(tuple(ladder))
        best = min((results[(n,)] for n in names if (n,) in results), key=lambda m: m.select_rmse, default=nominal)
        if best.select_rmse < nominal.select_rmse * (1 - MIN_GAIN):
            steps.append(best.name)
            while len(best.effects) < MAX_EFFECTS:
                trials = [m for n in names if n not in best.effects
                          if (m := try_model(tuple(best.effects) + (n,), best)) is not None]
                done += 1
                tick(min(1.0, done / total))
                if not trials:
                    break
                nxt = min(trials, key=lambda m: m.select_rmse)
                if nxt.select_rmse >= best.select_rmse * (1 - MIN_GAIN):
                    break
                best = nxt
                steps.append(best.name)
        # the friction ladder on top of the chosen non-friction effects (BAM's M1 -> M4)
        base = tuple(e for e in best.effects if e not in ("stribeck_friction", "load_friction"))
        if base:
            for ladder in FRICTION_LADDER:
                if all(e in names for e in ladder):
                    try_model(base + tuple(ladder), results.get(base))
    tick(1.0)
    ranked = sorted(results.values(), key=lambda m: m.test_rmse)
    chosen = next(m for m in ranked if m.name == steps[-1]) if steps else nominal
    return {
        "schema": SCHEMA,
        "plant": plant.name,
        "plant_description": plant.describe(),
        "protocol": {"fit_kp": sorted({r.kp for r in fit_runs}), "test_kp": held_kp, "window_s": window_s,
                     "fit_runs": [Path(r.path).name for r in fit_runs],
                     "test_runs": [Path(r.path).name for r in test_runs],
                     "fit_segments": len(fit), "test_segments": len(test),
                     "selection": ("greedy steps compared on kp=" + f"{inner_kp:g}" + " after fitting on the lower gains"
                                   if selection == "inner" else "greedy steps compared on the test runs"),
                     "metric": "free-run replay residual sim - meas (rad), row 0 of each segment left out"},
        "nominal": nominal.as_json(nominal.test_rmse),
        "models": [m.as_json(nominal.test_rmse) for m in ranked],
        "refused": [{"model": "+".join(k), "effects": list(k), "reason": why} for k, why in refused.items()],
        "combination_steps": steps,
        "verdict": {"effects": list(chosen.effects), "test_rmse_rad": chosen.test_rmse,
                    "shrink": 1.0 - chosen.test_rmse / nominal.test_rmse},
    }


def markdown_table(result: dict) -> str:
    """The per-model table of the report (degrees)."""
    rows = ["| model | params | fit RMSE (°) | kp=800 RMSE (°) | kp=800 MAE (°) | shrink vs nominal |",
            "|---|---|---:|---:|---:|---:|"]
    for m in result["models"]:
        params = "; ".join(f"{p['effect']}: " + ", ".join(f"{k}={v:.3g}" for k, v in p["params"].items())
                           for p in m["params"]) or "—"
        rows.append(f"| {m['model']} | {params} | {math.degrees(m['fit_rmse_rad']):.2f} | "
                    f"{math.degrees(m['test_rmse_rad']):.2f} | {math.degrees(m['test_mae_rad']):.2f} | "
                    f"{100 * m['shrink']:.0f} % |")
    return "\n".join(rows)


def plot_before_after(plant: BenchPlant, runs: Sequence[BamRun], result: dict, path: str | Path,
                      window_s: float = WINDOW_S) -> None:
    """Measured vs simulated on the held-out runs, nominal and chosen model (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_key = {s.effect: s for s in plant.effect_sites()}
    chosen = next((m for m in result["models"] if m["effects"] == result["verdict"]["effects"]), result["nominal"])
    models = [("nominal (Coulomb-viscous)", result["nominal"]), (f"with {chosen['model']}", chosen)]
    test_runs = [r for r in runs if r.kp == result["protocol"]["test_kp"]]
    fig, axes = plt.subplots(len(test_runs), 1, figsize=(10, 2.4 * len(test_runs)), squeeze=False)
    for ax, run in zip(axes[:, 0], test_runs):
        segs = run_segments([run], plant.period, window_s)
        t = np.concatenate([s.t0 + plant.period * np.arange(len(s)) for s in segs])
        ax.plot(t, np.degrees(np.concatenate([s.set[:, 0] for s in segs])), color="0.75", lw=1, label="goal")
        ax.plot(t, np.degrees(np.concatenate([s.meas[:, 0] for s in segs])), color="k", lw=1.2, label="measured")
        for (label, m), color in zip(models, ("tab:red", "tab:blue")):
            eff = [(by_key[p["effect"]], list(p["params"].values())) for p in m["params"]]
            sims = plant.simulate(segs, m["calibration"], eff)
            ax.plot(t, np.degrees(np.concatenate([s[:, 0] for s in sims])), color=color, lw=1,
                    label=f"{label}: RMSE {math.degrees(m['test_rmse_per_run_rad'][Path(run.path).name]):.1f}°")
        ax.set_title(f"{run.meta.get('trajectory', '?')} (kp={run.kp:g}, held out)", fontsize=9)
        ax.set_ylabel("deg")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel(f"s (free-run segments of {window_s:g} s, each started from the measured state)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    from scarabd.cliutil import Progress, UserError, check_output_path, write_json_atomic

    ap = argparse.ArgumentParser(prog="python -m lab.gap.bench_study",
                                 description="Fit a bench plant on runs at some P-gains, test on another (BAM protocol).")
    ap.add_argument("runs", nargs="+", help="BAM run files (.json)")
    ap.add_argument("--plant", default=str(DEFAULT_PLANT), help="bench plant TOML")
    ap.add_argument("--held-kp", type=float, default=800.0, help="P-gain register of the test runs")
    ap.add_argument("--window", type=float, default=WINDOW_S, help="free-run segment length, s")
    ap.add_argument("--selection", choices=("test", "inner"), default="test",
                    help="what greedy combination steps are compared on: the test runs (default, as BAM) "
                         "or an inner split of the fit runs")
    ap.add_argument("--json", help="write scarab-gap-bench/1 JSON here")
    ap.add_argument("--plot", help="write the before/after PNG here")
    args = ap.parse_args(argv)
    try:
        for p in (args.json, args.plot):
            check_output_path(p)
        if not (math.isfinite(args.window) and 0.1 <= args.window <= 10):
            raise UserError(f"--window must be in [0.1, 10] s, got {args.window}")
        plant = load_bench_plant(args.plant)
        runs = [read_bam_run(p) for p in args.runs]
        progress = Progress("bench study")
        result = study(plant, runs, args.held_kp, window_s=args.window, selection=args.selection,
                       progress=progress)
        progress.done()
    except (UserError, BamFormatError, BenchPlantError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(markdown_table(result))
    for r in result["refused"]:
        print(f"refused {r['model']}: {r['reason']}")
    v = result["verdict"]
    print(f"\nverdict: {' + '.join(v['effects']) or 'none'}: kp={args.held_kp:g} RMSE "
          f"{math.degrees(result['nominal']['test_rmse_rad']):.2f}° -> {math.degrees(v['test_rmse_rad']):.2f}° "
          f"({100 * v['shrink']:.0f} % shrink)")
    if args.json:
        write_json_atomic(args.json, result)
    if args.plot:
        plot_before_after(plant, runs, result, args.plot, args.window)
    return 0


if __name__ == "__main__":
    sys.exit(main())
