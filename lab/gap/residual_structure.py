"""What a residual the vocabulary leaves goes with: where it sits and which structure is missing (pure).

Input: the held-out residual r (rows, J, simulated minus measured) and, per row and joint, the
features it is compared with, all taken from the replay, never from the measurement (a feature
made from the measurement contains r itself: set minus *measured* correlates with any residual):

* speed: the simulated joint velocity (signed, so an odd law such as friction shows);
* load: the gravity torque at the simulated pose where the plant offers it, else the
  simulated tracking error set minus simulated (the effort the servo's loop puts in);
* position: the simulated joint angle;
* lag: the set-point's change over L rows, set(t) - set(t - L), for the L in 1..MAX_LAG that
  fits best (what a transport delay of L rows leaves).

How much of a joint's residual variance a feature explains: for speed, load and position the
correlation ratio (the share of the variance of r taken by its mean in BINS equal-count bins
of the feature: any smooth law, odd or even, a hump at low speed included), adjusted for the
number of bins so that noise scores about 0; for the lag the squared linear correlation at
the best L (a delay is linear). A constant bias (mean over the rows) is reported apart, as the
share of the residual's energy in its mean. Where it sits: each joint's share of the residual
energy, and per joint the regimes at rest / moving slowly / moving fast (split at the median
moving speed) and loaded / unloaded (split at the median |load|), each with its share of the
rows and of the joint's residual energy; the regime that concentrates the energy most (energy
share over row share) is the joint's `where`.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

BINS = 12
MAX_LAG = 10  # rows
STILL = 0.02  # rad/s: below it a joint is at rest
MIN_ROWS = 40  # a joint (or regime) with fewer valid rows is not analysed
ALSO = 0.05  # features within this share of the strongest are named with it
MIN_SHARE = 0.1  # a feature explaining less is no structure
FEATURES = ("speed", "load", "position", "lag")


def explained_share(r: np.ndarray, x: np.ndarray, bins: int = BINS) -> float:
    """The share of the variance of r explained by its mean in equal-count bins of x (the
    correlation ratio eta^2, adjusted for the bins: about 0 for noise, 1 for r = f(x))."""
    r, x = np.asarray(r, float), np.asarray(x, float)
    n = len(r)
    if n < 2 * bins or not np.isfinite(x).all():
        return 0.0
    total = float(np.sum((r - r.mean()) ** 2))
    if total <= 0:
        return 0.0
    groups = np.array_split(r[np.argsort(x, kind="stable")], bins)
    k = len(groups)
    if k < 2:
        return 0.0
    between = sum(len(g) * (g.mean() - r.mean()) ** 2 for g in groups)
    eta2 = between / total
    adjusted = 1.0 - (1.0 - eta2) * (n - 1) / max(n - k, 1)
    return float(min(max(adjusted, 0.0), 1.0))


def lag_share(r: np.ndarray, deltas: Sequence[np.ndarray]) -> tuple[float, int, float]:
    """(share, L, correlation): the squared linear correlation of r with set(t) - set(t - L)
    at the best L (deltas[L - 1]); L = 0 when none correlates."""
    best = (0.0, 0, 0.0)
    r = np.asarray(r, float)
    rc = r - r.mean()
    sr = float(np.sqrt(np.sum(rc * rc)))
    if sr <= 0:
        return best
    for lag, d in enumerate(deltas, 1):
        dc = d - d.mean()
        sd = float(np.sqrt(np.sum(dc * dc)))
        if sd <= 0:
            continue
        c = float(np.dot(rc, dc) / (sr * sd))
        if c * c > best[0]:
            best = (c * c, lag, c)
    return best


def regimes(r: np.ndarray, speed: np.ndarray, load: np.ndarray) -> list[dict]:
    """One joint's residual in the regimes of the module doc: name, share of rows, share of
    the energy, RMS."""
    energy = float(np.sum(r * r))
    a = np.abs(speed)
    moving = a >= STILL
    split = float(np.median(a[moving])) if moving.sum() >= 2 else np.inf
    masks = {"at rest": ~moving, "moving slowly": moving & (a < split), "moving fast": moving & (a >= split)}
    la = np.abs(load)
    lsplit = float(np.median(la))
    if np.ptp(la) > 0:
        masks["loaded"] = la > lsplit
        masks["unloaded"] = la <= lsplit
    out = []
    for name, m in masks.items():
        if m.sum() == 0:
            continue
        out.append({"regime": name, "rows_share": float(m.mean()),
                    "energy_share": float(np.sum(r[m] ** 2) / energy) if energy > 0 else 0.0,
                    "rms": float(np.sqrt(np.mean(r[m] ** 2)))})
    return out


def joint_structure(r: np.ndarray, feats: Mapping[str, np.ndarray], deltas: Sequence[np.ndarray]) -> dict:
    """The structure of one joint's residual (valid rows only): explained shares per feature,
    the best lag, the bias, the regimes and the joint's `where` and `goes_with`."""
    n = len(r)
    energy = float(np.mean(r * r)) if n else 0.0
    out: dict = {"rows": int(n), "rms": float(np.sqrt(energy)) if n else 0.0,
                 "bias_share": float(r.mean() ** 2 / energy) if energy > 0 else 0.0}
    if n < MIN_ROWS or energy <= 0:
        out.update(explained={f: 0.0 for f in FEATURES}, lag_rows=0, lag_correlation=0.0, regimes=[], where=None,
                   goes_with=[])
        return out
    explained = {f: explained_share(r, feats[f]) for f in ("speed", "load", "position")}
    explained["lag"], lag, corr = lag_share(r, deltas)
    out["explained"] = explained
    out["lag_rows"], out["lag_correlation"] = int(lag), float(corr)
    regs = regimes(r, feats["speed"], feats["load"])
    out["regimes"] = regs
    usable = [g for g in regs if g["rows_share"] >= 0.05]
    top = max(usable, key=lambda g: g["energy_share"] / g["rows_share"], default=None)
    out["where"] = top["regime"] if top and top["energy_share"] > top["rows_share"] * 1.2 else "everywhere"
    out["goes_with"] = goes_with(explained, out["bias_share"])
    return out


def goes_with(explained: Mapping[str, float], bias_share: float = 0.0) -> list[str]:
    """The features that explain the residual's variation (the strongest first, those within
    ALSO of it with it); "bias" first for a residual that is mostly a constant whose variation
    no feature explains well (a law such as r ~ load has a mean too: that is the load's); []
    for no structure."""
    ranked = sorted(explained.items(), key=lambda kv: -kv[1])
    top = ranked[0][1] if ranked else 0.0
    found = [f for f, s in ranked if s >= top - ALSO and s >= MIN_SHARE]
    if bias_share >= 0.5 and top < 0.5:
        return ["bias"] + found
    return found


def structure(r: np.ndarray, feats: Mapping[str, np.ndarray], deltas: Sequence[np.ndarray],
              joints: Sequence[str], valid: np.ndarray | None = None, period: float | None = None) -> dict:
    """The residual's structure over all joints: energy share per joint, each joint's
    `joint_structure`, and the summary `{joint, where, goes_with, lag_s}` for the joint that
    carries most of it. feats[f] and deltas[L - 1] are (rows, J) like r."""
    r = np.asarray(r, float)
    valid = np.ones(r.shape, dtype=bool) if valid is None else valid
    energy = np.array([float(np.sum(r[valid[:, j], j] ** 2)) for j in range(r.shape[1])])
    total = float(energy.sum())
    per = {}
    for j, name in enumerate(joints):
        m = valid[:, j]
        per[name] = joint_structure(r[m, j], {f: feats[f][m, j] for f in ("speed", "load", "position")},
                                    [d[m, j] for d in deltas])
        per[name]["energy_share"] = float(energy[j] / total) if total > 0 else 0.0
    carrier = joints[int(np.argmax(energy))] if total > 0 else None
    summary = {"joint": carrier, "where": None, "goes_with": [], "explained": {}, "lag_rows": None, "lag_s": None,
               "energy_share": 0.0}
    if carrier is not None:
        c = per[carrier]
        summary.update(where=c["where"], goes_with=c["goes_with"], explained=c["explained"],
                       energy_share=c["energy_share"])
        if "lag" in c["goes_with"]:  # the lag only where it is the structure (else the best L means nothing)
            summary["lag_rows"] = c["lag_rows"]
            summary["lag_s"] = None if period is None else c["lag_rows"] * period
    return {"joints": per, "summary": summary}


def describe(summary: Mapping) -> str:
    """One phrase for the report and the verdict's reason."""
    if not summary.get("joint"):
        return "no residual is left"
    where = summary.get("where") or "everywhere"
    parts = [f"the residual sits at {summary['joint']} ({100 * summary.get('energy_share', 0):.0f} % of it), "
             + ("all over its motion" if where == "everywhere" else where)]
    gw = list(summary.get("goes_with") or [])
    if not gw:
        parts.append("and goes with none of speed, load, position or a lagged set-point (noise-like)")
    elif gw[0] == "bias":
        parts.append("and is mostly a constant bias" + (f", varying with {' and '.join(gw[1:])}" if gw[1:] else ""))
    else:
        names = [f"the set-point {summary['lag_rows']} rows earlier" if f == "lag" else f for f in gw]
        parts.append("and goes with " + " and ".join(names))
    return " ".join(parts)


def features_of(segments, sims, period: float, gravity_load=None) -> tuple[dict, list]:
    """(feats, deltas) for residual rows 1.. of every segment (as lab.gap.fit.residuals): the
    features of the module doc from the replays `sims` and the segments' set-points (with the
    rows before each segment, where it has them, for the lag)."""
    speed, load, pos = [], [], []
    deltas: list[list[np.ndarray]] = [[] for _ in range(MAX_LAG)]
    for s, p in zip(segments, sims):
        p = np.asarray(p, float)
        v = np.gradient(p, period, axis=0) if len(p) >= 2 else np.zeros_like(p)
        speed.append(v[1:])
        pos.append(p[1:])
        if gravity_load is not None:
            load.append(np.asarray(gravity_load(p), float)[1:])
        else:
            load.append((s.set - p)[1:])
        before = s.before_set if s.before_set is not None and len(s.before_set) else s.set[:1]
        ext = np.concatenate([np.repeat(before[:1], MAX_LAG, axis=0), before, s.set])
        k0 = len(ext) - len(s.set)
        for lag in range(1, MAX_LAG + 1):
            deltas[lag - 1].append(ext[k0 + 1:] - ext[k0 + 1 - lag:len(ext) - lag])
    feats = {"speed": np.concatenate(speed), "load": np.concatenate(load), "position": np.concatenate(pos)}
    return feats, [np.concatenate(d) for d in deltas]
