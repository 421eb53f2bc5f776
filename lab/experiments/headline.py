"""The report's headline: the numbers the issue asks for, ours beside the seed's."""
from __future__ import annotations

from lab.experiments.report import md_table


def _by_name(results) -> dict:
    return {r.name: r for r in results}


def _verdict(findings, start: str) -> str:
    for f in findings:
        if f.claim.startswith(start):
            return {True: "holds", False: "differs", None: "-"}[f.holds]
    return "-"


def render(results) -> str:
    r = _by_name(results)
    rows = []
    if "precision" in r:
        s = r["precision"].data["scores"]
        one = {k: s[k]["one_step"]["crmse"] for k in ("dynamic", "linear", "poly", "relu")}
        free = {k: s[k]["free_run"]["crmse"] for k in ("dynamic", "linear", "poly", "relu")}
        rows.append(["One-step cRMSE, analytic / linear / polynomial / ReLU (Table 4)",
                     "0.0633 / 0.0167 / 0.0166 / 0.0172 rad",
                     " / ".join(f"{one[k]:.4f}" for k in one) + " rad",
                     _verdict(r["precision"].findings, "In one-step")])
        rows.append([f"Free-run cRMSE over {r['precision'].data['free_run_horizon']} ticks, same order (ours only)",
                     "not measured", " / ".join(f"{free[k]:.4f}" for k in free) + " rad", "-"])
    if "probes" in r:
        p = r["probes"].data["probes"]
        rng = [p["set"][j]["linear"]["range"] for j in ("coxa", "femur", "tibia")]
        gains = {k: [p["set"][j][k]["gain"] for j in ("coxa", "femur", "tibia")] for k in ("linear", "poly", "relu", "dynamic")}
        rows.append(["Set-only probe: settled response to the own goal (1 = follows it, 0 = ignores it), c / f / t",
                     "~0 for linear and polynomial, femur and tibia", "; ".join(
                         f"{k} " + "/".join(f"{v:.2f}" for v in g) for k, g in gains.items()),
                     _verdict(r["probes"].findings, "The linear and polynomial regressors ignore")])
        rows.append(["Set-only probe: range of the linear prediction, c / f / t",
                     "0.0026 / 0.0021 / 0.0008 rad (< 1 tick)", " / ".join(f"{v:.4f}" for v in rng) + " rad",
                     "differs" if max(rng) >= 0.0051 else "holds"])
    if "contact" in r:
        v, sr = r["contact"].data["visibility"], r["contact"].data["sustained_recall"]
        kinds = ("dynamic", "linear", "poly", "relu")
        rows.append(["Contact trials T2-T6: visibility, the share of the blocked displacement in the error, "
                     "analytic / linear / poly / ReLU", "regressors catch a contact only at its first sample (5.11.3)",
                     " / ".join(f"{v[k]:.2f}" for k in kinds) + "; contact rows flagged at 0.044 rad "
                     + " / ".join(f"{100 * sr[k]:.0f} %" for k in kinds),
                     _verdict(r["contact"].findings, "(The question we set out to answer.)")])
    if "deployment" in r:
        d = r["deployment"].data
        b = d["block"]
        kinds = ("dynamic", "linear", "linear 1-10ppcm")
        rows.append(["Deployment triangle: visibility, analytic / linear / linear 1-10ppcm",
                     "contacts missed after their first sample",
                     " / ".join(f"{b[k]['visibility'] or 0:.2f}" for k in kinds) + "; contact rows flagged "
                     + " / ".join(f"{100 * b[k]['sustained_recall']:.0f} %" for k in kinds),
                     _verdict(r["deployment"].findings, "(The question we set out to answer.)")])
        w = d["walks"]
        rows.append(["Walking with the linear regressor: touchdowns detected / premature stops",
                     "up to half missed; premature stops every few cycles",
                     f"{100 * (w['linear']['touchdowns']['recall'] or 0):.0f} % / {w['linear']['touchdowns']['premature']} "
                     f"(analytic {100 * (w['dynamic']['touchdowns']['recall'] or 0):.0f} % / "
                     f"{w['dynamic']['touchdowns']['premature']})",
                     _verdict(r["deployment"].findings, "Deployed in")])
    if "timing" in r:
        t = r["timing"].data
        m, b = t["per_call_median_us"], t["batch_per_row_us"]
        rows.append(["Prediction time per leg, analytic / linear / polynomial / ReLU (Table 5)",
                     "6.7 / 0.3 / 18.1 / 8.3 µs",
                     " / ".join(f"{m[k]:.1f}" for k in ("dynamic", "linear", "poly", "relu"))
                     + f" µs per call (state machine, median of {t['runs']} runs of {t['calls']}, load "
                     f"{t['loadavg_before'][0]:.1f}); batch " + " / ".join(f"{b[k]:.2f}" for k in ("dynamic", "linear", "poly", "relu"))
                     + " µs per row",
                     _verdict(r["timing"].findings, "Every estimator")])
    if not rows:
        return "(no headline experiments in this run)"
    return md_table(["quantity", "seed", "ours", "seed's finding"], rows)
