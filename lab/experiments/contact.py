"""Seed 5.9 (contact trials T1-T6, Table 6, Fig. 19-21) and 5.10 (deployment).

Contact trials: the LF foot runs a 10 cm circle in 1 s on the block, free (T1), into a slab met
7.5 / 4.5 / 1.5 cm above the circle's lowest point (T2-T4), or with the femur meeting a slab
while it rises (T5, T6). Offline detection as in the seed: each estimator is replayed over the
trial from its first row (one swing) and a contact is declared when the summed joint error
exceeds e_thld = 0.044 rad (e'_thld = 0.166 rad for the ReLU net, Fig. 21).

Contact visibility: the trials share their commands with the free T1, so how far the obstacle
holds the leg from where it would be is known, d[k] = sum_j |meas_free[k, j] - meas[k, j]|. A model
of free motion has an error of about d during a contact; a one-step model that follows the
blocked measurement has far less. Visibility = median over the contact rows (where d > 0.02 rad)
of sum_j |error_j| / d: the share of the blocked displacement the estimator's error shows.

Deployment: (a) the deployment triangle on the block, free and with the ground 1-4 cm above
the stance edge, the estimator restarted at the apex of every loop (a swing start) and deciding
with its own margins, as deployed; (b) the real thing, walks over rough terrain with each
estimator in the adaptive gait, scored against the world's ground truth (`scarab walk`).
"""
from __future__ import annotations

import time

import numpy as np

from estimator.dynamic import DynamicEstimator
from lab.experiments import plotting
from lab.experiments.context import COLORS, KINDS, LABELS, Context, ExperimentResult, Finding
from lab.experiments.replay import replay, score
from lab.experiments.report import fmt, md_table
from estimator.registry import PerLegEstimator
from estimator.regressors import RegressorEstimator
from estimator.threshold import ThresholdEstimator
from gait.robot import LEG_NAMES

SEED_THLD = 0.044
SEED_RELU_THLD = 0.166
SEED_T1_CRMSE = {"linear": 0.006, "poly": 0.008, "relu": 0.026}
LEAD = 10  # rows at rest before a trial's motion (lab/datasets.py)
ORDER = ("dynamic", "linear", "poly", "relu")
MIN_DISPLACEMENT = 0.02  # rad summed over the joints: below, the ratio is mostly quantisation


def visibility(error_sum: np.ndarray, meas: np.ndarray, free_meas: np.ndarray, contact: np.ndarray):
    """(ratios, median): sum |error| / blocked displacement over the contact rows (module doc)."""
    d = np.abs(free_meas - meas).sum(axis=1)
    rows = contact & (d > MIN_DISPLACEMENT)
    ratios = error_sum[rows] / d[rows]
    return ratios, (float(np.median(ratios)) if len(ratios) else None)


def _estimator(model):
    return DynamicEstimator(model) if model.kind == "dynamic" else RegressorEstimator(model)


def _models(ctx: Context) -> dict:
    return {"dynamic": ctx.analytic(), **{k: ctx.regressor(k) for k in KINDS}}


def run_contact(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    trials = ctx.trial_names()
    ctx.prepare(trials + ["vanilla"])
    models = _models(ctx)
    free = ctx.log(trials[0])
    res: dict = {}
    series: dict = {}
    vis_all = {k: [] for k in ORDER}
    for t in trials:
        log = ctx.log(t)
        truth = log.contact
        res[t] = {"rows": len(log), "contact_rows": int(truth.sum())}
        series[t] = {"truth": truth}
        for k, m in models.items():
            r = replay(_estimator(m), log, "LF", sum_threshold=SEED_THLD)
            own = replay(_estimator(m), log, "LF")
            ratios, vis = visibility(r.error_sum, log.meas, free.meas, truth)
            vis_all[k].extend(ratios.tolist())
            entry = {"seed_rule": score(r.flag, truth), "own_margins": score(own.flag, truth), "visibility": vis,
                     "first_flag_row": _first(r.flag), "crmse": float(np.sqrt((r.error[LEAD:] ** 2).mean(axis=0)).sum())}
            if k == "relu":
                r2 = replay(_estimator(m), log, "LF", sum_threshold=SEED_RELU_THLD)
                entry["relu_rule"] = score(r2.flag, truth)
                entry["first_flag_row_relu_rule"] = _first(r2.flag)
                series[t]["relu_flag_relu_rule"] = r2.flag
            res[t][k] = entry
            series[t][k] = (r.error_sum, r.flag)
    onset = {t: (res[t]["dynamic"]["seed_rule"]["event_rows"] or [[None]])[0][0] for t in trials}
    collide = trials[1:]
    late = {k: [res[t][k]["seed_rule"]["latency_ticks"]["median"] for t in collide] for k in ORDER}
    few_later = all(d is not None and d - (late["dynamic"][i] or 0) <= 3
                    for k in ("linear", "poly") for i, d in enumerate(late[k]))
    t1 = res[trials[0]]
    relu_early = t1["relu"]["first_flag_row"] is not None and t1["relu"]["first_flag_row"] - LEAD <= 20
    sustained = {k: float(np.mean([res[t][k]["seed_rule"]["sustained_recall"] for t in collide])) for k in ORDER}
    vis = {k: float(np.median(v)) if v else None for k, v in vis_all.items()}
    relu_rule_recall = float(np.mean([res[t]["relu"]["relu_rule"]["recall"] for t in collide]))
    findings = [
        Finding("The linear and polynomial regressors detect each collision at most a few samples after the "
                "analytic baseline.", few_later,
                "Ours, detection latency in ticks after the first contact row, T2-T6: " + "; ".join(
                    f"{LABELS[k]} {', '.join('-' if d is None else f'{d:g}' for d in late[k])}" for k in ORDER)
                + " (a flag already up when the contact begins counts as latency 0)."),
        Finding("With e_thld = 0.044 rad the ReLU regressor fires early in the collision-free T1 (within its "
                "first 20 ticks, here).", relu_early,
                f"Ours: the ReLU net's first T1 flag is at row {fmt(t1['relu']['first_flag_row'])} "
                f"(the circle starts at row {LEAD}); T1 false alarms at 0.044 rad: "
                + ", ".join(f"{LABELS[k]} {t1[k]['seed_rule']['false_alarms']}" for k in ORDER)
                + ". The analytic model's own free-run error on this fast circle is close to 0.044 rad, so it "
                "false-alarms too: the seed's hand-tuned threshold does not carry over to our leg."),
        Finding("On T1 the ReLU net's cRMSE (0.026 rad) is over three times the linear (0.006) and polynomial "
                "(0.008) regressors'.",
                t1["relu"]["crmse"] > 3 * max(t1["linear"]["crmse"], t1["poly"]["crmse"]),
                f"Ours: ReLU {t1['relu']['crmse']:.4f}, linear {t1['linear']['crmse']:.4f}, polynomial "
                f"{t1['poly']['crmse']:.4f}, analytic {t1['dynamic']['crmse']:.4f} rad."),
        Finding("A separate e'_thld = 0.166 rad makes the ReLU net usable, though some collisions are missed.", None,
                f"Ours: at 0.166 rad the ReLU net detects {100 * relu_rule_recall:.0f} % of the T2-T6 collisions, "
                f"with {t1['relu']['relu_rule']['false_alarms']} false alarms on T1."),
        Finding("(The question we set out to answer.) The linear regressor, the one the seed deployed, misses sustained "
                "contacts: it follows the blocked measurement, so its error does not show how far the obstacle "
                "holds the leg.",
                vis["linear"] is not None and vis["dynamic"] is not None and vis["linear"] < 0.5 * vis["dynamic"],
                "Ours, visibility (median share of the blocked displacement in the error, T2-T6): " + ", ".join(
                    f"{LABELS[k]} {fmt(vis[k], 2)}" for k in ORDER) + ". Yet the share of contact rows flagged at "
                "0.044 rad is " + ", ".join(f"{LABELS[k]} {100 * sustained[k]:.0f} %" for k in ORDER)
                + ": this circle's goals move 3 mm per tick, so even the one goal step a regressor still "
                "expects the leg to make exceeds the threshold. At walking speed it does not (deployment)."),
        Finding("The polynomial and ReLU regressors share that blindness.",
                all(vis[k] is not None and vis[k] < 0.5 * vis["dynamic"] for k in ("poly", "relu")),
                f"Ours: the ReLU net shows {fmt(vis['relu'], 2)} of the displacement; the polynomial regressor's "
                f"error is {fmt(vis['poly'], 2)} times it - not because it models the contact but because it "
                "extrapolates wildly on inputs (a still leg, moving goals) it never saw."),
    ]
    table = []
    for t, (_, _, desc) in zip(trials, _trial_texts()):
        row = [t, desc, res[t]["contact_rows"], fmt(onset[t])]
        for k in ORDER:
            sr = res[t][k]["seed_rule"]
            lat = sr["latency_ticks"]["median"]
            v = res[t][k]["visibility"]
            row.append(f"{'-' if lat is None else f'{lat:g}'} / {100 * (sr['sustained_recall'] or 0):.0f} % / "
                       f"{sr['false_alarms']} / {'-' if v is None else f'{v:.2f}'}")
        table.append(row)
    figs = {"contact": _trial_figure(trials, series, res, relu_rule=False),
            "contact_relu": _trial_figure(trials, series, res, relu_rule=True),
            "contact_hist": _hist_figure(series[trials[0]])}
    md = "\n\n".join([
        "Each trial is 120 rows: 10 at rest, the 100-tick circle, 10 at rest. Per estimator: detection latency "
        "[ticks] / share of contact rows flagged / false alarms / visibility, with the seed's summed-error rule at "
        "0.044 rad (the estimators' own per-joint margins are in the JSON). Dashed lines in the figure: each "
        "estimator's detection; dots on the top edge: its flags.",
        md_table(["trial", "seed description", "contact rows", "first contact row"] + [LABELS[k] for k in ORDER], table),
        "{fig:contact}",
        f"The seed's Fig. 21: the ReLU net with its own threshold, {SEED_RELU_THLD} rad.",
        "{fig:contact_relu}",
        "Summed prediction errors of the collision-free T1 (seed Fig. 20):",
        "{fig:contact_hist}",
    ])
    return ExperimentResult("contact", "Contact detection, trials T1-T6 (Table 6, Fig. 19-21)",
                            "5.9, Table 6, Fig. 19-21",
                            {"trials": res, "threshold": SEED_THLD, "relu_threshold": SEED_RELU_THLD,
                             "sustained_recall": sustained, "visibility": vis, "seed": {"t1_crmse": SEED_T1_CRMSE}},
                            {k: plotting.png(v) for k, v in figs.items()}, md, findings, time.perf_counter() - t0)


def _trial_texts():
    from lab.datasets import TRIALS

    return TRIALS


def _first(flag) -> int | None:
    i = np.flatnonzero(flag)
    return int(i[0]) if len(i) else None


def _trial_figure(trials, series, res, relu_rule: bool):
    fig, ax = plotting.figure(11, 6.5, 2, 3, sharey=True)
    for a, t in zip(ax.ravel(), trials):
        s = series[t]
        x = np.arange(len(s["truth"]))
        a.fill_between(x, 0, 1, where=s["truth"], color="0.85", step="mid", transform=a.get_xaxis_transform(),
                       label="ground-truth contact")
        events = res[t]["dynamic"]["seed_rule"]["event_rows"]
        for i, k in enumerate(ORDER):
            err, flag = s[k]
            if relu_rule and k == "relu":
                flag = s["relu_flag_relu_rule"]
            a.plot(x, err, color=COLORS[k], lw=1, label=LABELS[k])
            a.plot(x[flag], np.full(flag.sum(), 1.9 - 0.25 * i), ".", color=COLORS[k], ms=2)
            for start, end in events:
                hit = np.flatnonzero(flag[start:end + 4])
                if len(hit):
                    a.axvline(start + hit[0], color=COLORS[k], ls="--", lw=1)
        a.axhline(SEED_THLD, color="k", lw=0.8, ls=":")
        if relu_rule:
            a.axhline(SEED_RELU_THLD, color=COLORS["relu"], lw=0.8, ls=":")
        a.set(title=t, yscale="log", ylim=(1e-4, 2.2), xlabel="row (10 ms)")
    ax[0, 0].set_ylabel("sum |est - real| [rad]")
    ax[1, 0].set_ylabel("sum |est - real| [rad]")
    ax[0, 0].legend(fontsize=7)
    return fig


def _hist_figure(s):
    fig, ax = plotting.figure(8, 3.8)
    a = ax[0, 0]
    bins = np.linspace(0, 0.2, 41)
    for k in ORDER:
        a.hist(s[k][0][LEAD:], bins=bins, histtype="step", color=COLORS[k], label=LABELS[k], lw=1.5)
    a.axvline(SEED_THLD, color="k", ls=":", label="e_thld 0.044")
    a.axvline(SEED_RELU_THLD, color=COLORS["relu"], ls=":", label="e'_thld 0.166")
    a.set(xlabel="sum |est - real| [rad]", ylabel="rows", title="T1 prediction errors (seed Fig. 20)", yscale="log")
    a.legend(fontsize=8)
    return fig


# --- deployment ----------------------------------------------------------------------------------------------


def _deploy_estimators(ctx: Context) -> dict:
    return {
        "threshold": ThresholdEstimator(),
        "dynamic": DynamicEstimator(ctx.analytic()),
        "linear": RegressorEstimator(ctx.regressor("linear")),
        "linear 1-10ppcm": RegressorEstimator(ctx.regressor("linear", train="1-10ppcm"), name="linear 1-10ppcm"),
        "relu": RegressorEstimator(ctx.regressor("relu")),
    }


def _loop_starts(log, cycles: int) -> list[int]:
    length = (len(log) - 2 * LEAD) // cycles
    return [LEAD + i * length for i in range(cycles)]


def run_deployment(ctx: Context) -> ExperimentResult:
    from lab.lockstep_walk import WalkConfig, run_walk

    t0 = time.perf_counter()
    names = ctx.deploy_names()
    ctx.prepare(names + ["vanilla", "1-10ppcm"])
    cycles = ctx.profile.deploy_cycles
    estimators = _deploy_estimators(ctx)
    block: dict = {}
    free = ctx.log(names[0])
    for k, est in estimators.items():
        per, ratios = {}, []
        for n in names:
            log = ctx.log(n)
            r = replay(est, log, "LF", restart_rows=_loop_starts(log, cycles))
            per[n] = score(r.flag, log.contact)
            if n != names[0] and np.array_equal(log.set, free.set):  # same commands: a known free reference
                ratios.extend(visibility(r.error_sum, log.meas, free.meas, log.contact)[0].tolist())
        obstacle = [per[n] for n in names[1:]]
        events = sum(s["events"] for s in obstacle)
        block[k] = {"trials": per, "events": events, "visibility": float(np.median(ratios)) if ratios else None,
                    "recall": sum(s["detected"] for s in obstacle) / events if events else None,
                    "recall_within": (sum((s["recall_within"] or 0) * s["events"] for s in obstacle) / events) if events else None,
                    "sustained_recall": float(np.average([s["sustained_recall"] or 0 for s in obstacle],
                                                         weights=[s["contact_rows"] for s in obstacle])),
                    "false_alarms_free": per[names[0]]["false_alarms"],
                    "false_alarms_obstacle": sum(s["false_alarms"] for s in obstacle),
                    "loops": cycles * len(names)}
    walks = {}
    walk_estimators = {"threshold": ThresholdEstimator(), "dynamic": None,
                       "linear": ctx.regressor("linear"), "linear 1-10ppcm": ctx.regressor("linear", train="1-10ppcm")}
    from estimator.dynamic import DynamicModel

    for k, m in walk_estimators.items():
        if k == "threshold":
            est = m
        elif k == "dynamic":
            model = DynamicModel.from_robot(ctx.robot)
            est = PerLegEstimator([DynamicEstimator(model) for _ in LEG_NAMES], "dynamic")
        else:
            est = PerLegEstimator([RegressorEstimator(m) for _ in LEG_NAMES], k)
        cfg = WalkConfig(terrain="rough", gait="tripod", distance=ctx.profile.walk_distance, seed=1)
        w = run_walk(cfg, ctx.robot, est)
        walks[k] = {"touchdowns": w["touchdowns"], "distance_m": w["distance_m"], "fell": w["fell"],
                    "walk_time_s": w["walk_time_s"]}
        td = w["touchdowns"]
        ctx.say(f"  walk with {k}: {td['touchdowns']} touchdowns, {td['detected']} detected, {td['late']} late, "
                f"{td['missed']} missed, {td['premature']} premature")

    def unreliable(k):
        td = walks[k]["touchdowns"]
        return (td["recall"] or 0) < 0.75 or (td["premature_per_100_swings"] or 0) > 5

    lin, lin2 = walks["linear"]["touchdowns"], walks["linear 1-10ppcm"]["touchdowns"]
    findings = [
        Finding("Deployed in the walking robot, the linear regressor does not detect contacts reliably: legs "
                "stop prematurely every few gait cycles and up to half of the touchdowns are not registered.",
                unreliable("linear"),
                f"Ours, {ctx.profile.walk_distance:g} m over rough terrain: {lin['touchdowns']} touchdowns, "
                f"{100 * (lin['recall'] or 0):.0f} % detected within {lin['detected_within']} ticks, {lin['late']} late, "
                f"{lin['missed']} missed, {lin['premature']} premature stops in {lin['swings']} swings "
                f"(analytic: {100 * (walks['dynamic']['touchdowns']['recall'] or 0):.0f} % detected, "
                f"{walks['dynamic']['touchdowns']['premature']} premature)."),
        Finding("Retrained on the 1-10 ppcm dataset it still fails (the seed: at a similar rate).",
                unreliable("linear 1-10ppcm"),
                f"Ours: {100 * (lin2['recall'] or 0):.0f} % detected within {lin2['detected_within']} ticks, "
                f"{lin2['late']} late, {lin2['missed']} missed, {lin2['premature']} premature: its margins, "
                "derived from residuals on fast motions, are too wide for a walking swing."),
        Finding("(The question we set out to answer.) On the deployment triangle the regressors' error does not show a "
                "sustained contact.",
                all((block[k]["visibility"] or 0) < 0.5 * (block["dynamic"]["visibility"] or 0)
                    for k in ("linear", "linear 1-10ppcm")),
                "Ours, visibility (share of the blocked displacement in the error): " + ", ".join(
                    f"{k} {fmt(block[k]['visibility'], 2)}" for k in block if k != "threshold")
                + "; share of contact rows flagged with each one's own margins: " + ", ".join(
                    f"{k} {100 * block[k]['sustained_recall']:.0f} %" for k in block)
                + f" (the linear margins are so tight that it also false-alarms {block['linear']['false_alarms_free']} "
                f"times on the free triangle; the ReLU net flags nearly everything, {block['relu']['false_alarms_free']} "
                "false alarms)."),
    ]
    rows = [[k, block[k]["events"], block[k]["recall_within"], block[k]["sustained_recall"], block[k]["visibility"],
             block[k]["false_alarms_free"], block[k]["false_alarms_obstacle"]] for k in block]
    wrows = [[k, w["touchdowns"]["touchdowns"], w["touchdowns"]["detected"], w["touchdowns"]["late"],
              w["touchdowns"]["missed"], w["touchdowns"]["premature"], w["touchdowns"]["swings"],
              f"{w['distance_m']:.2f}", "yes" if w["fell"] else "no"] for k, w in walks.items()]
    fig = _deploy_figure(block, walks)
    md = "\n\n".join([
        f"(a) The deployment triangle on the block ({cycles} loops per trial; ground 1, 2, 3, 4 cm above the "
        "stance edge, and free), each estimator deciding with its own margins and restarted at every apex:",
        md_table(["estimator", "contact events", "recall within 3 ticks", "share of contact rows flagged",
                  "visibility", "false alarms, free triangle", "false alarms, obstacle trials"], rows),
        f"(b) Walking {ctx.profile.walk_distance:g} m over rough terrain, tripod gait, adaptive mode (the linear "
        "models are LF's, used for every leg as the seed found the legs alike):",
        md_table(["estimator", "touchdowns", "detected <= 3 ticks", "late", "missed", "premature", "swings",
                  "distance [m]", "fell"], wrows),
        "{fig:deployment}",
    ])
    return ExperimentResult("deployment", "Deployment (section 5.10)", "5.10",
                            {"block": block, "walks": walks, "cycles": cycles}, {"deployment": plotting.png(fig)},
                            md, findings, time.perf_counter() - t0)


def _deploy_figure(block, walks):
    fig, ax = plotting.figure(11, 4.2, 1, 2)
    a = ax[0, 0]
    ks = list(block)
    x = np.arange(len(ks))
    a.bar(x - 0.27, [block[k]["recall_within"] or 0 for k in ks], 0.27, label="recall within 3 ticks", color="#1f77b4")
    a.bar(x, [block[k]["sustained_recall"] for k in ks], 0.27, label="contact rows flagged", color="#ff7f0e")
    a.bar(x + 0.27, [min(block[k]["visibility"] or 0, 1.05) for k in ks], 0.27, label="visibility", color="#2ca02c")
    a.set_xticks(x, ks, rotation=20, ha="right", fontsize=8)
    a.set(ylim=(0, 1.05), title="Deployment triangle on the block")
    a.legend(fontsize=8)
    b = ax[0, 1]
    ks = list(walks)
    x = np.arange(len(ks))
    bottom = np.zeros(len(ks))
    for part, color in (("detected", "#2ca02c"), ("late", "#ffbf00"), ("missed", "#d62728"), ("premature", "#7f7f7f")):
        v = np.array([walks[k]["touchdowns"][part] for k in ks], dtype=float)
        b.bar(x, v, 0.6, bottom=bottom, color=color, label=part)
        bottom += v
    b.set_xticks(x, ks, rotation=20, ha="right", fontsize=8)
    b.set(title="Walking over rough terrain: swings", ylabel="swings")
    b.legend(fontsize=8)
    return fig
