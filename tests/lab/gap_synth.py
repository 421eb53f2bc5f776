"""Synthetic logs and a toy plant for the gap diagnosis's fast tests (not a test module).

`bench_log` runs the XL-330 bench plant itself over a long commanded motion and quantises it
like the encoder: the diagnosis of such a log knows the truth and costs about a second.
`ToyPlant` is three independent first-order joints with a handful of effects, cheap enough to
exercise the search logic (which candidates a combination tries) in a fraction of a second.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from lab.gap.bench_plant import load_bench_plant
from lab.gap.plant import EffectSite, ParamSpec, Segment
from lab.logio import JointLog

PLANT_TOML = Path(__file__).parents[2] / "lab" / "gap" / "plants" / "xl330-pendulum.toml"


def bench_plant():
    return load_bench_plant(PLANT_TOML)


def commands(n: int, period: float, seed: int = 0, piece: int = 200) -> np.ndarray:
    """Swings of different amplitude and speed and smoothed steps with holds, alternating."""
    rng = np.random.default_rng(seed)
    t = np.arange(piece) * period
    parts, last = [], 0.0
    for i in range(-(-n // piece)):
        if i % 2:
            amp, f = rng.uniform(0.3, 1.0), rng.uniform(0.5, 2.0)
            g = last + amp * np.sin(2 * np.pi * f * t)
        else:
            levels = np.r_[last, rng.uniform(-0.9, 0.9, 3)]
            held = np.repeat(levels, -(-piece // 4))[:piece]
            g = np.convolve(np.r_[np.full(7, last), held, np.full(7, held[-1])], np.ones(15) / 15, mode="valid")
            g[:8] = last
        parts.append(g)
        last = float(g[-1])
    return np.concatenate(parts)[:n]


def bench_log(plant=None, n: int = 2400, effects: Sequence = (), calibration: Mapping | None = None,
              seed: int = 0, kp: float = 400, sensor=None, goal: np.ndarray | None = None) -> JointLog:
    """The bench plant's own free run over `goal` (default: `commands`), read through the
    encoder (and through `sensor(y) -> y'` first, a distortion outside the vocabulary)."""
    plant = plant or bench_plant()
    goal = commands(n, plant.period, seed) if goal is None else np.asarray(goal, dtype=float)
    n = len(goal)
    seg = Segment(goal[:, None], np.full((n, 1), goal[0]), 0.0, {"kp": str(kp)})
    y = plant.simulate([seg], dict(calibration or {}), list(effects))[0][:, 0]
    if sensor is not None:
        y = sensor(y)
    meas = np.round(y / plant.resolution) * plant.resolution
    return JointLog({"period": f"{plant.period:g}", "source": "synthetic", "kp": f"{kp:g}"},
                    np.arange(n) * plant.period, None, (plant.joint,), goal[:, None], meas[:, None])


def lagging_leg_segments(n_seg: int, n: int, seed: int = 0) -> list[Segment]:
    """Leg-plant segments of lagging sine motions (each joint's reading one tick behind its
    goal), n rows after 30 rows of history each: no world needed."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_seg):
        t = np.arange(n + 30) * 0.01
        goal = np.column_stack([0.3 * np.sin(rng.uniform(1, 4) * t + rng.uniform(0, 6)),
                                -0.4 + 0.3 * np.sin(rng.uniform(1, 4) * t), 0.9 + 0.4 * np.sin(rng.uniform(1, 4) * t)])
        meas = np.vstack([goal[:1], goal[:-1]])
        out.append(Segment(goal[30:], meas[30:], i * 2.0, {}, goal[:30], meas[:30]))
    return out


def site_of(plant, key: str):
    return next(s for s in plant.effect_sites() if s.key == key)


class ToyPlant:
    """Three independent joints a, b, c following their goal as a first-order lag with
    inertia, y[k+1] = y[k] + rate e - spring y[k] - coulomb sign(e) + (1 - damping) KEEP (y[k] -
    y[k-1]), e = goal[k - delay] - y[k]; read as y + offset. Effects: gain (on the rate),
    viscous (damping), spring, coulomb and offset at every joint, delay at all."""

    name = "toy"
    joints = ("a", "b", "c")
    period = 0.01
    resolution = 0.001
    RATE = 0.2
    KEEP = 0.5  # share of the last step's motion carried into the next (no damping)

    def calibration_params(self):
        return ()

    def effect_sites(self):
        P = ParamSpec
        out = []
        for j in self.joints:
            out += [EffectSite("gain", j, (P("factor", 0.3, 3.0, 1.0),)),
                    EffectSite("viscous_friction", j, (P("damping", 0.0, 1.0, 0.0),)),
                    EffectSite("spring", j, (P("stiffness", 0.0, 0.05, 0.0),)),
                    EffectSite("coulomb_friction", j, (P("friction", 0.0, 0.01, 0.0),)),
                    EffectSite("offset", j, (P("offset", -0.05, 0.05, 0.0),))]
        out.append(EffectSite("delay", "all", (P("delay", 0.0, 0.1, 0.0),)))
        return tuple(out)

    def _fold(self, effects):
        rate, damping, spring, coulomb, offset = (np.full(3, self.RATE), np.zeros(3), np.zeros(3), np.zeros(3),
                                                  np.zeros(3))
        delay = 0.0
        for site, values in effects:
            v = float(values[0])
            if site.effect == "delay":
                delay = v
                continue
            j = self.joints.index(site.site)
            if site.effect == "gain":
                rate[j] *= v
            elif site.effect == "viscous_friction":
                damping[j] = v
            elif site.effect == "spring":
                spring[j] = v
            elif site.effect == "coulomb_friction":
                coulomb[j] = v
            elif site.effect == "offset":
                offset[j] = v
        return rate, damping, spring, coulomb, offset, delay / self.period

    def simulate(self, segments, calibration, effects):
        return self.simulate_many(segments, calibration, [effects])[0]

    def simulate_many(self, segments, calibration, effect_sets):
        """All sets and segments in one pass over the rows (padded by holding the last goal)."""
        if not segments or not effect_sets:
            return [[] for _ in effect_sets]
        folds = [self._fold(e) for e in effect_sets]
        lens = [len(s) for s in segments]
        n = max(lens)
        rows = [(f, s) for f in folds for s in segments]
        rate, damping, spring, coulomb, offset = (np.array([f[i] for f, _ in rows]) for i in range(5))
        goal = np.empty((n, len(rows), 3))
        for r, (f, s) in enumerate(rows):
            m = len(s)
            pos = np.clip(np.arange(n) - f[5], 0, m - 1)
            i0 = np.floor(pos).astype(int)
            i1 = np.minimum(i0 + 1, m - 1)
            w = (pos - i0)[:, None]
            goal[:, r] = (1 - w) * s.set[i0] + w * s.set[i1]
        y = np.empty((n, len(rows), 3))
        y[0] = np.array([s.meas[0] for _, s in rows]) - offset
        # the motion at row 0: the last step before it (the segment's history), else none
        step = np.array([s.meas[0] - s.before_meas[-1] if s.before_meas is not None and len(s.before_meas)
                         else np.zeros(3) for _, s in rows])
        for k in range(n - 1):
            e = goal[k] - y[k]
            step = rate * e - spring * y[k] - coulomb * np.sign(e) + self.KEEP * (1 - damping) * step
            y[k + 1] = y[k] + step
        y += offset
        S = len(segments)
        return [[y[:lens[i], m * S + i].copy() for i in range(S)] for m in range(len(folds))]


def toy_log(effects: Sequence = (), n: int = 1800, seed: int = 0, noise: Sequence[float] = (0, 0, 0)) -> JointLog:
    """The toy plant's own free run over commands for its three joints (+ Gaussian noise per
    joint, an error no effect explains), read at its resolution."""
    plant = ToyPlant()
    goal = np.column_stack([commands(n, plant.period, seed + j, piece=150) for j in range(3)])
    seg = Segment(goal, np.tile(goal[:1], (n, 1)), 0.0, {})
    y = plant.simulate([seg], {}, list(effects))[0]
    y = y + np.random.default_rng(seed).normal(size=y.shape) * np.asarray(noise)
    meas = np.round(y / plant.resolution) * plant.resolution
    return JointLog({"period": "0.01", "source": "toy"}, np.arange(n) * plant.period, None, plant.joints, goal, meas)
