"""Seed 5.11.2 (regressor structure, Fig. 26-29) and 5.11.3 (set and measured features, Fig. 30-32).

The regressors analysed are the ones trained on the random 1-10 ppcm dataset (section 5.11.1),
as in the seed. Feature labels follow the seed: joint letter (c, f, t), s(et) or m(easured),
age in ticks (0 = the latest). The ReLU net's structure is the product of its layer matrices,
brought to physical units (rad of output per rad of input) and ignoring the activation, as the
seed did.

The probes are artificial inputs (seed 5.11.3), 10 rows of zeros first to fill the history:
  measured-only   one joint's measurement pulses (20-tick period, 50 % duty) growing by one
                  AX-12 tick per pulse up to 20 ticks; every goal 0
  set-only        the same pulses in one joint's goal; every measurement 0
  collision       a 20-tick triangle of 0.1 rad in the goals of each joint combination, 30 ticks
                  of settling between; every measurement 0 (a leg held still while its goals move)
The regressors predict one step from these windows; the analytic model, run free from the
goals alone, shows what a model of collision-free motion expects instead.
"""
from __future__ import annotations

import itertools
import time

import numpy as np

from lab.experiments import plotting
from lab.experiments.context import COLORS, KINDS, LABELS, Context, ExperimentResult, Finding
from lab.experiments.report import md_table
from gait.robot import JOINT_NAMES
from hal.ax12 import RAD_PER_TICK

TRAIN = "1-10ppcm"
WARMUP = 10
PULSE, STEPS = 20, 20
COLLISION_PEAK, COLLISION_LEN, SETTLE = 0.1, 20, 30
IGNORED = 0.2  # a settled response below this share of the input "ignores" it


def feature_labels(history: int) -> list[str]:
    out = []
    for kind in "sm":
        for age in range(history - 1, -1, -1):
            out += [f"{j[0]}{kind}{age}" for j in JOINT_NAMES]
    return out


def _linear_structure(model) -> dict:
    w = model.predictor.w
    labels = feature_labels(model.history)
    n3 = 3 * model.history
    out = {}
    for j, joint in enumerate(JOINT_NAMES):
        a = np.abs(w[j])
        own_set = [i for i, l in enumerate(labels) if l[0] == joint[0] and l[1] == "s"]
        own_meas = [i for i, l in enumerate(labels) if l[0] == joint[0] and l[1] == "m"]
        out[joint] = {"top_feature": labels[int(np.argmax(a))], "set_share": float(a[:n3].sum() / a.sum()),
                      "set_gain": float(w[j, own_set].sum()), "meas_gain": float(w[j, own_meas].sum()),
                      "last_meas": float(w[j, labels.index(f"{joint[0]}m0")])}
    return out


def _relu_matrix(model) -> np.ndarray:
    p = model.predictor
    return (p.w1 / p.x_scale[:, None]) @ p.w2 * p.y_scale[None, :]  # (F, J), rad per rad


def run_structure(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    ctx.prepare([TRAIN])
    models = {k: ctx.regressor(k, train=TRAIN) for k in KINDS}
    lin = models["linear"]
    labels = feature_labels(lin.history)
    lin_s = _linear_structure(lin)
    relu_m = _relu_matrix(models["relu"]).T
    relu_top = {joint: labels[int(np.argmax(np.abs(relu_m[j])))] for j, joint in enumerate(JOINT_NAMES)}
    n3 = 3 * lin.history
    relu_set_share = {joint: float(np.abs(relu_m[j, :n3]).sum() / np.abs(relu_m[j]).sum()) for j, joint in enumerate(JOINT_NAMES)}
    figs = {}
    fig, ax = plotting.figure(11, 2.8)
    mat = np.hstack([np.abs(lin.predictor.w), np.abs(lin.predictor.b)[:, None]])
    im = ax[0, 0].imshow(mat, cmap="viridis", aspect="auto")
    ax[0, 0].set_xticks(range(len(labels) + 1), labels + ["1"], rotation=90, fontsize=7)
    ax[0, 0].set_yticks(range(3), JOINT_NAMES)
    ax[0, 0].set_title("Linear regressor |coefficients| and intercept (seed Fig. 26)")
    fig.colorbar(im, ax=ax[0, 0])
    figs["structure_linear"] = plotting.png(fig)
    fig, ax = plotting.figure(11, 2.8)
    im = ax[0, 0].imshow(np.abs(relu_m), cmap="viridis", aspect="auto")
    ax[0, 0].set_xticks(range(len(labels)), labels, rotation=90, fontsize=7)
    ax[0, 0].set_yticks(range(3), JOINT_NAMES)
    ax[0, 0].set_title("ReLU regressor |W1 W2| in rad/rad, activation ignored (seed Fig. 27)")
    fig.colorbar(im, ax=ax[0, 0])
    figs["structure_relu"] = plotting.png(fig)
    pw = np.hstack([np.abs(models["poly"].predictor.b)[:, None], np.abs(models["poly"].predictor.w)])
    chunks = 4
    size = int(np.ceil(pw.shape[1] / chunks))
    fig, ax = plotting.figure(11, 5.5, chunks, 1, constrained=True)
    vmin, vmax = max(pw[pw > 0].min(), 1e-8), pw.max()
    from matplotlib.colors import LogNorm

    for c in range(chunks):
        part = pw[:, c * size:(c + 1) * size]
        im = ax[c, 0].imshow(np.maximum(part, vmin), cmap="viridis", aspect="auto", norm=LogNorm(vmin, vmax))
        ax[c, 0].set_yticks(range(3), [j[0] for j in JOINT_NAMES])
        ax[c, 0].set_xticks([0, part.shape[1] - 1], [str(c * size), str(c * size + part.shape[1] - 1)], fontsize=7)
    ax[0, 0].set_title("Polynomial regressor |coefficients|, log scale: intercept, 30 linear, 465 products (seed Fig. 28-29)")
    fig.colorbar(im, ax=list(ax[:, 0]), shrink=0.8)
    figs["structure_poly"] = plotting.png(fig)

    own_last = all(lin_s[j]["top_feature"] == f"{j[0]}m0" for j in JOINT_NAMES)
    relu_own = all(relu_top[j] == f"{j[0]}m0" for j in JOINT_NAMES)
    findings = [
        Finding("Each joint's prediction rests most on that joint's last measured position (linear and ReLU).",
                own_last and relu_own,
                "Ours, largest |weight| per joint: linear " + ", ".join(f"{j} {lin_s[j]['top_feature']}" for j in JOINT_NAMES)
                + "; ReLU " + ", ".join(f"{j} {relu_top[j]}" for j in JOINT_NAMES) + "."),
        Finding("The set positions are mostly ignored.",
                all(lin_s[j]["set_share"] < 0.25 for j in JOINT_NAMES),
                "Ours, share of the linear |weights| on set features: "
                + ", ".join(f"{j} {100 * lin_s[j]['set_share']:.0f} %" for j in JOINT_NAMES)
                + "; net gain from the joint's own goals (the sum of its set coefficients, what a held goal change "
                "moves the prediction by): " + ", ".join(f"{j} {lin_s[j]['set_gain']:.3f}" for j in JOINT_NAMES)
                + "; from its own measurements: " + ", ".join(f"{j} {lin_s[j]['meas_gain']:.3f}" for j in JOINT_NAMES)
                + ". |Weights| overstate the set features: consecutive goals are nearly equal, so large "
                "coefficients of opposite sign cancel."),
    ]
    rows = [[j, lin_s[j]["top_feature"], lin_s[j]["last_meas"], lin_s[j]["set_share"], lin_s[j]["set_gain"],
             lin_s[j]["meas_gain"], relu_top[j], relu_set_share[j]] for j in JOINT_NAMES]
    md = "\n\n".join([
        f"Regressors trained on {TRAIN}.",
        md_table(["joint", "linear: top feature", "weight of own m0", "share of abs(w) on set", "sum of own set w",
                  "sum of own meas w", "ReLU: top feature", "ReLU: share on set"], rows),
        "{fig:structure_linear}", "{fig:structure_relu}", "{fig:structure_poly}",
    ])
    return ExperimentResult("structure", "Regressor structure (Fig. 26-29)", "5.11.2, Fig. 26-29",
                            {"linear": lin_s, "relu_top": relu_top, "relu_set_share": relu_set_share, "labels": labels,
                             "linear_w": lin.predictor.w, "linear_b": lin.predictor.b, "relu_matrix": relu_m},
                            figs, md, findings, time.perf_counter() - t0)


# --- probes -----------------------------------------------------------------------------------------------


def pulses(steps: int = STEPS, period: int = PULSE) -> np.ndarray:
    """Pulses of 50 % duty growing by one AX-12 tick per period."""
    out = np.zeros(steps * period)
    for k in range(steps):
        out[k * period : k * period + period // 2] = (k + 1) * RAD_PER_TICK
    return out


def settled_response(pred: np.ndarray, pulse_input: np.ndarray, min_ticks: int = 5) -> float:
    """Where the prediction has settled at the end of each pulse's high half, as a share of the
    pulse (median over pulses of at least `min_ticks` ticks): 1 follows the input, 0 ignores it.
    Blind to the lag and to the spikes at the edges."""
    ends = WARMUP + np.arange(STEPS) * PULSE + PULSE // 2 - 1
    amp = pulse_input[ends]
    keep = amp >= min_ticks * RAD_PER_TICK - 1e-12
    return float(np.median(pred[ends][keep] / amp[keep]))


def probe(kind: str, joint: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(goals, measured) of a probe, WARMUP rows of zeros first."""
    if kind in ("measured", "set"):
        p = pulses()
        active = np.zeros((len(p), 3))
        active[:, joint] = p
        zeros = np.zeros_like(active)
        goals, meas = (zeros, active) if kind == "measured" else (active, zeros)
    elif kind == "collision":
        tri = np.concatenate([np.linspace(0, COLLISION_PEAK, COLLISION_LEN // 2 + 1)[1:],
                              np.linspace(COLLISION_PEAK, 0, COLLISION_LEN // 2 + 1)[1:], np.zeros(SETTLE)])
        combos = [c for r in (1, 2, 3) for c in itertools.combinations(range(3), r)]
        goals = np.zeros((len(tri) * len(combos), 3))
        for i, c in enumerate(combos):
            for j in c:
                goals[i * len(tri):(i + 1) * len(tri), j] = tri
        meas = np.zeros_like(goals)
    else:
        raise ValueError(f"unknown probe {kind!r}")
    pad = np.zeros((WARMUP, 3))
    return np.vstack([pad, goals]), np.vstack([pad, meas])


def _predict(models, goals, meas) -> dict:
    out = {k: m.predict_segment(goals, meas) for k, m in models.items() if k != "dynamic"}
    out["dynamic"] = models["dynamic"].predict_segment(goals, meas, "free_run")
    return out


def run_probes(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    ctx.prepare([TRAIN])
    models = {"dynamic": ctx.analytic(), **{k: ctx.regressor(k, train=TRAIN) for k in KINDS}}
    order = ("linear", "poly", "relu", "dynamic")
    res = {"measured": {}, "set": {}, "collision": {}}
    preds = {"measured": [], "set": []}
    for kind in ("measured", "set"):
        for j, joint in enumerate(JOINT_NAMES):
            goals, meas = probe(kind, j)
            p = _predict(models, goals, meas)
            preds[kind].append((goals, meas, p))
            src = meas if kind == "measured" else goals
            rows = slice(WARMUP, None)
            res[kind][joint] = {}
            for k in order:
                y = p[k][rows, j]
                res[kind][joint][k] = {"range": float(np.nanmax(y) - np.nanmin(y)),
                                       "gain": settled_response(p[k][:, j], src[:, j])}
    goals, meas = probe("collision")
    pc = _predict(models, goals, meas)
    for j, joint in enumerate(JOINT_NAMES):
        res["collision"][joint] = {k: {"range": float(np.nanmax(pc[k][WARMUP:, j]) - np.nanmin(pc[k][WARMUP:, j]))}
                                   for k in order}
    zero_rows = (np.abs(goals).sum(axis=1) == 0)
    zero_rows[:WARMUP + 5] = False
    offset = {k: float(np.nanmean(np.abs(pc[k][zero_rows]).sum(axis=1))) for k in order}
    figs = {"probe_measured": _probe_figure(preds["measured"], "measured-only (seed Fig. 30)", "measured"),
            "probe_set": _probe_figure(preds["set"], "set-only (seed Fig. 31)", "set"),
            "probe_collision": _collision_figure(goals, pc)}
    meas_gain = {k: {j: res["measured"][j][k]["gain"] for j in JOINT_NAMES} for k in order}
    set_gain = {k: {j: res["set"][j][k]["gain"] for j in JOINT_NAMES} for k in order}
    follows = all(meas_gain[k][j] >= 0.5 and meas_gain[k][j] > 3 * set_gain[k][j]
                  for j in JOINT_NAMES for k in ("linear", "poly"))
    lin_set = {j: res["set"][j]["linear"]["range"] for j in JOINT_NAMES}
    lin_col = {j: res["collision"][j]["linear"]["range"] for j in JOINT_NAMES}

    def gains(g, kinds):
        return "; ".join(f"{LABELS[k]} " + ", ".join(f"{g[k][j]:.2f}" for j in JOINT_NAMES) for k in kinds)

    findings = [
        Finding("The predictions follow the measured position (measured-only probes): they settle on at least "
                "half of a measured pulse, and on over 3x what they make of the same pulse in the goal (linear, "
                "polynomial).", follows,
                "Ours, settled response to the own measured pulse (1 = follows it, 0 = ignores it): "
                + gains(meas_gain, ("linear", "poly", "relu")) + " (coxa, femur, tibia)."),
        Finding("The linear and polynomial regressors ignore the set positions of femur and tibia, the joints a "
                "foot strike loads (set-only probes): a held goal moves their prediction by less than a fifth of it.",
                all(set_gain[k][j] < IGNORED for j in ("femur", "tibia") for k in ("linear", "poly")),
                "Ours, settled response to the own goal's pulse (coxa, femur, tibia): " + gains(set_gain, order)
                + " (the analytic model, a model of free motion, follows the goal: about 1). The seed's stricter "
                "observation, a linear prediction that never moves by one servo tick (0.0051 rad), does not hold: "
                "ours ranges " + ", ".join(f"{lin_set[j]:.4f}" for j in JOINT_NAMES) + " rad on the set-only and "
                + ", ".join(f"{lin_col[j]:.4f}" for j in JOINT_NAMES) + " rad on the collision probe, mostly at the "
                "goals' edges, against goal excursions of 0.1 rad."),
        Finding("The coxa's set position has the least effect on the prediction, for every regressor.",
                all(set_gain[k]["coxa"] <= min(set_gain[k]["femur"], set_gain[k]["tibia"]) for k in ("linear", "poly", "relu")),
                "Ours: the coxa's is the largest for " + (", ".join(
                    LABELS[k] for k in ("linear", "poly", "relu")
                    if set_gain[k]["coxa"] > max(set_gain[k]["femur"], set_gain[k]["tibia"])) or "none")
                + " (settled responses above)."),
        Finding("The ReLU net reacts to the set positions of femur and tibia more than the linear regressor "
                "(most like a well-trained model), not of the coxa.",
                set_gain["relu"]["femur"] > 2 * set_gain["linear"]["femur"]
                and set_gain["relu"]["tibia"] > 2 * set_gain["linear"]["tibia"]
                and set_gain["relu"]["coxa"] <= 2 * set_gain["linear"]["coxa"],
                "Ours: ReLU settled responses " + ", ".join(f"{j} {set_gain['relu'][j]:.2f}" for j in JOINT_NAMES)
                + " against the linear regressor's " + ", ".join(f"{set_gain['linear'][j]:.2f}" for j in JOINT_NAMES)
                + " (more than twice as much counts as reacting)."),
        Finding("The ReLU net has a static offset even for an all-zero input.",
                offset["relu"] > 3 * max(offset["linear"], RAD_PER_TICK),
                "Ours, mean summed |prediction| where every input is 0: " + ", ".join(f"{LABELS[k]} {offset[k]:.4f}" for k in order)
                + " rad. Our datasets rest at targets (see lab/datasets.py), which the seed's did not."),
    ]
    rows = [[f"{kind}-only" if kind != "collision" else "collision", j] + [res[kind][j][k]["range"] for k in order]
            for kind in ("measured", "set", "collision") for j in JOINT_NAMES]
    md = "\n\n".join([
        f"Regressors trained on {TRAIN}; the analytic model runs free from the goals (for reference). Range "
        "of each joint's prediction over the probe [rad]:",
        md_table(["probe", "joint"] + [LABELS[k] for k in order], rows),
        "{fig:probe_measured}", "{fig:probe_set}", "{fig:probe_collision}",
    ])
    return ExperimentResult("probes", "Set and measured features (Fig. 30-32)", "5.11.3, Fig. 30-32",
                            {"probes": res, "zero_input_offset": offset}, {k: plotting.png(v) for k, v in figs.items()}, md, findings, time.perf_counter() - t0)


def _probe_figure(runs, title: str, kind: str):
    fig, ax = plotting.figure(11, 6, 3, 1, sharex=True)
    for j, (goals, meas, p) in enumerate(runs):
        a = ax[j, 0]
        x = np.arange(len(goals))
        a.plot(x, (meas if kind == "measured" else goals)[:, j], "k", lw=2, alpha=0.35, label=f"{kind} input")
        for k in ("linear", "poly", "relu", "dynamic"):
            a.plot(x, p[k][:, j], color=COLORS[k], lw=1, label=LABELS[k])
        a.set_ylabel(f"{JOINT_NAMES[j]} [rad]")
        a.set_ylim(-0.05, 0.15)
    ax[0, 0].set_title(title + ": each panel probes that joint and shows its prediction")
    ax[0, 0].legend(fontsize=7, ncol=5)
    ax[2, 0].set_xlabel("row (10 ms)")
    return fig


def _collision_figure(goals, p):
    fig, ax = plotting.figure(11, 6, 3, 1, sharex=True)
    x = np.arange(len(goals))
    for j in range(3):
        a = ax[j, 0]
        a.plot(x, goals[:, j], "k", lw=2, alpha=0.35, label="set (measured stays 0)")
        for k in ("linear", "poly", "relu", "dynamic"):
            a.plot(x, p[k][:, j], color=COLORS[k], lw=1, label=LABELS[k])
        a.set_ylabel(f"{JOINT_NAMES[j]} [rad]")
        a.set_ylim(-0.05, 0.15)
    ax[0, 0].set_title("Artificial collision: goals of every joint combination rise while the leg stays still (seed Fig. 32)")
    ax[0, 0].legend(fontsize=7, ncol=5)
    ax[2, 0].set_xlabel("row (10 ms)")
    return fig
