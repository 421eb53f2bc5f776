"""The `--report DIR` of `scarab gap`: markdown plus PNGs (heatmap of the residual by joint and
regime, simulated vs measured before/after on held-out segments, gap per joint before/after).
Everything is written into a temporary directory first and renamed into place."""
from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from lab.gap.diagnose import Diagnosis


def _mrad(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{1000 * x:.2f}"


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.0f} %"


def write_report(diag: Diagnosis, out_dir: str | Path, joints: tuple[str, ...], period: float = 0.01) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=parent))
    try:
        r = diag.result
        loc = r["localization"]
        # heatmap: regimes x joints, mrad
        names = [row["regime"] for row in loc]
        grid = np.array([[np.nan if row["rmse"][j] is None else 1000 * row["rmse"][j] for j in joints] for row in loc])
        fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(joints), 0.45 * len(names) + 1.2))
        im = ax.imshow(grid, aspect="auto", cmap="magma")
        ax.set_xticks(range(len(joints)), joints)
        ax.set_yticks(range(len(names)), names)
        for i in range(grid.shape[0]):
            for j in range(grid.shape[1]):
                if np.isfinite(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.1f}", ha="center", va="center", color="w" if grid[i, j] < np.nanmax(grid) * 0.6 else "k", fontsize=8)
        fig.colorbar(im, ax=ax, label="replay RMSE, mrad")
        ax.set_title("where the replay disagrees (before)")
        fig.tight_layout()
        fig.savefig(tmp / "heatmap.png", dpi=110)
        plt.close(fig)

        # before/after on the held-out segment with the largest gap before
        after_label = "sim, best attempt" if r["verdict"]["status"] == "unexplained" else "sim after"
        if diag.segments_held:
            errs = [float(np.mean((p[1:] - s.meas[1:]) ** 2)) for p, s in zip(diag.sim_before, diag.segments_held)]
            picks = list(np.argsort(errs)[::-1][:2])
            fig, axes = plt.subplots(len(joints), len(picks), figsize=(6 * len(picks), 2.2 * len(joints)), squeeze=False)
            for c, i in enumerate(picks):
                s = diag.segments_held[i]
                t = s.t0 + np.arange(len(s)) * period
                for j, name in enumerate(joints):
                    ax = axes[j][c]
                    ax.plot(t, s.set[:, j], color="0.7", lw=1, label="commanded")
                    valid = getattr(s, "valid", None)  # a spike's reading is not shown (nor scored)
                    meas = s.meas[:, j] if valid is None else np.where(valid[:, j], s.meas[:, j], np.nan)
                    ax.plot(t, meas, color="k", lw=1.2, label="measured")
                    ax.plot(t, diag.sim_before[i][:, j], color="tab:red", lw=1, label="sim before")
                    if diag.sim_after:
                        ax.plot(t, diag.sim_after[i][:, j], color="tab:blue", lw=1, ls="--", label=after_label)
                    ax.set_ylabel(f"{name}, rad")
                    if j == 0:
                        ax.set_title(f"held-out segment at t = {s.t0:.2f} s")
                        ax.legend(fontsize=7, loc="best")
                axes[-1][c].set_xlabel("t, s")
            fig.tight_layout()
            fig.savefig(tmp / "before_after.png", dpi=100)
            plt.close(fig)

        # gap per joint before / after
        b = [1000 * r["gap_before"]["per_joint"][j] for j in joints]
        a = [1000 * r["verdict"]["gap_after"]["per_joint"][j] for j in joints]
        fig, ax = plt.subplots(figsize=(5, 3))
        x = np.arange(len(joints))
        ax.bar(x - 0.2, b, 0.4, label="before", color="tab:red")
        ax.bar(x + 0.2, a, 0.4, label="after", color="tab:blue")
        ax.set_xticks(x, joints)
        ax.set_ylabel("held-out gap, mrad")
        ax.legend()
        fig.tight_layout()
        fig.savefig(tmp / "gap.png", dpi=110)
        plt.close(fig)

        (tmp / "report.md").write_text(_markdown(r, joints), encoding="utf-8")
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _noise_line(rec: dict | None) -> str:
    """What the gaps take out besides the quantisation: the reference's reading noise at rest."""
    if rec is None:
        return "Reading noise: not measured (no reference); the gaps take out the quantisation only."
    known = {j: s for j, s in rec["per_joint"].items() if s is not None}
    if not known:
        return "Reading noise: the reference never rests long enough to measure it; the gaps take out the quantisation only."
    return ("Reading noise, measured on the reference where the joints rest and taken out of every gap: "
            + ", ".join(f"{j} {_mrad(s)} mrad" for j, s in known.items()) + ".")


def _markdown(r: dict, joints) -> str:
    v = r["verdict"]
    L = [f"# Sim-to-real gap: {r['target']}", ""]
    L.append(f"Plant: {r['plant_description']}. Calibration: "
             + (f"on the reference {r['calibration']['reference']}" if r["calibration"]["reference"] else "nominal (no --reference)")
             + ", " + ", ".join(f"{k} = {x:.4g}" for k, x in r["calibration"]["params"].items()) + ".")
    if r["calibration"].get("ladder"):  # which structure the reference's ladder kept, and the floor it leaves
        L.append(f"Nominal structure: {r['calibration']['ladder']['line']}.")
    L.append(_noise_line(r["calibration"].get("reading_noise")))
    sg = r["segments"]
    L.append(f"Replay: {sg['total']} free-run segments of {sg['length_rows']} rows, each started from the measured "
             f"state; {sg['fit']} fit ({sg['fit_used']} used), {sg['held_out']} held out ({sg['held_out_used']} used). "
             f"Diagnosis took {r['elapsed_s']:.1f} s.")
    L.append("")
    if r["warnings"]:
        L += ["## Warnings", ""] + [f"* {w}" for w in r["warnings"]] + [""]
    L += ["## Verdict", ""]
    if v["effects"]:
        for e in v["effects"]:
            ps = ", ".join(f"{k} = {x:.4g} {e['units'].get(k, '')}".rstrip() for k, x in e["params"].items())
            L.append(f"* **{e['effect']}** at **{e['site']}**: {ps}")
        L.append(f"\nHeld-out gap {_mrad(r['gap_before']['total'])} -> {_mrad(v['gap_after']['total'])} mrad: "
                 f"shrink **{_pct(v['shrink'])}** ({v['status']})"
                 + (f"; {_pct(v['shrink_above_reference_floor'])} of the part above the floor the plant reaches "
                    "on the reference." if v.get("shrink_above_reference_floor") is not None else "."))
    else:
        L.append(f"**{v['status']}**: {v.get('reason', '')}")
        for c in v.get("ambiguous", []):
            L.append(f"* {c['effect']}:{c['site']} {c['params']} (shrink {_pct(c['shrink'])})")
        best = v.get("best_attempt")
        if best:
            what = " + ".join(f"{e['effect']}:{e['site']}" for e in best["effects"]) or "no candidate"
            L.append(f"\nBest attempt: {what}, held-out gap {_mrad(r['gap_before']['total'])} -> "
                     f"{_mrad(best['gap_after']['total'])} mrad (shrink {_pct(best['shrink'])}"
                     + (f"; {_pct(best['explained_share'])} of the gap above the reference floor)."
                        if r["calibration"]["reference"] else ")."))
    L += _structure_lines(r, joints)
    L += ["", "## How far (held-out, mrad; gap = RMSE with the sensor's quantisation and the reading's noise taken out)", "",
          "| joint | RMSE before | gap before | gap after | RMSE after |", "|---|---|---|---|---|"]
    for j in joints:
        L.append(f"| {j} | {_mrad(r['gap_before']['rmse_per_joint'][j])} | {_mrad(r['gap_before']['per_joint'][j])} | "
                 f"{_mrad(v['gap_after']['per_joint'][j])} | {_mrad(v['gap_after']['rmse_per_joint'][j])} |")
    L += ["", "![gap per joint](gap.png)", "", "![before and after](before_after.png)", "",
          "## Where (all segments, replay RMSE in mrad)", "",
          "| regime | " + " | ".join(joints) + " |", "|---|" + "---|" * len(joints)]
    for row in r["localization"]:
        L.append(f"| {row['regime']} | " + " | ".join(_mrad(row["rmse"][j]) for j in joints) + " |")
    L.append("")
    L.append("Lag (measured behind simulated, cross-correlation of velocities): "
             + ", ".join(f"{j} {r['lag'][j]['rows']} rows" for j in joints) + ".")
    L += ["", "![heatmap](heatmap.png)", "", "## Which (candidates, ranked by held-out score)", "",
          "| rank | effect | site | params | gap after (mrad) | shrink |", "|---|---|---|---|---|---|"]
    for i, c in enumerate(r["candidates"], 1):
        ps = ", ".join(f"{k}={x:.4g}" for k, x in c["params"].items())
        L.append(f"| {i} | {c['effect']} | {c['site']} | {ps} | {_mrad(c['gap_after']['total'])} | {_pct(c['shrink'])} |")
    if r.get("refused"):
        L += ["", "Refused (the plant cannot replay them):", ""]
        L += [f"* {c['effect']}:{c['site']} ({c['stage']}): {c['reason']}" for c in r["refused"]]
    if r["combination_steps"]:
        L += ["", "Greedy combination steps: " + "; ".join(
            "+".join(f"{e['effect']}:{e['site']}" for e in s["effects"]) + f" -> {_pct(s['shrink'])}"
            for s in r["combination_steps"])]
    return "\n".join(L) + "\n"


def _structure_lines(r: dict, joints) -> list[str]:
    """What the residual left by the best model goes with (lab/gap/residual_structure.py)."""
    shape = r.get("residual_structure")
    if not shape:
        return []
    from lab.gap.residual_structure import describe

    after = " + ".join(f"{e['effect']}:{e['site']}" for e in shape.get("after", [])) or "no effect"
    L = ["", f"## What is left (held-out residual with {after})", "",
         _sentence(describe(shape["summary"])), "",
         "Share of each joint's residual variance explained by (speed, load and position: correlation ratio "
         "over 12 bins; lag: squared correlation with the set-point's change over the best lag):", "",
         "| joint | residual share | RMS (mrad) | speed | load | position | lag (rows) | bias | where |",
         "|---|---|---|---|---|---|---|---|---|"]
    for j in joints:
        c = shape["joints"].get(j)
        if not c:
            continue
        e = c["explained"]
        L.append(f"| {j} | {_pct(c['energy_share'])} | {_mrad(c['rms'])} | {e['speed']:.2f} | {e['load']:.2f} | "
                 f"{e['position']:.2f} | {e['lag']:.2f} ({c['lag_rows']}) | {c['bias_share']:.2f} | "
                 f"{c['where'] or 'n/a'} |")
    return L


def _sentence(text: str) -> str:
    return (text[:1].upper() + text[1:] + ".") if text else ""
