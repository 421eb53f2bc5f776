"""Seed 5.3, Table 3: the datasets, and how much each leg modification changes the dynamics."""
from __future__ import annotations

import time

import numpy as np

from lab import datasets as ds
from lab.experiments import plotting
from lab.experiments.context import Context, ExperimentResult, Finding
from lab.experiments.report import md_table
from lab.metrics import prediction_score, rmse
from hal.emulator.effects import parse_effect

FREE_RUN_HORIZON = 100  # ticks: the analytic model restarts from the measurement every 1 s
CHANGED = 1.10  # a modification "measurably changes the dynamics" beyond +10 % free-run error


def run_datasets(ctx: Context) -> ExperimentResult:
    t0 = time.perf_counter()
    names = ctx.table3_names()
    others = ctx.density_names() + ctx.trial_names() + ctx.deploy_names()
    ctx.prepare(names + others)
    analytic = ctx.analytic()
    rows, data = [], []
    for d in ds.TABLE3:
        log = ctx.log(d.name)
        track = rmse(log.set, log.meas)
        free = prediction_score(analytic, log, "free_run", FREE_RUN_HORIZON)
        data.append({"name": d.name, "rows": len(log), "seed_rows": d.seed_size, "targets": ctx.spec(d.name).targets,
                     "seed_targets": d.seed_targets, "effects": list(d.effects),
                     "effect_description": [parse_effect(e).describe() for e in d.effects],
                     "tracking_rmse": track.tolist(), "analytic_free_run_crmse": free.crmse,
                     "analytic_free_run_rmse": list(free.rmse)})
    base = data[0]["analytic_free_run_crmse"]
    for r in data:
        r["free_run_ratio"] = r["analytic_free_run_crmse"] / base
        rows.append([r["name"], r["rows"], r["seed_rows"], r["targets"], r["seed_targets"],
                     "; ".join(r["effect_description"]) or "none",
                     " / ".join(f"{v:.4f}" for v in r["tracking_rmse"]), r["analytic_free_run_crmse"],
                     f"{r['free_run_ratio']:.2f}"])
    other_rows = []
    for n in others:
        log = ctx.log(n)
        spec = ctx.spec(n)
        other_rows.append([n, len(log), int(log.contact.sum()), spec.description])

    changed = [r["name"] for r in data[1:] if r["free_run_ratio"] > CHANGED]
    unchanged = [r["name"] for r in data[1:] if r["free_run_ratio"] <= CHANGED]
    findings = [
        Finding("Table 3 sizes: 55 333 rows for vanilla, about 27 000 for each modified dataset.",
                all(abs(r["rows"] / r["seed_rows"] - 1) < 0.25 for r in data) if ctx.profile.name == "full" else None,
                f"Ours: {data[0]['rows']} and {min(r['rows'] for r in data[1:])}-{max(r['rows'] for r in data[1:])} "
                f"rows (profile {ctx.profile.name})."),
        Finding("Each modification changes the leg's dynamics (the seed's premise for section 5.6).",
                not unchanged,
                f"The analytic model's 1 s free-run cRMSE grows by more than {100 * (CHANGED - 1):.0f} % on "
                f"{', '.join(changed) or 'none'}" + (f"; it barely moves on {', '.join(unchanged)}" if unchanged else "")
                + " (the ratio column)."),
    ]
    fig, ax = plotting.figure(10, 4.2, 1, 2)
    x = np.arange(len(data))
    for j, (joint, shade) in enumerate(zip(("coxa", "femur", "tibia"), (1.0, 0.7, 0.45))):
        ax[0, 0].bar(x + (j - 1) * 0.27, [r["tracking_rmse"][j] for r in data], 0.27, label=joint,
                     color=(0.12, 0.47, 0.71, shade))
    ax[0, 0].set(title="Tracking error RMSE(set, measured)", ylabel="rad")
    ax[0, 1].bar(x, [r["analytic_free_run_crmse"] for r in data], 0.6, color="#555555")
    ax[0, 1].axhline(base * CHANGED, color="k", ls=":", lw=1, label=f"vanilla +{100 * (CHANGED - 1):.0f} %")
    ax[0, 1].set(title=f"Analytic model, free run ({FREE_RUN_HORIZON} ticks), cRMSE", ylabel="rad")
    for a in ax[0]:
        a.set_xticks(x, [r["name"] for r in data], rotation=35, ha="right", fontsize=8)
        a.legend(fontsize=8)
    md = "\n\n".join([
        "The seed's Table 3 datasets: the LF foot follows random targets in its operational space, "
        "interpolated by 0.4 mm per 10 ms tick, open loop, the trunk on the block; a leg rests "
        "10-50 ticks at a quarter of the targets. Each modification is an effect of the vocabulary (docs/architecture.md) in the "
        "world; the magnitudes and why are in `lab/datasets.py` (halved(t): -12 g at 99 mm on "
        "the tibia; weight(t)/weight(f): +31 g at the link's centre of mass; loosen(t): 0.15 rad of "
        "backlash; rubber: a 0.2 N*m/rad spring about -1 rad, 2-5 ticks of static deflection).",
        md_table(["dataset", "rows", "seed rows", "targets", "seed targets", "effect",
                  "RMSE(set, meas) c / f / t [rad]", "analytic free-run cRMSE", "vs vanilla"], rows),
        "{fig:datasets}",
        "The other generated datasets (contact = rows with ground-truth contact):",
        md_table(["dataset", "rows", "contact rows", "description"], other_rows),
    ])
    return ExperimentResult("datasets", "Datasets (Table 3) and the leg modifications", "5.3, Table 3",
                            {"table3": data, "others": [dict(zip(("name", "rows", "contact_rows", "description"), r))
                                                        for r in other_rows],
                             "free_run_horizon": FREE_RUN_HORIZON},
                            {"datasets": plotting.png(fig)}, md, findings, time.perf_counter() - t0)
