"""Seed 5.5-5.8: precision (Table 4, Fig. 15), generalization (Fig. 16), training-set size
(Fig. 17), training and prediction time (Fig. 18, Table 5).

Regressors are trained on the first half of vanilla (the seed's 0.5:0.5 split); the analytic
baseline is the seed's: Table 1/2 parameters, not fitted. Besides the seed's one-step cRMSE we
report the free-run cRMSE over 1 s windows (the model restarts from the measurement every 100
ticks, about a swing): a one-step score says little about how a model does when it cannot
lean on the measurement - the case of a foot held by the ground (reference contact-and-gap B).
"""
from __future__ import annotations

import os
import statistics
import time

import numpy as np

from estimator.dynamic import DynamicEstimator
from lab.training.dynamic_fit import fit_dynamic
from lab.experiments import plotting
from lab.experiments.context import COLORS, KINDS, LABELS, Context, ExperimentResult, Finding
from lab.experiments.report import fmt, md_table
from lab.metrics import predictions, prediction_score
from estimator.regressors import MIN_SAMPLES, RegressorEstimator
from lab.training.regressor_fit import train_regressor
from estimator.threshold import ThresholdEstimator

HORIZON = 100  # ticks of free run
SEED_TABLE4 = {"dynamic": 0.0633, "linear": 0.0167, "poly": 0.0166, "relu": 0.0172}
SEED_TABLE5_US = {"dynamic": 6.7, "linear": 0.3, "poly": 18.1, "relu": 8.3}
JOINTS = ("coxa", "femur", "tibia")


def _models(ctx: Context) -> dict:
    return {"dynamic": ctx.analytic(), **{k: ctx.regressor(k) for k in KINDS}}


def run_precision(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    ctx.prepare(["vanilla"])
    train, test = ctx.split("vanilla")
    models = _models(ctx)
    calibrated = fit_dynamic(train, ctx.robot)
    scores = {}
    for name, m in {**models, "dynamic_fitted": calibrated}.items():
        one, free = prediction_score(m, test), prediction_score(m, test, "free_run", HORIZON)
        scores[name] = {"one_step": one.as_dict(), "free_run": free.as_dict()}
    ctx.memo["precision"] = scores
    rows = []
    for name in ("dynamic", "linear", "poly", "relu", "dynamic_fitted"):
        s = scores[name]
        rows.append([LABELS.get(name, "analytic, k_p fitted to the training half"),
                     fmt(SEED_TABLE4.get(name)), s["one_step"]["crmse"],
                     " / ".join(f"{v:.4f}" for v in s["one_step"]["rmse"]), s["free_run"]["crmse"]])
    ana = scores["dynamic"]["one_step"]["crmse"]
    reg = {k: scores[k]["one_step"]["crmse"] for k in KINDS}
    spread = max(reg.values()) / min(reg.values())
    free_best = min(scores, key=lambda k: scores[k]["free_run"]["crmse"])
    findings = [
        Finding("In one-step cRMSE the learned regressors beat the analytic baseline (0.0633 vs ~0.017 rad, "
                "3.7x).", all(v < ana for v in reg.values()),
                f"Ours: analytic {ana:.4f} vs linear {reg['linear']:.4f}, polynomial {reg['poly']:.4f}, "
                f"ReLU {reg['relu']:.4f} rad ({ana / min(reg.values()):.1f}x for the best). All numbers are "
                "smaller than the seed's: the emulated leg has no sensor noise beyond the 10-bit quantisation, and "
                "its physics comes from the same Table 1/2 parameters as the analytic model."),
        Finding("The three regressors are about equally precise (within 4 %).", spread < 1.15,
                f"Ours: the worst is {spread:.2f}x the best"
                + (" - the ReLU net trails (early stopping on our smoother data stops it early)." if reg["relu"] == max(reg.values()) else ".")),
        Finding("In free run over 1 s the order changes:", None,
                f"the best model is {LABELS.get(free_best, 'the fitted analytic model')} "
                f"({scores[free_best]['free_run']['crmse']:.4f} rad); the regressors' free-run cRMSE is "
                + ", ".join(f"{scores[k]['free_run']['crmse']:.4f}" for k in KINDS)
                + " rad (linear, polynomial, ReLU) against the analytic "
                f"{scores['dynamic']['free_run']['crmse']:.4f} rad."),
    ]
    fig = _example_figure(models, test)
    md = "\n\n".join([
        f"Trained on the first half of vanilla ({len(train)} rows), scored on the second ({len(test)} rows). "
        "The analytic model's one-step prediction restarts every tick from the measurement, its velocity a "
        "backward difference of 10-bit positions (noisy); in free run it keeps its own smooth state. The "
        "fitted variant is `fit_dynamic` (its k_p fitted by 50-tick free run on the training half).",
        md_table(["model", "seed one-step cRMSE", "our one-step cRMSE", "our one-step RMSE c / f / t",
                  f"our free-run cRMSE ({HORIZON} ticks)"], rows),
        "{fig:precision}",
    ])
    return ExperimentResult("precision", "Model precision (Table 4, Fig. 15)", "5.5, Table 4, Fig. 15",
                            {"scores": scores, "free_run_horizon": HORIZON, "seed": {"table4_crmse": SEED_TABLE4},
                             "train_rows": len(train), "test_rows": len(test),
                             "fitted_kp": calibrated.servo.kp, "nominal_kp": models["dynamic"].servo.kp},
                            {"precision": plotting.png(fig)}, md, findings, time.perf_counter() - t0)


def _example_figure(models: dict, test, start: int = 2000, length: int = 300):
    start = max(0, min(start, len(test) - length))
    seg = test.take(slice(start, start + length))
    fig, ax = plotting.figure(10, 6.5, 3, 2, sharex=True)
    t = np.arange(len(seg)) * 0.01
    for j in range(3):
        ax[j, 0].plot(t, seg.meas[:, j], "k", lw=2, alpha=0.4, label="measured")
        ax[j, 0].plot(t, seg.set[:, j], "k:", lw=1, label="set")
    for name, m in models.items():
        p = predictions(m, seg)
        for j in range(3):
            ax[j, 0].plot(t, p[:, j], color=COLORS[name], lw=1, label=LABELS[name])
            ax[j, 1].plot(t, p[:, j] - seg.meas[:, j], color=COLORS[name], lw=1)
    for j, joint in enumerate(JOINTS):
        ax[j, 0].set_ylabel(f"{joint} [rad]")
        ax[j, 1].set_ylabel("est - real [rad]")
    ax[0, 0].legend(fontsize=7, ncol=3)
    ax[0, 0].set_title("One-step prediction, vanilla test half (seed Fig. 15)")
    ax[0, 1].set_title("Prediction error")
    ax[2, 0].set_xlabel("t [s]")
    ax[2, 1].set_xlabel("t [s]")
    return fig


def run_generalization(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    names = ctx.table3_names()
    ctx.prepare(names)
    models = _models(ctx)
    test = ctx.split("vanilla")[1]
    sets = {"vanilla (test half)": test, **{n: ctx.log(n) for n in names[1:]}}
    res = {}
    for dname, log in sets.items():
        res[dname] = {k: {"one_step": list(prediction_score(m, log).rmse),
                          "free_run_crmse": prediction_score(m, log, "free_run", HORIZON).crmse}
                      for k, m in models.items()}
    order = ("dynamic", "linear", "poly", "relu")
    fig, ax = plotting.figure(11, 4.5)
    a = ax[0, 0]
    x = np.arange(len(sets))
    for i, k in enumerate(order):
        bottom = np.zeros(len(sets))
        for j, shade in enumerate((1.0, 0.65, 0.35)):
            v = np.array([res[d][k]["one_step"][j] for d in sets])
            a.bar(x + (i - 1.5) * 0.2, v, 0.2, bottom=bottom, color=COLORS[k], alpha=shade,
                  label=LABELS[k] if j == 0 else None)
            bottom += v
    a.set_xticks(x, list(sets), rotation=20, ha="right", fontsize=8)
    a.set(ylabel="one-step cRMSE [rad] (coxa dark, femur, tibia light)", title="Modified legs (seed Fig. 16)")
    a.legend(fontsize=8)
    crmse = {d: {k: float(sum(res[d][k]["one_step"])) for k in order} for d in sets}
    rows = [[d] + [crmse[d][k] for k in order] + [res[d][k]["free_run_crmse"] for k in order] for d in sets]
    modified = list(sets)[1:]
    beaten = [d for d in modified if all(crmse[d][k] < crmse[d]["dynamic"] for k in KINDS)]
    growth = {k: {d: crmse[d][k] / crmse["vanilla (test half)"][k] for d in modified} for k in order}
    worst_poly = max(modified, key=lambda d: growth["poly"][d])
    poly_halved = growth["poly"].get("halved(t)", 0) > 1.5 * max(growth[k].get("halved(t)", 0) for k in ("linear", "relu"))
    findings = [
        Finding("The regressors generalize to the modified legs better than the analytic baseline.",
                len(beaten) == len(modified),
                f"Ours: all three regressors have a lower one-step cRMSE than the analytic model on "
                f"{len(beaten)} of {len(modified)} modified datasets."),
        Finding("The exception: the polynomial regressor degrades badly on halved(t), through its tibia.",
                poly_halved,
                f"Ours: the polynomial regressor's cRMSE grows {growth['poly'].get('halved(t)', float('nan')):.2f}x on "
                f"halved(t) (linear {growth['linear'].get('halved(t)', float('nan')):.2f}x, ReLU "
                f"{growth['relu'].get('halved(t)', float('nan')):.2f}x); its worst dataset is {worst_poly} "
                f"({growth['poly'][worst_poly]:.2f}x)."),
    ]
    md = "\n\n".join([
        "Vanilla-trained models on the modified legs (the whole of each dataset), per-joint one-step RMSE "
        f"stacked, and the free-run cRMSE over {HORIZON} ticks.",
        "{fig:generalization}",
        md_table(["dataset"] + [f"one-step {LABELS[k]}" for k in order] + [f"free-run {LABELS[k]}" for k in order], rows),
    ])
    return ExperimentResult("generalization", "Model generalization (Fig. 16)", "5.6, Fig. 16",
                            {"rmse": res, "crmse": crmse, "growth_vs_vanilla": growth, "free_run_horizon": HORIZON},
                            {"generalization": plotting.png(fig)}, md, findings, time.perf_counter() - t0)


# --- training-set size and time ---------------------------------------------------------------------------


def _size_sweep(ctx: Context) -> dict:
    """Seed 5.7/5.8: random stretches of the training half of each size, every kind trained on
    each (one at a time: the training times are part of the result)."""
    if "size_sweep" in ctx.memo:
        return ctx.memo["size_sweep"]
    ctx.prepare(["vanilla"])
    p = ctx.profile
    train, test = ctx.split("vanilla")
    rng = np.random.default_rng(7)
    out = {"seconds": list(p.size_seconds), "crmse": {k: [] for k in KINDS}, "fit_seconds": {k: [] for k in KINDS}}
    parts = []  # (size index, trial, stretch)
    for i, s in enumerate(p.size_seconds):
        m = int(round(s / train.period))
        for trial in range(p.size_trials):
            start = int(rng.integers(0, max(1, len(train) - m)))
            if m - 5 >= MIN_SAMPLES:  # our trainer refuses fewer windows
                parts.append((i, trial, train.take(slice(start, start + m))))
    # linear and polynomial here; the ReLU nets in the workers. Each training's own fit time
    # (sklearn's fit, one BLAS thread, see Context) is what Fig. 18 shows.
    models = {k: [train_regressor(part, k, 5) for _, _, part in parts] for k in ("linear", "poly")}
    models["relu"] = ctx.train_many([(part, "relu", {"history": 5, "random_state": trial}) for _, trial, part in parts])
    for k in KINDS:
        out["crmse"][k] = [[] for _ in p.size_seconds]
        out["fit_seconds"][k] = [[] for _ in p.size_seconds]
        for (i, _, _), model in zip(parts, models[k]):
            out["crmse"][k][i].append(prediction_score(model, test).crmse)
            out["fit_seconds"][k][i].append(model.training["fit_seconds"])
    for i, s in enumerate(p.size_seconds):
        ctx.say(f"  training set {s:g} s: " + ", ".join(
            f"{k} {np.median(out['crmse'][k][i]):.4f}" if out["crmse"][k][i] else f"{k} n/a" for k in KINDS))
    out["analytic_crmse"] = prediction_score(ctx.analytic(), test).crmse
    ctx.memo["size_sweep"] = out
    return out


def _first_below(seconds, groups, level):
    for s, g in zip(seconds, groups):
        if g and np.median(g) < level:
            return s
    return None


def run_training_size(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    sw = _size_sweep(ctx)
    secs = sw["seconds"]
    fig, ax = plotting.figure(8, 4.8)
    a = ax[0, 0]
    for i, k in enumerate(KINDS):
        pos = [s * (1.12 ** (i - 1)) for s in secs]
        keep = [(p_, g) for p_, g in zip(pos, sw["crmse"][k]) if g]
        plotting.boxplot(a, [g for _, g in keep], [p_ for p_, _ in keep], COLORS[k], [0.08 * p_ for p_, _ in keep], LABELS[k])
    a.axhline(sw["analytic_crmse"], color=COLORS["dynamic"], ls="--", label=LABELS["dynamic"])
    a.set(xscale="log", yscale="log", xlabel="training data [s at 100 Hz]", ylabel="one-step cRMSE [rad]",
          title="Size of the training set (seed Fig. 17)")
    a.legend(fontsize=8)
    first = {k: _first_below(secs, sw["crmse"][k], sw["analytic_crmse"]) for k in KINDS}
    rows = [[f"{s:g}"] + [float(np.median(g)) if g else None for g in (sw["crmse"][k][i] for k in KINDS)]
            for i, s in enumerate(secs)]

    def when(k):
        return f"{first[k]:g} s" if first[k] is not None else f"never up to {secs[-1]:g} s"

    findings = [
        Finding("The linear regressor beats the baseline within a few seconds of data, the polynomial a few "
                "seconds later; the ReLU net struggles to beat it even with 30 s.",
                (first["linear"] is not None and first["linear"] <= 5
                 and (first["relu"] is None or first["relu"] >= first["linear"])),
                f"Ours: the median beats the analytic baseline ({sw['analytic_crmse']:.4f} rad) from "
                f"{when('linear')} (linear), {when('poly')} (polynomial), {when('relu')} (ReLU)."),
    ]
    md = "\n\n".join([
        f"Random stretches of the vanilla training half, {ctx.profile.size_trials} trials per size, one-step "
        "cRMSE on the test half. Sizes below 0.25 s are left out: our trainer refuses fewer than 20 "
        "training windows. Below about 2 s the fits are underdetermined or nearly so (31 coefficients per "
        "joint for the linear regressor, 496 for the polynomial, from 25-195 windows), which is why their "
        "errors explode there.",
        "{fig:training_size}",
        md_table(["training data [s]", "linear median", "polynomial median", "ReLU median"], rows),
    ])
    return ExperimentResult("training-size", "Size of the training set (Fig. 17)", "5.7, Fig. 17",
                            {"seconds": secs, "crmse": sw["crmse"], "analytic_crmse": sw["analytic_crmse"],
                             "first_size_beating_analytic": first, "trials": ctx.profile.size_trials},
                            {"training_size": plotting.png(fig)}, md, findings, time.perf_counter() - t0)


def _time_calls(estimator, log, calls: int) -> float:
    """Seconds per `update` call over `calls` rows of a log, the state machine included."""
    n = min(calls, len(log) - 1)
    goals, meas = log.set, log.meas
    estimator.start_swing(0, meas[0], goals[0])
    update = estimator.update
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        update(0, goals[k - 1], meas[k], True)
    return (time.perf_counter() - t0) / n


def _time_batch(model, log) -> float:
    """The seed's Table 5 method: predicting a whole log at once, divided by its length."""
    t0 = time.perf_counter()
    predictions(model, log)
    return (time.perf_counter() - t0) / len(log)


def run_timing(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    sw = _size_sweep(ctx)
    p = ctx.profile
    test = ctx.split("vanilla")[1]
    block = test.take(slice(0, min(len(test), p.timing_calls + 1)))
    models = _models(ctx)
    estimators = {"threshold": ThresholdEstimator(), "dynamic": DynamicEstimator(models["dynamic"]),
                  **{k: RegressorEstimator(models[k]) for k in KINDS}}
    load_before = os.getloadavg()
    per_call = {k: [] for k in estimators}
    for _ in range(p.timing_runs):  # interleaved, so a burst of load hits every estimator alike
        for k, est in estimators.items():
            per_call[k].append(_time_calls(est, block, p.timing_calls))
    batch = {k: [_time_batch(models[k], block) for _ in range(max(3, p.timing_runs // 3))] for k in models}
    load_after = os.getloadavg()
    med = {k: statistics.median(v) * 1e6 for k, v in per_call.items()}
    med_batch = {k: statistics.median(v) * 1e6 for k, v in batch.items()}
    rows = [[LABELS.get(k, "fixed threshold"), fmt(SEED_TABLE5_US.get(k)), med[k], min(per_call[k]) * 1e6,
             max(per_call[k]) * 1e6, med_batch.get(k)] for k in estimators]
    fit = sw["fit_seconds"]
    fig, ax = plotting.figure(8, 4.5)
    a = ax[0, 0]
    for i, k in enumerate(KINDS):
        pos = [s * (1.12 ** (i - 1)) for s in sw["seconds"]]
        keep = [(p_, np.maximum(g, 1e-4)) for p_, g in zip(pos, fit[k]) if g]  # fit times are kept to 0.1 ms
        plotting.boxplot(a, [g for _, g in keep], [p_ for p_, _ in keep], COLORS[k], [0.08 * p_ for p_, _ in keep], LABELS[k])
    a.plot(sw["seconds"], sw["seconds"], "k:", lw=1, label="training time = data duration")
    a.set(xscale="log", yscale="log", xlabel="training data [s at 100 Hz]", ylabel="training time [s]",
          title="Training time (seed Fig. 18)")
    a.legend(fontsize=8)
    longest = {k: float(np.median(fit[k][-1])) if fit[k][-1] else None for k in KINDS}
    budget = 10_000 / 6  # µs per leg and tick if six legs share the 10 ms tick
    findings = [
        Finding("Every estimator predicts within a small fraction of the 10 ms tick.",
                all(v < budget / 10 for v in med.values()),
                f"Ours, per leg through the estimator's state machine: {', '.join(f'{k} {v:.1f}' for k, v in med.items())} "
                f"µs; six legs take at most {6 * max(med.values()) / 1000:.2f} ms of the 10 ms tick."),
        Finding("Order of Table 5: linear fastest (0.3 µs), then analytic 6.7, ReLU 8.3, polynomial 18.1 µs.",
                sorted(("dynamic", "linear", "poly", "relu"), key=lambda k: med_batch[k]) == ["linear", "dynamic", "relu", "poly"],
                "Ours, whole-log batch per row as the seed measured: "
                + ", ".join(f"{k} {med_batch[k]:.2f} µs" for k in ("linear", "poly", "relu", "dynamic"))
                + ". Our analytic model integrates 10 substeps per tick in Python (the seed's was C++); our "
                "polynomial regressor evaluates x'Qx instead of building its 465 features."),
        Finding("Training the linear and polynomial regressors takes far less time than collecting the data; "
                "the ReLU net takes orders of magnitude longer.",
                longest["relu"] is not None and longest["linear"] is not None and longest["relu"] > 10 * longest["linear"]
                and longest["poly"] < sw["seconds"][-1],
                f"Ours, for {sw['seconds'][-1]:g} s of data: linear {fmt(longest['linear'], 3)} s, polynomial "
                f"{fmt(longest['poly'], 3)} s, ReLU {fmt(longest['relu'], 3)} s (medians)."),
    ]
    md = "\n\n".join([
        f"Prediction time per leg, measured in this run: {p.timing_runs} runs of {p.timing_calls} calls of each "
        "estimator's `update` (the whole state machine: history shift, prediction, decision), interleaved; "
        f"load average {load_before[0]:.2f} before and {load_after[0]:.2f} after on {os.cpu_count()} cores. "
        "Also the seed's method: predicting the whole block at once, divided by its rows.",
        md_table(["estimator", "seed [µs]", "ours per call, median [µs]", "min", "max", "ours batch per row [µs]"], rows),
        "{fig:timing}",
    ])
    return ExperimentResult("timing", "Training and prediction time (Fig. 18, Table 5)", "5.8, Fig. 18, Table 5",
                            {"per_call_us": {k: [v * 1e6 for v in vs] for k, vs in per_call.items()},
                             "per_call_median_us": med, "batch_per_row_us": med_batch,
                             "runs": p.timing_runs, "calls": p.timing_calls,
                             "loadavg_before": list(load_before), "loadavg_after": list(load_after),
                             "fit_seconds": fit, "seconds": sw["seconds"], "seed": {"table5_us": SEED_TABLE5_US}},
                            {"timing": plotting.png(fig)}, md, findings, time.perf_counter() - t0)
