"""The oe estimator's contact decision: what counts as a push of the ground, and its levels.

A residual r = expected - measured counts the way a touchdown turns the joint (`FootLever`:
the ground can only push the foot up), d = -r * lever; a one-sided CUSUM on d with drift `drift`
and threshold `cusum_h`, or one d above `r_max`, is a contact; in a swing's descent d is measured
from its misfit baseline (`misfit_step`), so a leg its model leads is judged from where it is.
The levels are never hand-set: `calibrate` takes them from the model's own residuals on free
descents, `own_levels_job` from an adapted leg's recent free descents (capped at the trained
levels), together with those of the `upward_push` test that weighs femur and tibia together.
Decisions and measurements:
docs/design/oe-estimator.md.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from estimator.freerun_adapt import EVAL_COST
from hal.ax12 import RAD_PER_TICK

DRIFT_QUANTILE = 0.99  # free-motion d below this level does not accumulate
H_SAFETY = 1.5  # h_j = H_SAFETY x the largest free-motion CUSUM, and at least H_MIN
H_MIN = 2 * RAD_PER_TICK
R_MAX_SAFETY = 1.3
LEVER_FULL = 0.3  # normalised foot lever from which on a residual counts in full (FootLever)
COS_TIBIA_MIN = 0.2  # |cos theta_t| below this: femur and tibia nearly in line, the push unobservable


@dataclass(frozen=True)
class Calibration:
    """Decision statistics per joint, from free-run residuals on held-out free motion.
    h_by_tick, r_max_by_tick ((K, 3) or None): h and r_max at descent tick k (0: the descent's
    first tick), from what the free descents did from tick k on (`level_profiles`); row K - 1
    holds from there on. Row 0 equals cusum_h and r_max. None: the same levels on every tick."""

    drift: np.ndarray  # (3,) rad
    cusum_h: np.ndarray  # (3,) rad
    r_max: np.ndarray  # (3,) rad
    checked: np.ndarray  # (3,) bool
    h_by_tick: np.ndarray | None = None
    r_max_by_tick: np.ndarray | None = None

    def as_arrays(self) -> dict[str, np.ndarray]:
        out = {"drift": self.drift, "cusum_h": self.cusum_h, "r_max": self.r_max, "checked": self.checked}
        if self.h_by_tick is not None:
            out["cusum_h_by_tick"] = self.h_by_tick
            out["r_max_by_tick"] = self.r_max_by_tick
        return out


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


def cusum_run(d: np.ndarray, drift: np.ndarray) -> np.ndarray:
    """(T, J) the one-sided CUSUM of each joint, tick by tick, over one segment of directional
    residuals (T, J), from 0."""
    out = np.empty_like(d, dtype=float)
    s = np.zeros(len(drift))
    for k, row in enumerate(d):
        s = np.maximum(0.0, s + row - drift)
        out[k] = s
    return out


def cusum_peaks(d_segments: list[np.ndarray], drift: np.ndarray) -> np.ndarray:
    """Largest one-sided CUSUM of each joint over segments of directional residuals (T_i, J)."""
    peak = np.zeros(len(drift))
    for d in d_segments:
        if len(d):
            peak = np.maximum(peak, cusum_run(d, drift).max(axis=0))
    return peak


def level_profiles(d_segments: list[np.ndarray], residuals: list[np.ndarray], drift: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(K, J) h and r_max by descent tick, each segment starting at its descent's first tick:
    row k is H_SAFETY x the largest CUSUM and R_MAX_SAFETY x the largest |r| any free descent
    reached from its tick k on (at least H_MIN), so the levels never rise along a descent and
    every free descent stays within them at every tick, by the same margins as the single levels.
    K: the median descent's length; the last row, what the free descents did from there on,
    holds for later ticks (a descent into a hole goes on longer than most).
    Why: the free residual is not the same along a descent: the re-anchor at its first tick
    leaves a transient of about ten ticks (the servo's response to the goal turning down) that
    sets the single levels, while touchdowns come 40-70 ticks in, where the free CUSUM stays near
    0 (docs/design/oe-estimator.md, "Levels along the descent")."""
    n = max(1, int(np.median([len(x) for x in d_segments])))
    j = len(drift)
    peak = np.zeros((n, j))
    size = np.zeros((n, j))
    for d, r in zip(d_segments, residuals):
        later_cusum = np.maximum.accumulate(cusum_run(d, drift)[::-1], axis=0)[::-1]  # row k: the largest from k on
        later_size = np.maximum.accumulate(np.abs(r)[::-1], axis=0)[::-1]
        m = min(len(d), n)
        peak[:m] = np.maximum(peak[:m], later_cusum[:m])
        size[:m] = np.maximum(size[:m], later_size[:m])
    return np.maximum(H_SAFETY * peak, H_MIN), np.maximum(R_MAX_SAFETY * size, H_MIN)


def calibrate(residuals: list[np.ndarray], directions: list[np.ndarray],
              checked=(False, True, True), by_tick: bool = False) -> Calibration:
    """Decision statistics from free-motion segments: residuals (expected - measured) and the
    touchdown directions (`FootLever.directions` of the model's positions), each a list of
    (T_i, 3) arrays over the checked part of a swing. by_tick: the segments are descents, each
    from its first tick, as the gait checks them: the levels also by descent tick
    (`level_profiles`)."""
    if any(not (np.abs(s) <= 1.0).all() for s in directions):
        # e.g. model velocities, what this took before the foot-lever rule
        raise ValueError("calibrate: directions must lie in [-1, 1], as FootLever.directions gives")
    d = [directional(r, s) for r, s in zip(residuals, directions)]
    # The levels are those of the residual's size in free motion, either way: a quantile of the
    # one-sided d alone is set by the few free samples that lean the contact's way, too low to
    # hold on held-out free swings (docs/design/oe-estimator.md, "Levels").
    size = np.abs(np.concatenate(residuals))
    drift = np.quantile(size, DRIFT_QUANTILE, axis=0)
    h = np.maximum(H_SAFETY * cusum_peaks(d, drift), H_MIN)
    r_max = np.maximum(R_MAX_SAFETY * size.max(axis=0), H_MIN)
    h_by_tick = r_max_by_tick = None
    if by_tick:
        h_by_tick, r_max_by_tick = level_profiles(d, residuals, drift)
    return Calibration(drift, h, r_max, np.asarray(checked, dtype=bool), h_by_tick, r_max_by_tick)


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


# --- the per-tick decision: a contact must persist, and a leg off its model decides wider ------------

def confirm_step(st, c: int, x: float, reach: float, drift: float, h: float, r_max: float,
                 persist: bool = False) -> bool:
    """One sample x of decision channel c (0-2: a joint's directional residual, 3: the upward
    push) through the one-sided CUSUM; True if it shows a contact. In floats, O(1), on the leg's
    state `st` (lists of four: cusum, cusum0, x1, x2, x3, s1, s2, s3, over1, over2, pend, ref,
    reach1, free, free_cusum).

    A contact is the CUSUM over h, or a sample above r_max, as before, on samples that are not
    one-tick spikes. reach: how far this channel can move in one tick without a spike, what a
    full stop of the joint adds in a tick (the model's own per-tick motion along the lever, plus
    one tick of reading resolution; `lever_signed_reach`). A sample that left the last one by
    more than that (a bus glitch, a potentiometer spike) decides nothing until the next: if the
    next is back, nearer the one before it, the sample was a spike and leaves the CUSUM as if it
    had not come; if not, what it showed stands, a tick late. A sample alone on the other side
    of the drift from both its neighbours (a spike within reach, up or down) is likewise taken
    back once the next comes. persist (a leg whose readings have spiked): a decision resting on
    one sample over the drift waits for the next to be over it too, so that no spike, however
    small, is a touchdown by itself. What the free descent keeps for the next swing's widening
    (free, free_cusum: the largest sample and CUSUM, MARGIN + 1 ticks behind) leaves spikes out.
    Why: a touchdown keeps pushing the error one way at the speed the joint moved, a spike
    returns (docs/design/oe-estimator.md, "Spikes")."""
    s = st.cusum[c]
    x1 = st.x1[c]
    tol = reach
    fire = False
    pend = st.pend[c]
    if pend == 3:  # the last sample alone showed a contact: it stands if this one is over the drift too
        st.pend[c] = 0
        fire = x > drift
    elif pend:  # the last sample jumped out of reach
        st.pend[c] = 0
        ref = st.ref[c]
        back = x - ref
        if back < 0.0:
            back = -back
        stay = x - x1
        if stay < 0.0:
            stay = -stay
        tol = st.reach1[c] + reach  # two ticks of motion since the sample before it
        if back <= tol and back < stay:  # and this one is back, nearer the one before: a spike
            s = st.s1[c] = st.cusum0[c]  # gone from the CUSUM, and from what the free descent keeps
            x1 = st.x1[c] = ref
            st.over1[c] = st.over2[c]
            st.over2[c] = False
        else:
            tol = reach
            if pend == 2:
                fire = True  # it stayed: the contact it showed stands, a tick late
    over = x > drift
    if over != st.over1[c] and over == st.over2[c]:
        # the last sample, alone on the other side of the drift from both its neighbours (a
        # spike within reach, up or down), is taken back: as if it had not come
        s = st.s1[c] = st.cusum0[c]
        x1 = st.x1[c] = st.x2[c]
        st.over1[c] = over
    st.cusum0[c] = s
    v = s + x - drift
    s = st.cusum[c] = v if v > 0.0 else 0.0
    shows = over and (s > h or x > r_max)
    jump = x - x1
    if jump > tol or -jump > tol:  # out of reach of the last sample: the next one decides
        st.pend[c] = 2 if shows else 1
        st.ref[c] = x1
        st.reach1[c] = reach
    elif shows:
        if persist and not st.over1[c]:
            st.pend[c] = 3  # resting on this sample alone: the next decides
        else:
            fire = True
    # the free descent's largest sample, MARGIN + 1 ticks behind (`freerun_adapt`: the ticks
    # before a detection that may already hold the contact are not free)
    x3 = st.x3[c]
    if x3 > st.free[c]:
        st.free[c] = x3
    st.x3[c] = st.x2[c]
    st.x2[c] = x1
    st.x1[c] = x
    s3 = st.s3[c]  # and its largest CUSUM, as far behind
    if s3 > st.free_cusum[c]:
        st.free_cusum[c] = s3
    st.s3[c] = st.s2[c]
    st.s2[c] = st.s1[c]
    st.s1[c] = s
    st.over2[c] = st.over1[c]
    st.over1[c] = over
    return fire


def misfit_step(st, c: int, x: float, rate: float) -> float:
    """Sample x of decision channel c measured from the leg's misfit baseline: what the decision
    counts. The baseline (<= 0) follows the channel down, the way no contact moves it (the median
    of its last three samples, so not a one-tick spike), and comes back up by no more than `rate`
    a tick. A leg whose model leads it (a band on the femur: its channel sits 40-70 mrad the
    non-contact way through the descent, and drifts back slowly as the pose changes) is then
    judged by how fast its channel comes back: a touchdown at the speed the joint moved along its
    lever, a misfit that follows the pose slowly. Where the model fits, the channel stays within
    its free residual, and so does the baseline: a sample then reads at most that much higher
    than without it (measured: no decision changed on the unmodified leg's walks). In floats,
    O(1), no allocation, on the leg's state `st` (mb: the baseline; mx1, mx2: the last two
    samples).
    Why: docs/design/oe-estimator.md, "A femur band after a sudden change"."""
    x1, x2 = st.mx1[c], st.mx2[c]
    med = max(min(x, x1), min(max(x, x1), x2))
    b = st.mb[c] + rate
    if med < b:
        b = med
    if b > 0.0:
        b = 0.0
    st.mb[c] = b
    st.mx2[c] = x1
    st.mx1[c] = x
    return x - b


def catchup_rate(rate: float, w: float, du: float) -> float:
    """The misfit baseline's rate on a tick (`misfit_step`): `rate`, plus how much faster than its
    goal the model moves the same way (|w| - |du|, when w and du agree in sign), in the joint's
    own units. Why: a model whose state was put off its goal's path (a band holds the femur
    below its goal through a hold, the model creeps up; the goal turns down and the femur
    follows it at once) catches up by outrunning the goal, and the residual comes back at that
    speed, 3.7-5.8 mrad a tick on the femur band against a rate of 2.56; a touchdown comes while
    the model tracks its goal, where this adds nothing (docs/design/oe-estimator.md, "Why a
    femur band still stops early after a change")."""
    if w * du > 0.0:
        extra = (w if w > 0.0 else -w) - (du if du > 0.0 else -du)
        if extra > 0.0:
            return rate + extra
    return rate


def spike_joint(r1, r2, r, w) -> int:
    """The joint whose previous tick's residual r1 was a one-tick reading spike, or -1: it left r2
    by more than the joint moved in a tick plus twice the reading's resolution (|w| + 2 ticks: a
    reading flickers by a tick either way), and r is back, within two such reaches of r2 and
    nearer it than r1 (a step that stays is no spike: a joint breaking free of its dead band).
    In floats."""
    for j in range(3):
        reach = (w[j] if w[j] > 0.0 else -w[j]) + 2.0 * RAD_PER_TICK
        a = r1[j] - r2[j]
        b = r[j] - r2[j]
        b = b if b > 0.0 else -b
        c = r[j] - r1[j]
        c = c if c > 0.0 else -c
        if (a > reach or -a > reach) and b <= 2.0 * reach and b < c:
            return j
    return -1


def widening(last_free: float | None) -> float:
    """The factor on a swing's decision levels (drift, h, r_max alike), >= 1: how far beyond what
    its levels were set on the leg's last free descent went (`_LegState.mismatch`: its largest
    contact-way sample over r_max / R_MAX_SAFETY, its largest CUSUM over h / H_SAFETY, worst
    channel). None (nothing detected last time: a missed contact could be anywhere in it): 1.
    The levels scale as the residual does, and come back to 1 once a swing run by the adapted
    model stays within them. docs/design/oe-estimator.md, "A leg suddenly off its model"."""
    return last_free if last_free is not None and last_free > 1.0 else 1.0


def lever_signed_reach(r, w, th, lf_scale: float, a_f: float, a_t: float) -> tuple:
    """`lever_signed` and, per joint, how far that value can move in one tick without a spike
    (`confirm_step`): |w| along the same clipped lever (what a full stop of the joint adds in a
    tick), plus one tick of reading resolution. w: the model's per-tick velocity."""
    s12 = math.sin(th[1] + th[2])
    lf = lf_scale * (a_f * math.cos(th[1]) + a_t * s12)
    lt = s12 / LEVER_FULL
    lf = 1.0 if lf > 1.0 else (-1.0 if lf < -1.0 else lf)
    lt = 1.0 if lt > 1.0 else (-1.0 if lt < -1.0 else lt)
    return (abs(r[0]), -r[1] * lf, -r[2] * lt,
            abs(w[0]) + RAD_PER_TICK, abs(w[1] * lf) + RAD_PER_TICK, abs(w[2] * lt) + RAD_PER_TICK)


def upward_push_reach(r, w, th, a_f: float, a_t: float) -> tuple:
    """(`upward_push`, how far it can move in one tick without a spike): the push that a full stop
    of both joints adds in a tick (|w| each, with the worse sign), plus one tick of reading
    resolution on each."""
    ct = math.cos(th[2])
    if abs(ct) < COS_TIBIA_MIN:
        return 0.0, RAD_PER_TICK
    cft = math.cos(th[1] + th[2])
    kf = -cft / ct
    kt = -(a_f * math.sin(th[1]) / a_t - cft) / ct
    return r[1] * kf + r[2] * kt, abs(kf) * (abs(w[1]) + RAD_PER_TICK) + abs(kt) * (abs(w[2]) + RAD_PER_TICK)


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
    levels). Returns (drift, h, r_max, (push drift, push h, push r_max)). The joints' CUSUM runs
    on the drift the decision uses, the capped one.
    Why: the adapted model's free residual on the leg it learned is smaller than the trained
    model's, whose levels a contact would first have to climb; the trained levels stay an upper
    bound, so a leg never becomes less sensitive than trained (docs/design/oe-estimator.md,
    "Own levels"). In floats, one descent or one joint per step: it runs inside the estimator's
    per-tick budget."""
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
    # h is measured on the drift the decision uses: a leg noisier than trained has its drift
    # capped at the trained one, and its CUSUM then drains slower than on its own drift.
    used = [min(drift[j], float(trained.drift[j])) for j in range(3)] + [drift[3]]
    peak = [0.0, 0.0, 0.0, 0.0]
    for ds in d_segments:  # cusum_peaks
        c = [0.0, 0.0, 0.0, 0.0]
        for row in ds:
            for j in range(4):
                v = c[j] + row[j] - used[j]
                c[j] = v if v > 0.0 else 0.0
                if c[j] > peak[j]:
                    peak[j] = c[j]
        yield EVAL_COST * len(ds) / 4
    h = [max(H_SAFETY * peak[j], H_MIN) for j in range(4)]
    h_joints = [min(h[j], float(trained.cusum_h[j])) for j in range(3)]
    r_joints = [min(r_max[j], float(trained.r_max[j])) for j in range(3)]
    return used[:3], h_joints, r_joints, (drift[3], h[3], r_max[3])

