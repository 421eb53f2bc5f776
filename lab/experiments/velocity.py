"""Seed 5.11 (joint velocity profiles, Fig. 23-24) and 5.11.1 (interpolation step, Fig. 25).

A joint "velocity" is the difference of consecutive set positions (rad per 10 ms tick). The
seed traced the failed deployment to velocities of the deployment triangle that its training
data barely contained, then trained on datasets interpolated at 1..10 points per cm and at a
random 1-10 per segment, and scored every model on every other dataset.
"""
from __future__ import annotations

import time

import numpy as np

from lab.experiments import plotting
from lab.experiments.context import KINDS, LABELS, Context, ExperimentResult, Finding
from lab.experiments.report import md_table
from lab.metrics import prediction_score
from gait.robot import JOINT_NAMES

LEAD = 10  # rows at rest around a trial (lab/datasets.py)


def set_velocities(log, trim: int = 0) -> np.ndarray:
    """(M, 3) differences of consecutive goals within segments."""
    out = []
    for a, b in log.segment_bounds():
        s = log.set[a + trim : b - trim] if trim else log.set[a:b]
        if len(s) > 1:
            out.append(np.diff(s, axis=0))
    return np.concatenate(out) if out else np.empty((0, 3))


def run_velocity(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    dens = ctx.density_names()
    ctx.prepare(["vanilla", "T1", "triangle"] + dens)
    profiles = {"vanilla": set_velocities(ctx.log("vanilla")), "circle (T1)": set_velocities(ctx.log("T1"), LEAD),
                "triangle": set_velocities(ctx.log("triangle"), LEAD)}
    moving = {k: v[np.abs(v).max(axis=1) > 1e-9] for k, v in profiles.items()}  # rests are not a velocity
    stats = {k: {"p50": np.percentile(np.abs(v), 50, axis=0).tolist(), "p99": np.percentile(np.abs(v), 99, axis=0).tolist(),
                 "max": np.abs(v).max(axis=0).tolist()} for k, v in moving.items()}
    vmax = np.abs(moving["vanilla"]).max(axis=0)
    beyond = {k: (np.abs(v) > vmax).any(axis=1).mean() for k, v in moving.items() if k != "vanilla"}
    p99v = np.percentile(np.abs(moving["vanilla"]), 99, axis=0)
    beyond99 = {k: float((np.abs(v) > p99v).any(axis=1).mean()) for k, v in moving.items() if k != "vanilla"}

    fig, ax = plotting.figure(11, 3.8, 1, 3)
    for j, joint in enumerate(JOINT_NAMES):
        lim = max(np.abs(v[:, j]).max() for v in moving.values())
        bins = np.linspace(-lim, lim, 61)
        for k, v in moving.items():
            ax[0, j].hist(v[:, j], bins=bins, histtype="step", density=True, lw=1.5, label=k)
        ax[0, j].set(title=joint, xlabel="set difference [rad/tick]", yscale="log")
    ax[0, 0].set_ylabel("relative frequency")
    ax[0, 0].legend(fontsize=8)
    dv = {n: set_velocities(ctx.log(n)) for n in dens}
    dv = {n: v[np.abs(v).max(axis=1) > 1e-9] for n, v in dv.items()}
    fig2, ax2 = plotting.figure(11, 3.8, 1, 3)
    cmap = plotting.matplotlib.colormaps["viridis"]
    for j, joint in enumerate(JOINT_NAMES):
        lim = max(np.abs(v[:, j]).max() for v in dv.values())
        bins = np.linspace(-lim, lim, 61)
        for i, (n, v) in enumerate(dv.items()):
            ax2[0, j].hist(v[:, j], bins=bins, histtype="step", density=True, lw=1.2,
                           color="k" if n == "1-10ppcm" else cmap(i / 10), label=n)
        ax2[0, j].set(title=joint, xlabel="set difference [rad/tick]", yscale="log")
    ax2[0, 0].legend(fontsize=6, ncol=2)
    p99_dens = {n: np.percentile(np.abs(v), 99, axis=0).tolist() for n, v in dv.items()}
    femur_p99 = [p99_dens[f"{n}ppcm"][1] for n in range(1, 11)]
    monotone = all(a >= b for a, b in zip(femur_p99[:-1], femur_p99[1:]))
    speed = {k: float(np.median(np.linalg.norm(v, axis=1))) for k, v in moving.items()}
    findings = [
        Finding("The circle of the contact trials has a velocity profile like the vanilla training data's.",
                beyond99["circle (T1)"] < 0.05,
                f"Ours: {100 * beyond99['circle (T1)']:.0f} % of the circle's ticks exceed the vanilla 99th percentile on "
                f"some joint and {100 * beyond['circle (T1)']:.0f} % exceed the vanilla maximum: a 10 cm circle in 1 s moves "
                "the foot 3.1 mm per tick against the datasets' 0.4 mm. The seed's own numbers cannot both hold "
                "(a 1 s circle of 10 cm is 8x its 0.4 mm step); we follow the stated 1 s."),
        Finding("The deployment triangle contains velocities that are rare in the training data.",
                beyond99["triangle"] > 0.05,
                f"Ours: {100 * beyond99['triangle']:.0f} % of the triangle's ticks exceed the vanilla 99th percentile "
                f"({100 * beyond['triangle']:.0f} % its maximum): the swing moves 1.5 mm per tick, the data 0.4 mm."),
        Finding("Fewer interpolation points per cm widen the range of joint velocities.", monotone,
                "Ours, femur 99th percentile |difference| from 1 to 10 ppcm: "
                + ", ".join(f"{v:.3f}" for v in femur_p99) + " rad/tick."),
    ]
    rows = [[k] + [f"{a:.4f} / {b:.4f} / {c:.4f}" for a, b, c in zip(s["p50"], s["p99"], s["max"])] for k, s in stats.items()]
    md = "\n\n".join([
        "Differences of consecutive set positions, rests left out (seed Fig. 23: vanilla, the contact trials' "
        "circle, the deployment triangle).",
        "{fig:velocity}",
        md_table(["dataset", "coxa median / p99 / max", "femur", "tibia"], rows),
        f"Median foot-path step per tick, in joint space: " + ", ".join(f"{k} {v:.4f} rad" for k, v in speed.items()) + ".",
        "The interpolation-density datasets (seed Fig. 24):",
        "{fig:velocity_density}",
    ])
    return ExperimentResult("velocity", "Joint velocity profiles (Fig. 23-24)", "5.11, Fig. 23-24",
                            {"stats": stats, "share_beyond_vanilla_max": beyond, "share_beyond_vanilla_p99": beyond99,
                             "density_p99": p99_dens},
                            {"velocity": plotting.png(fig), "velocity_density": plotting.png(fig2)},
                            md, findings, time.perf_counter() - t0)


def run_interpolation(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    dens = ctx.density_names()
    ctx.prepare(dens)
    logs = {n: ctx.log(n) for n in dens}
    models = {k: {} for k in KINDS}
    for n in dens:
        for k in ("linear", "poly"):
            models[k][n] = ctx.regressor(k, train=n)
    relu_missing = [n for n in dens if ("model", "relu", n, 5, 100, 0) not in ctx.memo]
    trained = ctx.train_many([(logs[n], "relu", {"history": 5}) for n in relu_missing])
    for n, m in zip(relu_missing, trained):
        ctx.memo[("model", "relu", n, 5, 100, 0)] = m
    for n in dens:
        models["relu"][n] = ctx.regressor("relu", train=n)
    mat = {k: [[prediction_score(models[k][a], logs[b]).crmse if a != b else None for b in dens] for a in dens]
           for k in KINDS}
    off = {k: np.array([[v for v in row if v is not None] for row in mat[k]]) for k in KINDS}
    row_mean = {k: {a: float(np.exp(np.log(off[k][i]).mean())) for i, a in enumerate(dens)} for k in KINDS}
    best_train = {k: min(row_mean[k], key=row_mean[k].get) for k in KINDS}
    median = {k: float(np.median(off[k])) for k in KINDS}
    worst = {k: float(off[k].max()) for k in KINDS}
    fig, ax = plotting.figure(13, 4.6, 1, 3)
    for a, k in zip(ax[0], KINDS):
        m = np.array([[np.nan if v is None else np.log10(v) for v in row] for row in mat[k]])
        im = a.imshow(m, cmap="viridis")
        a.set_xticks(range(len(dens)), [d.replace("ppcm", "") for d in dens], fontsize=7, rotation=90)
        a.set_yticks(range(len(dens)), [d.replace("ppcm", "") for d in dens], fontsize=7)
        a.set(title=f"{LABELS[k]}: log10 cRMSE", xlabel="tested on [ppcm]", ylabel="trained on [ppcm]")
        fig.colorbar(im, ax=a, shrink=0.8)
    lin_relu = median["relu"] / median["linear"]
    findings = [
        Finding("The linear and ReLU regressors perform comparably across velocity profiles.",
                0.5 < lin_relu < 2.0,
                f"Ours: median off-diagonal cRMSE linear {median['linear']:.4f}, ReLU {median['relu']:.4f} rad "
                f"({lin_relu:.2f}x)."),
        Finding("The polynomial regressor extrapolates poorly outside its training velocities.",
                worst["poly"] > 3 * worst["linear"],
                f"Ours: worst off-diagonal cRMSE polynomial {worst['poly']:.4g}, linear {worst['linear']:.4g}, "
                f"ReLU {worst['relu']:.4g} rad."),
        Finding("Training on the random 1-10 ppcm dataset generalizes best.",
                all(best_train[k] == "1-10ppcm" or row_mean[k]["1-10ppcm"] <= 1.1 * row_mean[k][best_train[k]] for k in KINDS),
                "Ours, the training set with the lowest geometric-mean cRMSE on the others: "
                + ", ".join(f"{LABELS[k]} {best_train[k]} (1-10ppcm: {row_mean[k]['1-10ppcm']:.4f} vs "
                            f"{row_mean[k][best_train[k]]:.4f} rad)" for k in KINDS) + "."),
    ]
    rows = [[n, len(logs[n])] + [row_mean[k][n] for k in KINDS] for n in dens]
    md = "\n\n".join([
        f"Each kind trained on each density dataset ({ctx.profile.density_targets} targets each, seed: 1000) and "
        "scored (one-step cRMSE) on every other.",
        "{fig:interpolation}",
        md_table(["trained on", "rows", "linear: geometric mean cRMSE on the others", "polynomial", "ReLU"], rows),
    ])
    return ExperimentResult("interpolation", "Interpolation step (Fig. 25)", "5.11.1, Fig. 24-25",
                            {"datasets": dens, "crmse": mat, "geometric_mean_by_training_set": row_mean,
                             "best_training_set": best_train, "median_off_diagonal": median, "worst_off_diagonal": worst},
                            {"interpolation": plotting.png(fig)}, md, findings, time.perf_counter() - t0)
