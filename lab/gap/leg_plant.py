"""The SCARAB leg on its block as a fast numpy plant for the gap diagnosis (`--plant leg`).

Why not replay through the MuJoCo world: diagnosing one log fits ~25 candidate effects with tens
of replays each; the world runs all 18 joints at 1 kHz in a Python loop (~30x real time), so a
5-minute log would take hours. This plant is the same physics written for one leg and vectorised
over the replay segments (every segment advances in the same numpy operation), so a replay of
the whole log costs as many numpy steps as one segment has physics steps.

What it models, as the world does (hal/emulator/world.py, servo_model.py):
  * the leg: estimator.dynamic.LegDynamics (point masses at the link centres plus thin-rod
    inertia about them, gravity -z in the leg frame; the block keeps the trunk level),
  * each joint's servo: rotor inertia, gear damping and gear (Coulomb) friction reflected to the
    joint; the AX-12 firmware's compliance curve (margin, slope, punch, Torque Limit) on the
    integer error between the goal ticks and the 10-bit potentiometer reading, at 1 kHz; the
    DC motor line tau = k_t/R (d V - k_e w) (MotorConstants),
  * the DESIGN 5.3 effects at the sites a leg on a block can show them: payload (mass at the
    link's centre of mass; femur and tibia only - gravity does not load the coxa axis and its
    inertia change is < 1 % of the rotor's), spring (on the link angle), backlash (a separate
    motor body and link body with a free play between them; a soft tooth contact at the
    ends), coulomb/viscous friction, gain, torque_limit, delay (goal line in 1 ms steps), offset.
Coulomb friction and the backlash teeth are MuJoCo's soft constraints, as in the world (a hard
stick-slip friction left the calibrated plant 0.34 mrad from a vanilla reference, the soft one
0.16; a rigid inelastic tooth let a loose coxa's limit cycle drift out of phase). With a
backlash, the leg runs at the world's 1 kHz and its friction and tooth forces are solved
together through the links' mass matrix, damping implicit, as MuJoCo does (`coupled_step`):
the free tibia link of a loose joint is pushed by the femur's gear friction, which the
one-by-one solve missed (a 7 rad/s^2 error that lost a limit cycle's phase within 0.1 s).
Where the motor sits inside the play, and the leg's speeds, at a segment's start are fitted
on the log's rows before the segment (`_start_state`).

Calibration parameters (what `--reference` fits): a torque scale of the servo drive, the gear
damping and friction, and a transport delay, all global to the leg.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from estimator.dynamic import _ARRAY, LegDynamics
from lab.gap.plant import EffectSite, Effects, ParamSpec, Segment
from gait.robot import JOINT_NAMES, LEG_NAMES, Robot, load_robot
from hal.ax12 import CENTER_TICK, MAX_TICK, RAD_PER_TICK, quantize_slope
from hal.emulator.servo_model import MotorConstants

PERIOD = 0.01  # s, the leg logs' sample period
SUBSTEPS = 5  # 2 ms steps: as accurate as the firmware's 1 kHz against the world (docs/gap.md), half the cost
MAX_DELAY = 0.1  # s, upper bound of the delay parameters
START_GUESSES = 7  # motor places across the play tried on a segment's history (LegPlant._start_state)
MOTOR_SPEED_GUESSES = (-1.0, 0.0, 1.0)  # rad/s, motor speed relative to the link's, times each place
MIN_HISTORY = 10  # rows of history needed to fit them


def _stick(v, d):
    """Coulomb friction over one step: velocity change d (>= 0) removed, never reversing."""
    return np.where(np.abs(v) <= d, 0.0, v - np.copysign(d, v))


# MuJoCo's frictionloss is a soft constraint (default solref 0.02 1, solimp 0.9 0.95): below
# the friction limit it does not stop the joint, it pulls the velocity towards a slow creep,
# a = (1 - d) a0 - d b v with d = 0.9, b = 2 / (0.95 * 0.02 s). A gravity-loaded joint in the
# servo's dead band therefore creeps to where the drive holds it, instead of sticking anywhere
# the friction could hold (the hard-stick model leaves ~1 mrad there: docs/gap.md, "Floor").
SOFT_IMPEDANCE = 0.9
SOFT_B = 2.0 / (0.95 * 0.02)


# The world's backlash tooth is a MuJoCo joint limit, solref "0.004 1" (world.PLAY_SOLREF),
# default solimp (0.9 0.95 0.001 0.5 2): a critically damped contact of 4 ms that the link
# penetrates, not a rigid inelastic stop. Over a limit cycle of the loose joint the difference
# decides whether the cycle lasts.
TOOTH_TC = 0.004
TOOTH_IMP = (0.9, 0.95, 0.001)  # impedance at zero / full penetration, width (rad)
TOOTH_B = 2.0 / (TOOTH_IMP[1] * TOOTH_TC)
TOOTH_K = 1.0 / (TOOTH_IMP[1] ** 2 * TOOTH_TC ** 2)
PLAY_DAMPING = 1e-4  # N*m*s/rad between motor and link inside the play (the world's, world.PLAY_DAMPING)


def _soft_tooth(r, v, vm, vn, vmn, half, has_play, jr, ilink, dt):
    """Link and motor velocities after a step with the tooth contact at |r| = half (r = link -
    motor angle): the relative acceleration is pulled towards the limit's reference, as
    MuJoCo's soft constraint does (a = (1 - d) a0 + d a_ref, pushing only). The impulse is
    shared by the link (its diagonal inertia `ilink`) and the rotor. Only for `coupled = False`
    (the plant before the coupled solve, kept for comparison in docs/gap.md)."""
    pen = np.abs(r) - half
    touch = has_play & (pen > 0)
    if not touch.any():
        return vn, vmn
    s = np.sign(r)
    a0 = s * ((vn - v) - (vmn - vm)) / dt  # outward relative acceleration without the tooth
    x = np.clip(pen / TOOTH_IMP[2], 0.0, 1.0)
    imp = TOOTH_IMP[0] + (TOOTH_IMP[1] - TOOTH_IMP[0]) * np.where(x < 0.5, 2 * x * x, 1 - 2 * (1 - x) ** 2)
    aref = -TOOTH_B * s * (v - vm) - TOOTH_K * imp * pen
    dvr = np.where(touch, dt * np.minimum(imp * (aref - a0), 0.0), 0.0)  # outward change, <= 0
    return vn + s * dvr * jr / (jr + ilink), vmn - s * dvr * ilink / (jr + ilink)


SOLVER_SWEEPS = 3  # Gauss-Seidel sweeps of the coupled constraint solve (weak couplings: converged)
PLAY_SUBSTEPS = 10  # steps per tick with play: the world's 1 kHz (a loose joint's limit cycle is chaotic;
                    # at 2 ms the replay from the world's exact state loses it within ~0.3 s, at 1 ms it holds)


def _soft_friction(v0, v_free, d, dt):
    """Friction over one step as MuJoCo's soft frictionloss: v0 the velocity before the step,
    v_free after it without friction, d (>= 0) the most friction can remove (F dt / m)."""
    need = SOFT_IMPEDANCE * (SOFT_B * dt * v0 + (v_free - v0))
    return v_free - np.clip(need, -d, d)


@dataclass(frozen=True)
class _Folded:
    """Calibration and effects folded into per-joint numbers for one simulate call."""

    leg: LegDynamics
    inertia: tuple[float, float, float]  # rod inertia about each link's centre, kg m^2
    drive: np.ndarray  # (3,) N m per V of drive voltage (gain included)
    brake: np.ndarray  # (3,) N m s/rad back-EMF damping (gain included)
    cap: np.ndarray  # (3,) N m servo torque cap
    damping: float  # gear damping on the motor
    friction: float  # gear Coulomb friction on the motor
    extra_damping: np.ndarray  # (3,) on the link angle
    extra_friction: np.ndarray  # (3,)
    spring_k: np.ndarray  # (3,)
    spring_moment: np.ndarray  # (3,) sum k * rest
    play: np.ndarray  # (3,) rad of backlash
    offset: np.ndarray  # (3,) rad the sensor reads off
    delay_steps: int


class LegPlant:
    """One SCARAB leg on the block; implements lab.gap.plant.Plant."""

    joints = JOINT_NAMES
    period = PERIOD

    def __init__(self, robot: Robot | None = None, leg: str = "LF", substeps: int = SUBSTEPS):
        if leg not in LEG_NAMES:
            raise ValueError(f"unknown leg {leg!r}; legs are {', '.join(LEG_NAMES)}")
        self.robot = robot or load_robot()
        self.leg_name = leg
        self.name = f"leg:{leg}"
        self.substeps = int(substeps)
        r = self.robot
        s = r.servo
        self._base_leg = LegDynamics.from_robot(r)
        self._rods = tuple(l.mass * l.length ** 2 / 12.0 for l in r.links)
        self._motor = MotorConstants.from_servo(s)
        self._armature = s.reflected_inertia
        spec = r.leg(leg)
        self._sign = np.array([j.sign for j in spec.joints], dtype=float)
        self._map_offset = np.array([j.offset for j in spec.joints], dtype=float)
        # compliance curve as the firmware applies it, drive voltage per integer tick error
        e = np.arange(-MAX_TICK, MAX_TICK + 1, dtype=float)
        tl = s.torque_limit / MAX_TICK
        punch = min(s.punch, s.torque_limit) / MAX_TICK
        excess = np.abs(e) - s.compliance_margin
        ramp = punch + (tl - punch) * np.clip(excess / float(quantize_slope(s.compliance_slope)), 0.0, 1.0)
        self._lut = np.where(excess > 0, ramp, 0.0) * np.sign(e) * s.supply_voltage
        self._stall = s.stall_torque * s.supply_voltage / 12.0

    def describe(self) -> str:
        return (f"SCARAB leg {self.leg_name} on its block: analytic 3-link dynamics + AX-12 firmware model, "
                f"numpy, {self.substeps} steps per {self.period * 1000:g} ms tick")

    # --- the parameter spaces ---------------------------------------------------------------
    def calibration_params(self) -> tuple[ParamSpec, ...]:
        s = self.robot.servo
        return (
            ParamSpec("torque_scale", 0.5, 2.0, 1.0, ""),
            ParamSpec("damping", 0.0, 1.0, s.reflected_damping, "N*m*s/rad"),
            ParamSpec("friction", 0.0, 0.5, s.reflected_friction, "N*m"),
            ParamSpec("delay", 0.0, MAX_DELAY, 0.0, "s"),
        )

    def effect_sites(self) -> tuple[EffectSite, ...]:
        r = self.robot
        out = []
        for j, name in enumerate(JOINT_NAMES):
            if name == "coxa":
                continue  # module docstring: a coxa payload does not show on the block
            m = r.links[j].mass
            out.append(EffectSite("payload", name, (ParamSpec("mass", -0.8 * m, 0.3, 0.0, "kg"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("spring", name, (ParamSpec("stiffness", 0.0, 1.0, 0.2, "N*m/rad"),
                                                  ParamSpec("rest", -3.0, 3.0, 0.0, "rad"))))
        for name in JOINT_NAMES:
            out.append(EffectSite("backlash", name, (ParamSpec("play", 0.002, 0.5, 0.05, "rad"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("coulomb_friction", name, (ParamSpec("friction", -0.05, 0.5, 0.0, "N*m"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("viscous_friction", name, (ParamSpec("damping", -0.15, 1.0, 0.0, "N*m*s/rad"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("gain", name, (ParamSpec("factor", 0.2, 3.0, 1.0, ""),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("torque_limit", name, (ParamSpec("torque", 0.05, 1.5, 0.5, "N*m"),)))
        out.append(EffectSite("delay", "all", (ParamSpec("delay", 0.0, MAX_DELAY, 0.01, "s"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("offset", name, (ParamSpec("offset", -0.5, 0.5, 0.0, "rad"),)))
        return tuple(out)

    resolution = RAD_PER_TICK  # the potentiometer's quantum; the diagnosis discounts its noise

    def gravity_load(self, q: np.ndarray) -> np.ndarray:
        """(n, 3) gravity torque on each joint at positions q (N*m), for localisation."""
        *_, gf, gt = self._base_leg.terms(tuple(np.asarray(q, dtype=float).T), (0.0, 0.0, 0.0), _ARRAY)
        return np.column_stack([np.zeros(len(q)), gf, gt])

    def check_log(self, log) -> list[str]:
        warnings = []
        legs = log.legs() if hasattr(log, "legs") else ()
        if legs and self.leg_name not in legs:
            warnings.append(f"the log is of leg {', '.join(legs)}, the plant models {self.leg_name}")
        return warnings

    # --- folding ------------------------------------------------------------------------------
    def _fold(self, calibration: Mapping[str, float], effects: Effects) -> _Folded:
        cal = {p.name: p.start for p in self.calibration_params()}
        unknown = set(calibration) - set(cal)
        if unknown:
            raise ValueError(f"unknown calibration parameter(s) {', '.join(sorted(unknown))}")
        cal.update({k: float(v) for k, v in calibration.items()})
        mass = list(self._base_leg.mass)
        com = list(self._base_leg.com)
        inertia = list(self._rods)
        gain = np.ones(3)
        cap = np.full(3, np.inf)
        extra_damping, extra_friction = np.zeros(3), np.zeros(3)
        spring_k, spring_moment = np.zeros(3), np.zeros(3)
        play, offset = np.zeros(3), np.zeros(3)
        delay = cal["delay"]
        for site, values in effects:
            v = [float(x) for x in values]
            if len(v) != len(site.params):
                raise ValueError(f"{site.key}: expected {len(site.params)} value(s), got {len(v)}")
            if site.effect == "delay":
                delay += v[0]
                continue
            if site.site not in JOINT_NAMES:
                raise ValueError(f"{site.key}: the leg plant has no site {site.site!r}")
            j = JOINT_NAMES.index(site.site)
            e = site.effect
            if e == "payload":
                dm = v[0]
                pos = v[1] if len(v) > 1 else self._base_leg.com[j]
                total = mass[j] + dm
                if total <= 1e-4:
                    raise ValueError(f"{site.key}: the link mass would be {total:g} kg")
                c = (mass[j] * com[j] + dm * pos) / total
                inertia[j] = inertia[j] + mass[j] * (com[j] - c) ** 2 + dm * (pos - c) ** 2
                inertia[j] = max(inertia[j], 1e-9)
                mass[j], com[j] = total, c
            elif e == "spring":
                spring_k[j] += v[0]
                spring_moment[j] += v[0] * (v[1] if len(v) > 1 else 0.0)
            elif e == "backlash":
                play[j] += v[0]
            elif e == "coulomb_friction":
                extra_friction[j] += v[0]
            elif e == "viscous_friction":
                extra_damping[j] += v[0]
            elif e == "gain":
                gain[j] *= v[0]
            elif e == "torque_limit":
                cap[j] = min(cap[j], v[0])
            elif e == "offset":
                offset[j] += v[0]
            else:
                raise ValueError(f"the leg plant does not model effect {e!r}")
        b = self._base_leg
        leg = LegDynamics(b.a_c, b.a_f, b.a_t, tuple(com), tuple(mass), False, b.g)
        drive = self._motor.drive_gain * cal["torque_scale"] * gain
        return _Folded(leg, tuple(inertia), drive, drive * self._motor.back_emf, cap, cal["damping"],
                       cal["friction"], extra_damping, extra_friction, spring_k, spring_moment, play, offset,
                       int(round(min(max(delay, 0.0), 2 * MAX_DELAY) / (self.period / self.substeps))))

    # --- simulation ---------------------------------------------------------------------------
    def simulate(self, segments: Sequence[Segment], calibration: Mapping[str, float],
                 effects: Effects) -> list[np.ndarray]:
        return self.simulate_many(segments, calibration, [effects])[0]

    def simulate_many(self, segments: Sequence[Segment], calibration: Mapping[str, float],
                      effect_sets: Sequence[Effects]) -> list[list[np.ndarray]]:
        """`simulate` for several effect sets at once (one numpy pass over sets x segments);
        the diagnosis uses it when a plant offers it. Result [set][segment]."""
        return self.simulate_pairs(segments, [(calibration, e) for e in effect_sets])

    def simulate_pairs(self, segments: Sequence[Segment],
                       pairs: Sequence[tuple[Mapping[str, float], Effects]]) -> list[list[np.ndarray]]:
        """Like simulate_many, each set with its own calibration (batched calibration fits).
        Sets with a backlash run in their own pass: they need 1 ms steps, the coupled
        constraint solve and the start-state fit, the others do not."""
        if not segments or not pairs:
            return [[] for _ in pairs]
        for s in segments:
            if s.set.ndim != 2 or s.set.shape[1] != 3 or s.meas.shape != s.set.shape or len(s) < 2:
                raise ValueError("leg plant segments must be (n >= 2, 3) set and meas arrays")
        folds = [self._fold(c, e) for c, e in pairs]
        loose = [i for i, f in enumerate(folds) if (f.play > 0).any()]
        firm = [i for i, f in enumerate(folds) if not (f.play > 0).any()]
        out: list = [None] * len(pairs)
        for group in (firm, loose):
            if group:
                for i, sims in zip(group, self._simulate_folds(segments, [folds[i] for i in group])):
                    out[i] = sims
        return out

    def _simulate_folds(self, segments: Sequence[Segment], folds: list[_Folded]) -> list[list[np.ndarray]]:
        M, S = len(folds), len(segments)
        p = _stack(folds, S)
        lengths = np.array([len(s) for s in segments])
        n_max = int(lengths.max())
        # Pad short segments by holding their last goal; padded rows are dropped at the end.
        goal_q = np.empty((n_max, S, 3))
        meas0 = np.empty((S, 3))
        vel0 = np.empty((S, 3))
        for i, s in enumerate(segments):
            n = len(s)
            goal_q[:n, i] = s.set
            goal_q[n:, i] = s.set[-1]
            meas0[i] = s.meas[0]
            vel0[i] = _initial_velocity(s.meas, self.period)
        goal_ticks = np.clip(np.rint(CENTER_TICK + self._sign * (goal_q + self._map_offset) / RAD_PER_TICK),
                             0, MAX_TICK)
        goal_ticks = np.tile(goal_ticks, (1, M, 1))  # rows: set-major, then segment
        R = M * S
        out = np.empty((n_max, R, 3))
        out[0] = np.tile(meas0, (M, 1))
        q = out[0] - p.offset  # link angles
        v = np.tile(vel0, (M, 1))
        q, v, qm, vm = self._start_state(p, q, v, segments, M)
        self._run(p, goal_ticks, q, v, qm, vm, out)
        return [[out[:n, m * S + i].copy() for i, n in enumerate(lengths)] for m in range(M)]

    soft_friction = True  # MuJoCo's soft frictionloss (as the world); False: hard stick-slip
    soft_tooth = True  # backlash teeth as the world's soft joint limit; False: inelastic, rigid
    coupled = True  # with play: friction and teeth solved together (_run.coupled_step); False: one by one

    def _friction_law(self, dt):
        """(v0, v_free, d) -> velocity after a step with friction."""
        if self.soft_friction:
            return lambda v0, v_free, d: _soft_friction(v0, v_free, d, dt)
        return lambda v0, v_free, d: _stick(v_free, d)

    def _start_state(self, p: _Folded, q, v, segments, M):
        """Link and motor angles and speeds at row 0: the measured link state (position of
        row 0, velocity from a line through rows 0-3), and where there is play, the state the
        log's rows before the segment show.

        The measured start shows the link, not where the motor sits inside the play, and a
        wrong guess offsets the replay by up to the play or puts the loose joint's limit cycle
        out of phase. So the hidden state is fitted on the log's rows before the segment
        (`before_*`, past data only): the plant is replayed over them from START_GUESSES motor
        places across the play times MOTOR_SPEED_GUESSES motor speeds relative to the link,
        and the replay that matches the history best gives the leg's whole state at row 0
        (links kept inside their readings' quantisation cells): inside a limit cycle the
        speeds from four 10-bit readings are too coarse to keep the cycle's phase, and the
        femur's speed pushes a loose tibia (docs/gap.md, "Backlash"). A history that does not
        tell (a still link) keeps the guess nearest the gravity side. Without history: the
        link as measured and the motor on the tooth gravity pushes the link against (its
        inertia is tiny next to the rotor's)."""
        play = p.play > 0
        if not play.any():
            return q, v, q.copy(), v.copy()
        half = p.play / 2
        *_, gf, gt = p.leg.terms(tuple(q.T), tuple(np.zeros_like(q).T), _ARRAY)
        resting = np.where(play, q + np.sign(np.column_stack([np.zeros(len(q)), gf, gt])) * half, q)
        lengths = np.array([0 if s.before_set is None else len(s.before_set) for s in segments])
        H = int(lengths.max())
        if H < MIN_HISTORY:
            return q, v, resting, v.copy()
        S = len(segments)
        guesses = [(f, dv) for f in np.linspace(-1.0, 1.0, START_GUESSES) for dv in MOTOR_SPEED_GUESSES]
        K = len(guesses)
        # history rows and row 0, padded at the front by holding the first history row
        hq = np.empty((H + 1, S, 3))
        hg = np.empty((H + 1, S, 3))
        for i, (s, n) in enumerate(zip(segments, lengths)):
            hq[H, i], hg[H, i] = s.meas[0], s.set[0]
            if n:
                hq[H - n:H, i], hg[H - n:H, i] = s.before_meas, s.before_set
            first_q, first_g = (s.before_meas[0], s.before_set[0]) if n else (s.meas[0], s.set[0])
            hq[:H - n, i], hg[:H - n, i] = first_q, first_g
        hq = np.tile(hq, (1, M * K, 1))  # rows: guess-major, then set, then segment
        ticks = np.clip(np.rint(CENTER_TICK + self._sign * (np.tile(hg, (1, M * K, 1)) + self._map_offset) / RAD_PER_TICK),
                        0, MAX_TICK)
        pk = _repeat(p, K)
        frac = np.repeat([g[0] for g in guesses], M * S)[:, None]
        dvm = np.repeat([g[1] for g in guesses], M * S)[:, None]
        qh = hq[0] - pk.offset
        vh = np.tile(np.array([_initial_velocity(hq[:, i], self.period) for i in range(S)]), (M * K, 1))
        qmh, vmh = qh + frac * (pk.play / 2), vh + dvm * (pk.play > 0)
        out = np.empty_like(hq)
        out[0] = hq[0]
        self._run(pk, ticks, qh, vh, qmh, vmh, out)
        sse = ((out - hq) ** 2).sum(axis=(0, 2)).reshape(K, M * S)
        # a history that does not tell (a still link) keeps the guess nearest the gravity side
        prior = np.abs(qmh - qh - np.tile(resting - q, (K, 1))).sum(axis=1).reshape(K, M * S)
        tied = sse <= sse.min(axis=0) * (1 + 1e-6) + 1e-12
        best = np.where(tied, prior, np.inf).argmin(axis=0) * (M * S) + np.arange(M * S)
        # the whole leg's state from the replay: the loose link is pushed by the others
        has = np.tile(lengths >= MIN_HISTORY, M)[:, None] & play.any(axis=1, keepdims=True)
        cell = RAD_PER_TICK / 2  # the link is where its row-0 reading says, within the rounding
        q_fit = np.clip(qh[best], q - cell, q + cell)
        rel = np.clip(qmh[best] - qh[best], -half, half)
        return (np.where(has, q_fit, q), np.where(has, vh[best], v),
                np.where(has, q_fit + rel, resting), np.where(has, vmh[best], v))

    @staticmethod
    def _mass_terms(p: _Folded, q, v):
        """LegDynamics.terms at link angles q, speeds v, with the thin-rod inertia of each link
        about its centre (the rods form, with the folded inertias)."""
        c, f, t = q
        vc, vf, vt = v
        i_c, i_f, i_t = p.inertia
        dcc, dff, dft, dtt, hc, hf, ht, gf, gt = p.leg.terms(q, v, _ARRAY)
        sf, cf = np.sin(f), np.cos(f)
        ss, cs = np.sin(f + t), np.cos(f + t)
        vc2 = vc * vc
        return (dcc + i_c + i_f * cf * cf + i_t * ss * ss, dff + i_f + i_t, dft + i_t, dtt + i_t,
                hc - 2 * i_f * sf * cf * vf * vc + 2 * i_t * cs * ss * (vf + vt) * vc,
                hf + i_f * vc2 * sf * cf - i_t * vc2 * cs * ss,
                ht - i_t * vc2 * cs * ss, gf, gt)

    def _run(self, p: _Folded, goal_ticks, q, v, qm, vm, out) -> None:
        n_max, S, _ = goal_ticks.shape
        has_play = p.play > 0
        any_play = bool(has_play.any())
        substeps = self.substeps
        if any_play and self.coupled:
            substeps = max(substeps, PLAY_SUBSTEPS)
        dt = self.period / substeps
        fr = self._friction_law(dt)
        jr = self._armature
        sign = self._sign
        bias = CENTER_TICK + 0.5 + sign * (self._map_offset + p.offset) / RAD_PER_TICK
        gain_tick = sign / RAD_PER_TICK
        lut, lut0 = self._lut, MAX_TICK
        half = p.play / 2
        # joint coupled to its motor: friction and damping of gear and effect act together;
        # with play the link side keeps only the positive extras (negative ones act on the
        # motor, as in the world)
        fric_rigid = np.maximum(p.friction + p.extra_friction, 0.0)
        damp_rigid = p.damping + p.extra_damping
        fric_link = np.maximum(p.extra_friction, 0.0)
        damp_link = np.maximum(p.extra_damping, 0.0)
        fric_motor = np.maximum(p.friction + np.minimum(p.extra_friction, 0.0), 0.0)
        damp_motor = p.damping + np.minimum(p.extra_damping, 0.0)
        drive, brake, cap = p.drive, p.brake, p.cap
        capped = bool(np.isfinite(cap).any())
        spring_k, spring_m = p.spring_k, p.spring_moment
        delay = np.rint(p.delay_steps * (substeps / self.substeps)).astype(np.int64)  # (R,) physics steps
        same_delay = bool((delay == delay[0]).all())
        rows = np.arange(S)
        rigid0 = ~has_play

        def velocity_step(rigid, tau, v0, dm):
            """Link velocities after dt; `rigid` joints carry their rotor (no play open)."""
            dcc, dff, dft, dtt, hc, hf, ht, gf, gt = dm
            arm = np.where(rigid, jr, 0.0)
            fric = np.where(rigid, fric_rigid, fric_link)
            damp = np.where(rigid, damp_rigid, damp_link)
            link_tau = np.where(rigid, tau, 0.0) - damp * v0 - (spring_k * q - spring_m)
            rc = link_tau[:, 0] - hc
            rf = link_tau[:, 1] - hf - gf
            rt = link_tau[:, 2] - ht - gt
            mcc, mff, mtt = dcc + arm[:, 0], dff + arm[:, 1], dtt + arm[:, 2]
            det = mff * mtt - dft * dft
            vn = np.empty_like(v0)
            vn[:, 0] = fr(v0[:, 0], v0[:, 0] + dt * rc / mcc, fric[:, 0] * dt / mcc)
            vn[:, 1] = fr(v0[:, 1], v0[:, 1] + dt * (mtt * rf - dft * rt) / det, fric[:, 1] * dt / mff)
            vn[:, 2] = fr(v0[:, 2], v0[:, 2] + dt * (mff * rt - dft * rf) / det, fric[:, 2] * dt / mtt)
            return vn

        # With play, friction and teeth are solved together (coupled_step). Constraints: per
        # joint j, friction on the link ("L", j), on the motor ("M", j), the tooth ("T", j) on
        # the distance half - |link - motor|. Only those some row can use are kept.
        fric_l = np.where(rigid0, fric_rigid, fric_link)
        fric_m = np.where(has_play, fric_motor, 0.0)
        damp_l = np.where(rigid0, damp_rigid, damp_link)
        cons = [("L", j) for j in range(3) if (fric_l[:, j] > 0).any()] \
            + [("M", j) for j in range(3) if (fric_m[:, j] > 0).any()] + [("T", j) for j in range(3) if has_play[:, j].any()]
        arm = np.where(rigid0, jr, 0.0)
        im = 1.0 / jr
        if any_play:
            # MuJoCo regularises each constraint with its inverse inertia at qpos0 (all joints 0)
            z = np.zeros(S)
            dcc0, dff0, dft0, dtt0, *_ = self._mass_terms(p, (z, z, z), (z, z, z))
            ml0 = _link_inverse(dcc0 + arm[:, 0], dff0 + arm[:, 1], dft0, dtt0 + arm[:, 2])
            a0diag = {c: _cons_inverse_inertia(c, c, ml0, im, 1.0, 1.0) for c in cons}
            couplings = [[k for k, ck in enumerate(cons) if k != i and _coupled(ci, ck)] for i, ci in enumerate(cons)]

        def coupled_step(tau, dm):
            """One step of links and motors with friction and teeth solved together, as the
            world's solver does: a friction or tooth force on one joint also moves the others
            through the links' mass matrix (a free tibia link hanging on a femur that its gear
            friction brakes is pushed by that friction); damping implicit (MuJoCo's Euler)."""
            dcc, dff, dft, dtt, hc, hf, ht, gf, gt = dm
            r = q - qm
            slip = np.where(has_play, PLAY_DAMPING * (v - vm), 0.0)  # the world's damping in the play
            link_tau = np.where(rigid0, tau, 0.0) - damp_l * v - slip - (spring_k * q - spring_m)
            force_l = [link_tau[:, 0] - hc, link_tau[:, 1] - hf - gf, link_tau[:, 2] - ht - gt]
            force_m = tau - damp_motor * vm + slip
            mcc, mff, mtt = dcc + arm[:, 0], dff + arm[:, 1], dtt + arm[:, 2]
            ml = _link_inverse(mcc, mff, dft, mtt)
            a0l = [ml[0, 0] * force_l[0], ml[1, 1] * force_l[1] + ml[1, 2] * force_l[2],
                   ml[1, 2] * force_l[1] + ml[2, 2] * force_l[2]]
            a0m = force_m * im
            sv = -np.where(r >= 0, 1.0, -1.0)  # tooth direction: the distance grows with sv (link - motor)
            pen = np.abs(r) - half
            touch = has_play & (pen > 0)
            x = np.clip(pen / TOOTH_IMP[2], 0.0, 1.0)
            imp_t = TOOTH_IMP[0] + (TOOTH_IMP[1] - TOOTH_IMP[0]) * np.where(x < 0.5, 2 * x * x, 1 - 2 * (1 - x) ** 2)
            b, lo, hi, diag = [], [], [], []
            for kind, j in cons:  # reference minus unconstrained acceleration, bounds, A + R
                if kind == "L":
                    b.append(-SOFT_B * v[:, j] - a0l[j])
                    lo.append(-fric_l[:, j]), hi.append(fric_l[:, j])
                    imp = SOFT_IMPEDANCE
                elif kind == "M":
                    b.append(-SOFT_B * vm[:, j] - a0m[:, j])
                    lo.append(-fric_m[:, j]), hi.append(fric_m[:, j])
                    imp = SOFT_IMPEDANCE
                else:
                    jv, ja = sv[:, j] * (v[:, j] - vm[:, j]), sv[:, j] * (a0l[j] - a0m[:, j])
                    b.append(-TOOTH_B * jv + TOOTH_K * imp_t[:, j] * pen[:, j] - ja)
                    lo.append(0.0), hi.append(np.where(touch[:, j], np.inf, 0.0))
                    imp = imp_t[:, j]
                diag.append(_cons_inverse_inertia((kind, j), (kind, j), ml, im, sv[:, j], sv[:, j])
                            + (1.0 - imp) / imp * a0diag[(kind, j)])
            pairs = [[(k, _cons_inverse_inertia(cons[i], cons[k], ml, im, sv[:, cons[i][1]], sv[:, cons[k][1]]))
                      for k in ks] for i, ks in enumerate(couplings)]
            f = [np.zeros(S) for _ in cons]
            for sweep in range(SOLVER_SWEEPS if len(cons) > 1 else 1):  # projected Gauss-Seidel
                for i in range(len(cons)):
                    g = b[i]
                    for k, a_ik in pairs[i]:
                        g = g - a_ik * f[k]
                    f[i] = np.minimum(np.maximum(g / diag[i], lo[i]), hi[i])
            gl, gm = list(force_l), force_m.copy()  # smooth + constraint forces
            for (kind, j), fk in zip(cons, f):
                if kind == "L":
                    gl[j] = gl[j] + fk
                elif kind == "M":
                    gm[:, j] += fk
                else:
                    gl[j] = gl[j] + sv[:, j] * fk
                    gm[:, j] -= sv[:, j] * fk
            # implicit damping: (M + dt D) a = forces
            v[:, 0] += dt * gl[0] / (mcc + dt * damp_l[:, 0])
            mi = _link_inverse(mcc, mff + dt * damp_l[:, 1], dft, mtt + dt * damp_l[:, 2])
            v[:, 1] += dt * (mi[1, 1] * gl[1] + mi[1, 2] * gl[2])
            v[:, 2] += dt * (mi[1, 2] * gl[1] + mi[2, 2] * gl[2])
            vm[:] = np.where(has_play, vm + dt * gm / (jr + dt * damp_motor), v)
            q[:] += dt * v
            qm[:] = np.where(has_play, qm + dt * vm, q)

        for k in range(1, n_max):
            for sub in range(substeps):
                step = (k - 1) * substeps + sub
                if same_delay:
                    goal = goal_ticks[max(step - int(delay[0]), 0) // substeps]
                else:
                    goal = goal_ticks[np.maximum(step - delay, 0) // substeps, rows]
                # servo: potentiometer on the output (link) shaft, integer error, compliance curve
                pos = np.clip(np.floor(q * gain_tick + bias), 0, MAX_TICK)
                err = (goal - pos).astype(np.int64) + lut0
                tau = sign * drive * lut[err] - brake * (np.where(has_play, vm, v) if any_play else v)
                if capped:
                    tau = np.clip(tau, -cap, cap)
                dm = self._mass_terms(p, (q[:, 0], q[:, 1], q[:, 2]), (v[:, 0], v[:, 1], v[:, 2]))
                if not any_play:
                    v[:] = velocity_step(rigid0, tau, v, dm)
                    q += dt * v
                    continue
                # play: motor and link move apart until a tooth closes the play; the soft
                # tooth pushes them back as the world's joint limit does; the rigid one
                # (soft_tooth False) makes the pair one body for the step, momentum kept
                if self.coupled:
                    coupled_step(tau, dm)
                    continue
                vn = velocity_step(rigid0, tau, v, dm)
                vmn = fr(vm, vm + dt * (tau - damp_motor * vm) / jr, fric_motor * dt / jr)
                if self.soft_tooth:
                    vn, vmn = _soft_tooth(q - qm, v, vm, vn, vmn, half, has_play, jr,
                                          np.column_stack([dm[0], dm[1], dm[3]]), dt)
                    q += dt * vn
                    qm += dt * vmn
                    vm[:] = vmn
                    v[:] = vn
                    continue
                d = (q + dt * vn) - (qm + dt * vmn)
                over = has_play & (np.abs(d) > half)
                if over.any():
                    ilink = np.column_stack([dm[0], dm[1], dm[3]])
                    v0 = np.where(over, (jr * vm + ilink * v) / (jr + ilink), v)
                    vn = velocity_step(~has_play | over, tau, v0, dm)
                    q += dt * vn
                    qm[:] = np.where(over, q - np.clip(d, -half, half), qm + dt * vmn)
                    vm[:] = np.where(over, vn, vmn)
                else:
                    q += dt * vn
                    qm += dt * vmn
                    vm[:] = vmn
                v[:] = vn
            out[k] = q + p.offset


def _link_inverse(mcc, mff, dft, mtt) -> dict:
    """Inverse of the links' mass matrix (the coxa is decoupled from femur and tibia on the
    block), as {(i, k): entry} for the non-zero entries."""
    det = mff * mtt - dft * dft
    return {(0, 0): 1.0 / mcc, (1, 1): mtt / det, (2, 2): mff / det, (1, 2): -dft / det, (2, 1): -dft / det}


def _cons_dofs(c, s):
    """A constraint's Jacobian as (dof kind, joint, coefficient): link friction on the link,
    motor friction on the motor, the tooth on s * (link - motor)."""
    kind, j = c
    if kind == "L":
        return (("l", j, 1.0),)
    if kind == "M":
        return (("m", j, 1.0),)
    return (("l", j, s), ("m", j, -s))


def _inverse_entry(a, b, ml, im):
    """Entry of the inverse mass matrix of links and motors between dofs a and b, or None."""
    if a[0] == b[0] == "l":
        return ml.get((a[1], b[1]))
    if a[0] == b[0] == "m" and a[1] == b[1]:
        return im
    return None


def _cons_inverse_inertia(ci, ck, ml, im, si, sk):
    """J_i M^-1 J_k^T between two constraints (MuJoCo's A)."""
    total = 0.0
    for a in _cons_dofs(ci, si):
        for b in _cons_dofs(ck, sk):
            e = _inverse_entry(a, b, ml, im)
            if e is not None:
                total = total + a[2] * b[2] * e
    return total


def _coupled(ci, ck) -> bool:
    """Whether two constraints share inertia (a non-zero A entry)."""
    ml = _link_inverse(1.0, 1.0, 0.0, 1.0)
    return any(_inverse_entry(a, b, ml, 1.0) is not None for a in _cons_dofs(ci, 1.0) for b in _cons_dofs(ck, 1.0))


def _stack(folds: list[_Folded], S: int) -> _Folded:
    """Per-set folded parameters as per-row arrays (rows: set-major, then segment)."""
    rep = lambda x: np.repeat(np.asarray(x, dtype=float)[None], S, axis=0).reshape(S, -1)  # noqa: E731
    col = lambda get: np.concatenate([rep(get(f)) for f in folds])  # noqa: E731
    leg0 = folds[0].leg
    mass = tuple(col(lambda f, j=j: f.leg.mass[j])[:, 0] for j in range(3))
    com = tuple(col(lambda f, j=j: f.leg.com[j])[:, 0] for j in range(3))
    leg = LegDynamics(leg0.a_c, leg0.a_f, leg0.a_t, com, mass, False, leg0.g)
    return _Folded(
        leg, tuple(col(lambda f, j=j: f.inertia[j])[:, 0] for j in range(3)),
        col(lambda f: f.drive), col(lambda f: f.brake), col(lambda f: f.cap),
        col(lambda f: f.damping), col(lambda f: f.friction),
        col(lambda f: f.extra_damping), col(lambda f: f.extra_friction),
        col(lambda f: f.spring_k), col(lambda f: f.spring_moment),
        col(lambda f: f.play), col(lambda f: f.offset),
        col(lambda f: f.delay_steps)[:, 0].astype(np.int64),
    )


def _repeat(p: _Folded, k: int) -> _Folded:
    """The per-row parameters of `p` repeated k times (rows: copy-major)."""
    def t(x):
        return np.concatenate([x] * k)

    leg = LegDynamics(p.leg.a_c, p.leg.a_f, p.leg.a_t, tuple(t(c) for c in p.leg.com),
                      tuple(t(m) for m in p.leg.mass), False, p.leg.g)
    return _Folded(leg, tuple(t(i) for i in p.inertia), t(p.drive), t(p.brake), t(p.cap), t(p.damping),
                   t(p.friction), t(p.extra_damping), t(p.extra_friction), t(p.spring_k), t(p.spring_moment),
                   t(p.play), t(p.offset), t(p.delay_steps))


def _initial_velocity(meas: np.ndarray, period: float, window: int = 4) -> np.ndarray:
    """Velocity at row 0 from the quantised measurements: slope of a line through the first
    `window` rows (a two-point difference of 10-bit ticks is too noisy)."""
    w = min(window, len(meas))
    if w < 2:
        return np.zeros(meas.shape[1])
    t = np.arange(w) * period
    t = t - t.mean()
    return (t[:, None] * (meas[:w] - meas[:w].mean(axis=0))).sum(axis=0) / (t * t).sum()
