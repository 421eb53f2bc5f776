"""Seed 5.4: the meta-parameters, history size n (Fig. 13) and ReLU hidden layer size (Fig. 14).

As the seed: the vanilla dataset split 0.5:0.5, regressors trained on the first half, one-step
cRMSE on the second; the ReLU net, initialised at random, trained several times per setting.
"""
from __future__ import annotations

import time

import numpy as np

from lab.experiments import plotting
from lab.experiments.context import COLORS, LABELS, Context, ExperimentResult, Finding, subsample_windows
from lab.experiments.report import fmt, md_table
from lab.metrics import prediction_score
from lab.training.regressor_fit import train_regressor

SEED_HISTORY = 5
SEED_HIDDEN = 100
NEAR_BEST = 1.05  # "as good as the best": within 5 %


def _sweep_data(ctx: Context):
    train, test = ctx.split("vanilla")
    return subsample_windows(train, ctx.profile.sweep_windows, seed=1), test


def run_history(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    ctx.prepare(["vanilla"])
    p = ctx.profile
    train, test = _sweep_data(ctx)
    scores = {"linear": [], "poly": [], "relu": []}
    for n in p.history_sizes:
        for kind in ("linear", "poly"):
            scores[kind].append(prediction_score(train_regressor(train, kind, n), test).crmse)
        ctx.say(f"  history {n}: linear {scores['linear'][-1]:.5f}, poly {scores['poly'][-1]:.5f}")
    tasks = [(train, "relu", {"history": n, "random_state": r}) for n in p.history_sizes for r in range(p.relu_repeats)]
    relu = [prediction_score(m, test).crmse for m in ctx.train_many(tasks)]
    scores["relu"] = [relu[i * p.relu_repeats:(i + 1) * p.relu_repeats] for i in range(len(p.history_sizes))]

    hs = list(p.history_sizes)
    best = {k: hs[int(np.argmin(v))] for k, v in (("linear", scores["linear"]), ("poly", scores["poly"]))}
    best["relu"] = hs[int(np.argmin([np.median(v) for v in scores["relu"]]))]
    at5 = {}
    if SEED_HISTORY in hs:
        i = hs.index(SEED_HISTORY)
        at5 = {"linear": scores["linear"][i] / min(scores["linear"]), "poly": scores["poly"][i] / min(scores["poly"]),
               "relu": np.median(scores["relu"][i]) / min(np.median(v) for v in scores["relu"])}
    fig, ax = plotting.figure(8, 4.5)
    a = ax[0, 0]
    a.plot(hs, scores["linear"], "o-", color=COLORS["linear"], label=LABELS["linear"])
    a.plot(hs, scores["poly"], "s--", color=COLORS["poly"], label=LABELS["poly"])
    plotting.boxplot(a, scores["relu"], hs, COLORS["relu"], 0.35, f"{LABELS['relu']} ({p.relu_repeats} trainings)")
    a.set(xlabel="history size n", ylabel="one-step cRMSE [rad]", title="History size (seed Fig. 13)", yscale="log")
    a.legend(fontsize=8)
    rows = [[n, scores["linear"][i], scores["poly"][i], float(np.median(scores["relu"][i])),
             float(np.min(scores["relu"][i])), float(np.max(scores["relu"][i]))] for i, n in enumerate(hs)]
    findings = [Finding(
        f"History n = {SEED_HISTORY} is (about) the best for every regressor; longer histories do not help.",
        bool(at5) and all(v <= NEAR_BEST for v in at5.values()) if at5 else None,
        f"Ours: best n is {best['linear']} (linear), {best['poly']} (polynomial), {best['relu']} (ReLU, median)"
        + (f"; at n = 5 the cRMSE is {', '.join(f'{100 * (v - 1):.1f} %' for v in at5.values())} above each best."
           if at5 else "."))]
    md = "\n\n".join([
        f"One-step cRMSE on the vanilla test half against the history size. All kinds trained on the same "
        f"{len(train)}-row stretch of the training half; ReLU {p.relu_repeats} times per n (seed: the whole "
        "half, ReLU 10 times).",
        "{fig:history}",
        md_table(["n", "linear", "polynomial", "ReLU median", "ReLU min", "ReLU max"], rows),
    ])
    return ExperimentResult("history", "History size (Fig. 13)", "5.4.1, Fig. 13",
                            {"history": hs, "crmse": scores, "best": best, "train_rows": len(train),
                             "test_rows": len(test), "seed": {"chosen_history": SEED_HISTORY}},
                            {"history": plotting.png(fig)}, md, findings, time.perf_counter() - t0)


def run_hidden(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    ctx.prepare(["vanilla"])
    p = ctx.profile
    train, test = _sweep_data(ctx)
    sizes = list(p.hidden_sizes)
    tasks = [(train, "relu", {"history": SEED_HISTORY, "hidden": h, "random_state": r})
             for h in sizes for r in range(p.relu_repeats)]
    flat = [prediction_score(m, test).crmse for m in ctx.train_many(tasks)]
    scores = [flat[i * p.relu_repeats:(i + 1) * p.relu_repeats] for i in range(len(sizes))]
    med = [float(np.median(s)) for s in scores]
    best = sizes[int(np.argmin(med))]
    fig, ax = plotting.figure(8, 4.5)
    a = ax[0, 0]
    plotting.boxplot(a, scores, list(range(len(sizes))), COLORS["relu"], 0.5)
    a.set_xticks(range(len(sizes)), [str(s) for s in sizes])
    a.set(xlabel="hidden layer size l", ylabel="one-step cRMSE [rad]", title="ReLU hidden layer size (seed Fig. 14)")
    near = SEED_HIDDEN in sizes and med[sizes.index(SEED_HIDDEN)] <= min(med) * 1.10
    findings = [Finding(f"l = {SEED_HIDDEN} hidden neurons gives the lowest median and spread.",
                        near if SEED_HIDDEN in sizes else None,
                        f"Ours: the lowest median is at l = {best} ({fmt(min(med))} rad)"
                        + (f"; l = 100 gives {fmt(med[sizes.index(SEED_HIDDEN)])} rad." if SEED_HIDDEN in sizes else "."))]
    md = "\n\n".join([
        f"ReLU one-step cRMSE on the vanilla test half against the hidden layer size, n = {SEED_HISTORY}, "
        f"{p.relu_repeats} trainings per size on a {len(train)}-row stretch of the training half.",
        "{fig:hidden}",
        md_table(["l", "median", "min", "max"], [[s, m, min(v), max(v)] for s, m, v in zip(sizes, med, scores)]),
    ])
    return ExperimentResult("hidden", "ReLU hidden layer size (Fig. 14)", "5.4.2, Fig. 14",
                            {"hidden": sizes, "crmse": scores, "median": med, "best": best,
                             "seed": {"chosen_hidden": SEED_HIDDEN}},
                            {"hidden": plotting.png(fig)}, md, findings, time.perf_counter() - t0)
