"""Our contact estimator: the free-run model, a CUSUM decision on its own error statistics, and
online adaptation of each leg's model during free motion.

Decision (per joint j, during the descent). The free-run residual r = expected - measured is
counted the way a touchdown moves the joint: the ground can only push the foot up, and a push
turns femur and tibia the way their foot lever d z_foot / d theta points (`FootLever`, from the
link lengths), so d = -r * lever_j (lever_j in [-1, 1], full from LEVER_FULL on). A contact
makes d grow positive; in free motion d is small. A residual the other way is not a contact,
however large: before this rule, d was signed along the model's own velocity, and a leg with a
rubber band on the femur, held ~10 ticks below a goal parked at the femur limit at the apex
while the model moved on towards it, read as blocked (measured, contact benchmark, rubber(t)
unadapted: 80.7 premature stops per 100 swings before, 0 after; rubber(f) adapted 81.4 -> 0).
The band's lead now costs recall instead on an unadapted femur (rubber(f), rubber(f,t): every
touchdown late, the contact must first make up the offset); adaptation learns it within about
two swings per leg (measured: the first 12 swings of the warm-up late, none after).
A one-sided CUSUM accumulates what exceeds the free-motion level:
    S_j(k) = max(0, S_j(k-1) + d_j(k) - drift_j)
Contact when S_j > h_j on a checked joint, or when d_j exceeds the largest free-motion level
r_max_j (a blow that needs no accumulation); on a leg deciding on its own levels, also when
the push test below fires. drift_j, h_j and r_max_j all come from the
model's free-run residuals on free motion of the same kind as the decision is made on (the
descents of swings in the air, `calibrate`), never from a hand-set constant: drift_j is a high
quantile of |r_j| (the residual's size in free motion, either way), h_j the largest CUSUM the
free data produced times a safety factor, r_max_j the largest |r_j| times a safety factor.

Adaptation (`estimator.freerun_adapt`). Each swing's goals and measurements from the lift-off
re-anchor on are recorded; when the leg's next swing starts, the part known to be free (up to
`MARGIN` ticks before the detection, or the ascent alone if nothing was detected) is replayed
through a recursive prediction-error update of a candidate copy of the leg's parameters, spread
over the following update calls. The candidate is projected into a region around the trained
parameters and replaces them (from the next swing start on) only if its free-run error on that
segment and on the last accepted one is no larger than the trained model's. Why descents too:
learning from the ascent alone (the earlier design, live RPEM after LIFT_OFF_TICKS) does not
carry over the apex, where the goal reverses and a leg with a spring, friction or play lingers
where the model moves on, so the descent's residual grew as under a contact (premature stops;
measured: weight(t) 29/100, loosen(t) 28.7/100 against 0 unadapted). Also tried and measured
worse: a Kalman observer with a per-swing load state, an EKF adapting the parameters as states.

Thresholds under adaptation. A leg starts on drift, h and r_max calibrated on the trained model;
once its adaptation has accepted models, it decides on its own levels (`own_levels_job`): what
`calibrate` gives on the free descents of its most recent accepted segments, each run by the
model accepted next, which was not fitted on it (out of sample), as few segments as hold
`freerun_adapt.LEVEL_SAMPLES` (the levels follow the model in use), each level capped at the
trained one. Why: the acceptance rule only admits a model whose free-run error on the leg's
recent free motion is no larger than the trained model's, so the trained levels bound it from
above, but loosely: on rubber(f) the adapted femur's free |r| 0.99 quantile on rough walks is
4.5 mrad against the trained 7.2 (measured), and a touchdown had to climb the difference, a tick
late on 22 % of touchdowns (pooled, 4 walks). An unchanged leg, whose candidates rarely beat the
trained model, keeps the trained levels. Measured (benchmark protocol, rough seeds 1-4, adapted):
rubber(f) 3-tick detections 22.2 % -> 14.9 %, misses (> 3 ticks) 4/405 -> 2/402, premature 0.

Push test (legs on their own levels). The per-joint rule asks each joint alone whether it turned
the way a vertical push turns it. A bump's edge pushes the foot up and inward; the tibia then
turns inward, against its vertical lever, and only the femur counts (measured: the rubber(f)
adapted touchdowns 4 ticks late in the contact benchmark were these, front legs, the tibia
residual 9-27 mrad the other way). So a leg on its own levels also tests the upward push that
both joints imply together (`upward_push`, e_z J^-T (measured - expected), the two servos taken
as equally stiff), with a one-sided CUSUM whose drift, h and r_max `own_levels_job` sets on the
same free descents by the same rule. Only there: J^-T mixes both joints' residuals, so a model
that does not fit the leg reads its unmodelled torque as a force. Measured (first detections
recomputed on logged walks, push levels from vanilla free descents): rubber(t) unadapted raised
100 false alarms in 102 swings; on adapted legs with their own push levels, none new.

State. Reset from the measurement (at rest) at swing start, as the gait requires; the position is
re-anchored on the measurement twice more, never the velocity: after the lift-off ticks (a loaded
leg springs back as its foot unloads, which no free-motion model knows) and at the first tick of
the descent, the last instant known to be free. The decision then sees only what the descent
itself does.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator import model_store
from estimator.freerun import N_FEATURES, GravityShape, LegModel
from estimator.freerun_adapt import EVAL_COST, MARGIN, MAX_SAMPLES, FreeSegment, SwingReplayAdaptation
from gait.contact import Estimate
from gait.robot import JOINT_NAMES
from hal.ax12 import RAD_PER_TICK

KIND = "oe"
DRIFT_QUANTILE = 0.99  # free-motion d below this level does not accumulate
H_SAFETY = 1.5  # h_j = H_SAFETY x the largest free-motion CUSUM, and at least H_MIN
H_MIN = 2 * RAD_PER_TICK
R_MAX_SAFETY = 1.3
LIFT_OFF_TICKS = 25  # swing ticks before the first re-anchor: the foot is still unloading
LEVER_FULL = 0.3  # normalised foot lever from which on a residual counts in full (FootLever)
COS_TIBIA_MIN = 0.2  # |cos theta_t| below this: femur and tibia nearly in line, the push unobservable


@dataclass(frozen=True)
class Calibration:
    """Decision statistics per joint, from free-run residuals on held-out free motion."""

    drift: np.ndarray  # (3,) rad
    cusum_h: np.ndarray  # (3,) rad
    r_max: np.ndarray  # (3,) rad
    checked: np.ndarray  # (3,) bool

    def as_arrays(self) -> dict[str, np.ndarray]:
        return {"drift": self.drift, "cusum_h": self.cusum_h, "r_max": self.r_max, "checked": self.checked}


@dataclass(frozen=True)
class FootLever:
    """Which way an upward push of the ground on the foot turns femur and tibia: the sign of
    d z_foot / d theta (DESIGN 4: z = a_f sin tf - a_t cos(tf + tt); the generalised force of a
    vertical push F is F dz/dtheta). The ground can only push the foot up, so a touchdown moves
    each joint the way its lever points, whatever the model is doing; a residual the other way
    (a spring holding the femur below its goal at the apex, a model that leads the leg) is not
    a contact."""

    femur: float  # a_f, m
    tibia: float  # a_t, m

    @classmethod
    def from_robot(cls, robot) -> FootLever:
        return cls(robot.femur.length, robot.tibia.length)

    def directions(self, th: np.ndarray) -> np.ndarray:
        """(..., 3) joint angles -> (..., 3) directions in [-1, 1] (coxa 0: the push is vertical).
        The lever, normalised by the longest it can be, over LEVER_FULL, clipped: where the
        lever is short (the foot right below the knee for the tibia) a push hardly turns the
        joint, and a residual there says little about contact either way."""
        th = np.asarray(th, dtype=float)
        s12 = np.sin(th[..., 1] + th[..., 2])
        out = np.zeros_like(th)
        lf = (self.femur * np.cos(th[..., 1]) + self.tibia * s12) / (self.femur + self.tibia)
        out[..., 1] = np.clip(lf / LEVER_FULL, -1.0, 1.0)
        out[..., 2] = np.clip(s12 / LEVER_FULL, -1.0, 1.0)
        return out


def directional(r: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Residual (expected - measured) counted the way a touchdown moves the joint
    (`FootLever.directions`); the coxa, which the vertical push does not turn, unsigned."""
    d = -r * directions
    d[..., 0] = np.abs(r[..., 0])
    return d


def upward_push(r, th, a_f: float, a_t: float) -> float:
    """The upward push of the ground on the foot that the residual (expected - measured) of
    femur and tibia implies, for one tick in floats: F_z = e_z . J^-T (measured - expected), J the
    sagittal foot Jacobian d(rho, z)/d(theta_f, theta_t) (DESIGN 4), both servos taken as equally
    stiff (the same AX-12 position loop), times a_f: in rad, the femur deflection the same push
    gives on a horizontal femur over a vertical tibia. Where `lever_signed` asks each joint
    alone whether it turned the way a vertical push turns it, this weighs both together, so a
    push up and inward (a bump's edge: tibia turned inward, against its vertical lever) counts
    for what it is. 0 where femur and tibia are nearly in line (|cos theta_t| < COS_TIBIA_MIN)."""
    ct = math.cos(th[2])
    if abs(ct) < COS_TIBIA_MIN:
        return 0.0
    cft = math.cos(th[1] + th[2])
    return (-r[1] * cft - r[2] * (a_f * math.sin(th[1]) / a_t - cft)) / ct


_DEFAULT_LEVER: FootLever | None = None


def default_lever() -> FootLever:
    global _DEFAULT_LEVER
    if _DEFAULT_LEVER is None:
        from gait.robot import load_robot

        _DEFAULT_LEVER = FootLever.from_robot(load_robot())
    return _DEFAULT_LEVER


def cusum_peaks(d_segments: list[np.ndarray], drift: np.ndarray) -> np.ndarray:
    """Largest one-sided CUSUM of each joint over segments of directional residuals (T_i, J)."""
    peak = np.zeros(len(drift))
    for d in d_segments:
        s = np.zeros(len(drift))
        for row in d:
            s = np.maximum(0.0, s + row - drift)
            peak = np.maximum(peak, s)
    return peak


def calibrate(residuals: list[np.ndarray], directions: list[np.ndarray],
              checked=(False, True, True)) -> Calibration:
    """Decision statistics from free-motion segments: residuals (expected - measured) and the
    touchdown directions (`FootLever.directions` of the model's positions), each a list of
    (T_i, 3) arrays over the checked part of a swing."""
    if any(not (np.abs(s) <= 1.0).all() for s in directions):
        # e.g. model velocities, what this took before the foot-lever rule
        raise ValueError("calibrate: directions must lie in [-1, 1], as FootLever.directions gives")
    d = [directional(r, s) for r, s in zip(residuals, directions)]
    # The levels are those of the residual's size in free motion, either way: a quantile of the
    # one-sided d alone is set by the few free samples that lean the contact's way (measured: the
    # tibia's fell to the 2-tick floor and a held-out free air swing in 12 raised an alarm).
    size = np.abs(np.concatenate(residuals))
    drift = np.quantile(size, DRIFT_QUANTILE, axis=0)
    h = np.maximum(H_SAFETY * cusum_peaks(d, drift), H_MIN)
    r_max = np.maximum(R_MAX_SAFETY * size.max(axis=0), H_MIN)
    return Calibration(drift, h, r_max, np.asarray(checked, dtype=bool))


def lever_scale(lever: FootLever) -> float:
    """The femur lever's normalisation in `lever_signed`: full from LEVER_FULL on."""
    return 1.0 / ((lever.femur + lever.tibia) * LEVER_FULL)


def lever_signed(r, th, lf_scale: float, a_f: float, a_t: float) -> tuple:
    """`directional(r, FootLever.directions(th))` for one tick, in floats (the per-tick path and
    the own-levels job): |r| on the coxa, -r x the clipped foot lever on femur and tibia."""
    s12 = math.sin(th[1] + th[2])
    lf = lf_scale * (a_f * math.cos(th[1]) + a_t * s12)
    lt = s12 / LEVER_FULL
    return (abs(r[0]), -r[1] * (1.0 if lf > 1.0 else (-1.0 if lf < -1.0 else lf)),
            -r[2] * (1.0 if lt > 1.0 else (-1.0 if lt < -1.0 else lt)))


def _quantile(values: list[float], q: float) -> float:
    """np.quantile's default (linear) estimate, in floats (no numpy call on the per-tick path);
    a high quantile needs only the largest few values, not a full sort."""
    n = len(values)
    x = q * (n - 1)
    lo = int(x)
    top = heapq.nlargest(n - lo, values)  # top[i]: the (n - 1 - i)-th smallest
    a_lo = top[-1]
    a_hi = top[-2] if len(top) > 1 else a_lo
    return a_lo + (a_hi - a_lo) * (x - lo)


def own_levels_job(descents: list, trained: Calibration, lever: FootLever):
    """Generator (work units of `freerun_adapt`): the decision levels `calibrate` gives on an
    adapted leg's own free descents [(residual, expected) per tick], each no higher than the
    trained model's, and the same three levels of the `upward_push` test (which has no trained
    levels: module doc). Returns (drift, h, r_max, (push drift, push h, push r_max)).
    Why: the trained levels are set on the trained model's air swings; the adapted model's
    free residual on the leg it learned is smaller (measured, rubber(f) adapted, rough walks: femur
    |r| 0.99 quantile 4.5 mrad against the trained 7.2), and the contact must first climb the gap
    (a tick late on ~1 in 4 touchdowns). The trained levels stay an upper bound (the acceptance
    rule of `freerun_adapt`), so a leg never becomes less sensitive than trained. In floats, one
    descent or one joint per step: it runs inside the estimator's per-tick budget."""
    lf_scale = lever_scale(lever)
    a_f, a_t = lever.femur, lever.tibia
    sizes: list[list[float]] = [[], [], [], []]  # |r| of coxa, femur, tibia; |push|
    d_segments = []
    for desc in descents:
        ds = []
        for r, th in desc:
            p = upward_push(r, th, a_f, a_t)
            ds.append(lever_signed(r, th, lf_scale, a_f, a_t) + (p,))
            for j in range(3):
                sizes[j].append(abs(r[j]))
            sizes[3].append(abs(p))
        d_segments.append(ds)
        yield EVAL_COST * len(desc) / 4
    drift, r_max = [], []
    for j in range(4):
        drift.append(_quantile(sizes[j], DRIFT_QUANTILE))
        r_max.append(max(R_MAX_SAFETY * max(sizes[j]), H_MIN))
        yield EVAL_COST * len(sizes[j]) / 100  # heapq.nlargest: ~30 us for 500 values
    peak = [0.0, 0.0, 0.0, 0.0]
    for ds in d_segments:  # cusum_peaks
        c = [0.0, 0.0, 0.0, 0.0]
        for row in ds:
            for j in range(4):
                v = c[j] + row[j] - drift[j]
                c[j] = v if v > 0.0 else 0.0
                if c[j] > peak[j]:
                    peak[j] = c[j]
        yield EVAL_COST * len(ds) / 4
    h = [max(H_SAFETY * peak[j], H_MIN) for j in range(4)]
    trained_levels = (trained.drift, trained.cusum_h, trained.r_max)
    joints = [[min(lv[j], float(t[j])) for j in range(3)] for lv, t in zip((drift, h, r_max), trained_levels)]
    return joints[0], joints[1], joints[2], (drift[3], h[3], r_max[3])


class _LegState:
    """One swinging leg, in plain floats: the free run's state and the decision's CUSUM."""

    __slots__ = ("th", "w", "last_measured", "cusum", "push_cusum", "ticks", "checking",
                 "goals", "meas", "anchor", "descent", "detected")

    def __init__(self, measured: list[float]):
        self.th = list(measured)
        self.w = [0.0, 0.0, 0.0]
        self.last_measured = list(measured)
        self.cusum = [0.0, 0.0, 0.0]
        self.push_cusum = 0.0
        self.ticks = 0
        self.checking = False
        # the swing's record for adaptation (from the lift-off re-anchor on)
        self.goals: list | None = None
        self.meas: list | None = None
        self.anchor: tuple | None = None
        self.descent: int | None = None
        self.detected: int | None = None

    def free_segment(self) -> FreeSegment | None:
        """The part of this swing known to be free of contact (module doc), or None."""
        if self.goals is None:
            return None
        if self.detected is not None:
            end = self.detected - MARGIN
        elif self.descent is not None:
            end = self.descent  # nothing detected: a missed contact could be anywhere after
        else:
            return None  # never checked (an open-loop swing): where it touched down is unknown
        end = min(end, MAX_SAMPLES)
        if end <= 0:
            return None
        d = self.descent if self.descent is not None and 0 < self.descent < end else None
        return FreeSegment(tuple(self.goals[:end]), tuple(self.meas[:end]), self.anchor[0], self.anchor[1], d)


class FreeRunModel:
    """Parameters, gravity shape and calibration: what a model file holds."""

    def __init__(self, params: np.ndarray, grav: GravityShape, calibration: Calibration | None,
                 meta: dict | None = None, psi_rms: np.ndarray | None = None, leg: str | None = None):
        if params.shape != (3, N_FEATURES) or not np.isfinite(params).all():
            raise ValueError(f"free-run parameters must be finite (3, {N_FEATURES})")
        self.params = params
        self.leg = leg  # the leg it was trained on (None: any)
        # RMS of the position sensitivities on training motion: the adaptation's prior scale
        self.psi_rms = np.ones_like(params) if psi_rms is None else psi_rms
        self.grav = grav
        self.calibration = calibration
        self.meta = dict(meta or {})

    def save(self, path: str | Path, *, data_sha256: str | None = None) -> None:
        model_store.save_model(
            path, kind=KIND, history=1, joints=JOINT_NAMES, leg=self.leg, data_sha256=data_sha256,
            arrays={"params": self.params, "psi_rms": self.psi_rms, **self.calibration.as_arrays(),
                    "gravity": np.array([self.grav.femur_near, self.grav.tibia_far])},
            training=self.meta,
            params={"drift_quantile": DRIFT_QUANTILE, "h_safety": H_SAFETY,
                    "r_max_safety": R_MAX_SAFETY, "lift_off_ticks": LIFT_OFF_TICKS},
        )

    @classmethod
    def from_stored(cls, s: model_store.StoredModel, where: str = "model") -> "FreeRunModel":
        if s.kind != KIND:
            raise model_store.ModelFormatError(f"{where}: a {s.kind!r} model, not {KIND!r}")
        if tuple(s.joints) != JOINT_NAMES:
            raise model_store.ModelFormatError(f"{where}: joints {s.joints}, expected {JOINT_NAMES}")
        g = s.array("gravity", (2,), where)
        cal = Calibration(
            s.array("drift", (3,), where), s.array("cusum_h", (3,), where),
            s.array("r_max", (3,), where), s.array("checked", (3,), where).astype(bool),
        )
        if (cal.drift < 0).any() or (cal.cusum_h <= 0).any() or (cal.r_max <= 0).any():
            raise model_store.ModelFormatError(f"{where}: decision statistics must be positive")
        psi_rms = s.array("psi_rms", (3, N_FEATURES), where)
        if (psi_rms < 0).any():
            raise model_store.ModelFormatError(f"{where}: psi_rms must be >= 0")
        return cls(s.array("params", (3, N_FEATURES), where), GravityShape(float(g[0]), float(g[1])),
                   cal, s.training, psi_rms, s.leg)

    @classmethod
    def load(cls, path: str | Path) -> "FreeRunModel":
        return cls.from_stored(model_store.load_model(path, KIND), str(path))


class FreeRunEstimator:
    """ContactEstimator over a FreeRunModel, with per-leg online adaptation.

    The per-tick path runs on plain floats (`LegModel`); adaptation records the swing and
    spends a bounded amount of work per call on finished swings (`SwingReplayAdaptation`):
    `time_update` measures it."""

    def __init__(self, model: FreeRunModel, *, adapt: bool = True, name: str = KIND,
                 lever: FootLever | None = None):
        self.model = model
        lever = lever or default_lever()
        self._a_f, self._a_t = lever.femur, lever.tibia
        self._lf = lever_scale(lever)
        self.name = name
        self.adapt = adapt
        self._legs: dict[int, _LegState] = {}
        self._models: dict[int, LegModel] = {}
        self._adapt: dict[int, SwingReplayAdaptation] = {}
        self._lever = lever
        cal = model.calibration
        self._trained_levels = (cal.drift.tolist(), cal.cusum_h.tolist(), cal.r_max.tolist())
        self._levels: dict[int, tuple] = {}  # per leg, once its adaptation has own levels
        self._push: dict[int, tuple] = {}  # per leg, with them: (drift, h, r_max) of the push test
        self._checked = [j for j in range(3) if cal.checked[j]]
        self._push_checked = bool(cal.checked[1] and cal.checked[2])  # the push reads both

    def _model(self, leg: int) -> LegModel:
        m = self._models.get(leg)
        if m is None:
            m = self._models[leg] = LegModel(self.model.params, self.model.grav)
        return m

    def params(self, leg: int) -> np.ndarray:
        m = self._models.get(leg)
        return self.model.params if m is None else np.array(m.rows)

    def reset_adaptation(self) -> None:
        self._models.clear()
        self._adapt.clear()
        self._levels.clear()
        self._push.clear()

    def levels(self, leg: int) -> tuple:
        """(drift, h, r_max) per joint the decision of `leg` uses now."""
        return self._levels.get(leg, self._trained_levels)

    def push_levels(self, leg: int) -> tuple | None:
        """(drift, h, r_max) of the `upward_push` test of `leg`, or None: not tested (module doc)."""
        return self._push.get(leg)

    def adaptation(self, leg: int) -> SwingReplayAdaptation:
        ad = self._adapt.get(leg)
        if ad is None:
            trained, lever = self.model.calibration, self._lever
            ad = self._adapt[leg] = SwingReplayAdaptation(
                LegModel(self.model.params, self.model.grav), self.model.psi_rms,
                levels_job=lambda descents: own_levels_job(descents, trained, lever))
        return ad

    def adaptation_updates(self, leg: int) -> int:
        """Replayed samples in the accepted updates of `leg` so far."""
        ad = self._adapt.get(leg)
        return 0 if ad is None else ad.stats["steps"]

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        if self.adapt:
            ad = self.adaptation(leg)
            prev = self._legs.get(leg)
            seg = prev.free_segment() if prev is not None else None
            if seg is not None:
                ad.submit(seg)
            self._models[leg] = ad.accepted  # a swing runs on one model from start to end
            if ad.own_levels is not None:  # and on one set of decision levels
                drift, h, r_max, push = ad.own_levels
                self._levels[leg] = (drift, h, r_max)
                if self._push_checked:
                    self._push[leg] = push
        # A swing starts from rest: the state is the measurement with zero velocity.
        self._legs[leg] = _LegState([float(v) for v in measured])

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        st = self._legs.get(leg)
        if st is None:
            self.start_swing(leg, measured, goal)
            st = self._legs[leg]
        model = self._model(leg)
        y = measured.tolist() if isinstance(measured, np.ndarray) else [float(v) for v in measured]
        u = goal.tolist() if isinstance(goal, np.ndarray) else [float(v) for v in goal]
        if st.ticks == LIFT_OFF_TICKS or (checking and not st.checking):
            # Re-anchor the position on the last measurement known to be free of contact: once
            # the foot has unloaded (the lift-off transient of a loaded leg is not in the model)
            # and when the descent begins. The velocity stays the model's own: no measured
            # derivative (10-bit, noisy) enters the free run.
            st.th = list(st.last_measured)
            if self.adapt and st.ticks == LIFT_OFF_TICKS:
                st.goals, st.meas, st.anchor = [], [], (tuple(st.th), tuple(st.w))
            if checking and not st.checking and st.goals is not None:
                st.descent = len(st.goals)
        st.checking = checking
        if st.goals is not None and st.detected is None and len(st.goals) <= MAX_SAMPLES + MARGIN:
            st.goals.append(u)
            st.meas.append(y)
        th, w = st.th, st.w
        phis = model.regressors(th, w, u)
        v = model.velocities(phis)
        r = [0.0, 0.0, 0.0]
        for j in range(3):
            w[j] = v[j]
            th[j] += v[j]
            r[j] = th[j] - y[j]
        st.ticks += 1
        st.last_measured = y
        contact = False
        if checking:
            drift, h, r_max = self._levels.get(leg, self._trained_levels)
            cusum = st.cusum
            d = lever_signed(r, th, self._lf, self._a_f, self._a_t)
            for j in self._checked:
                dj = d[j]
                c = cusum[j] + dj - drift[j]
                cusum[j] = c if c > 0.0 else 0.0
                if c > h[j] or dj > r_max[j]:
                    contact = True
            push = self._push.get(leg)
            if push is not None:
                p = upward_push(r, th, self._a_f, self._a_t)
                c = st.push_cusum + p - push[0]
                st.push_cusum = c if c > 0.0 else 0.0
                if c > push[1] or p > push[2]:
                    contact = True
            if contact and st.goals is not None and st.detected is None:
                st.detected = len(st.goals) - 1
        if self.adapt:
            ad = self._adapt.get(leg)
            if ad is not None and ad.busy:
                ad.work()
        return Estimate(np.array(th), np.array(r), contact)


def time_update(model: FreeRunModel, n: int = 2000, *, adapting: bool = True, repeats: int = 5,
                clock: str = "wall") -> float:
    """Median microseconds per `FreeRunEstimator.update` of one leg, over `repeats` runs of n
    calls: swings of 100 ticks on a moving goal (80 ascending, 20 checked), the leg 3 mrad off
    the model (a changed leg). adapting=True: adaptation on, so most calls also replay a finished
    swing (the first swing's calls have none; steady state ~3/4 of the calls do work).
    clock="cpu": process CPU time instead of wall time (for a loaded machine)."""
    from estimator.freerun import time_update as _time

    est = FreeRunEstimator(model, adapt=adapting)
    q = np.array([0.0, 0.3, -0.3])
    goals = [q + np.array([0.1 * np.sin(0.05 * i), 0.2 * np.sin(0.03 * i), 0.2 * np.sin(0.04 * i)])
             for i in range(100)]
    state = {"k": 0, "meas": q}

    def call():
        k = state["k"] % 100
        state["k"] += 1
        if k == 0:
            est.start_swing(0, state["meas"], goals[0])
        e = est.update(0, goals[k], state["meas"], k >= 80)
        state["meas"] = e.expected + 0.003

    for _ in range(200):  # two swings: the adaptation's queue is in its steady state
        call()
    return 1e6 * _time(call, n, repeats, clock)
