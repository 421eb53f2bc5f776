"""The SCARAB leg on its block as a fast numpy plant for the gap diagnosis (`--plant leg`).

`LegPlant` implements `lab.gap.plant.Plant`: the same physics as the MuJoCo world (the leg's
`LegDynamics`, each joint's servo with rotor inertia, gear damping and friction, the AX-12
firmware's compliance curve at 1 kHz, the DC motor line), written for one leg and vectorised over
the replay segments and effect sets, so a replay of a whole log costs as many numpy steps as one
segment has physics steps (`lab.gap.leg_physics`). It models the DESIGN 5.3 effects a leg on a
block can show (no coxa payload: gravity does not load that axis) with both offsets, as the
world means them: `offset`, the link sits off its reading (the loop closes on that reading, so
only the gravity load moves), and `reading_offset`, only the reported angle is shifted (the loop
holds the true angle: a constant set-minus-measured bias at rest). With a backlash it fits the
hidden motor state at a segment's start on the log's rows before it (`_start_state`).
`--reference` calibrates a torque scale, gear damping and friction, and a transport delay (M1),
then climbs the reference's ladder of structures (lab/gap/ladder.py `leg_rungs`): the
firmware's compliance curve and the rotor's inertia as fitted, Stribeck and load-dependent gear
friction, its direction asymmetry, and gear play; the winner's structure keys
(STRUCTURE_DEFAULTS) are the nominal leg every effect acts on. Why a numpy plant, and what each modelling choice was measured against: docs/design/gap-leg-plant.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from estimator.dynamic import _ARRAY, LegDynamics
from lab.gap.leg_physics import run, run_guesses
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
EASIER_GEAR = 0.9  # a candidate's negative gear friction or damping: at most this share of the nominal gear's
GUESS_TIE = (1e-6, 1e-12)  # guesses within this (relative, absolute) of the best history match tie
# Structure parameters beyond M1 that a calibration may carry (the reference's ladder,
# lab/gap/ladder.py `leg_rungs`), per servo type (shared by the three joints), at their neutral
# value when absent: Stribeck friction (N*m above the Coulomb level at rest, falling over
# `stribeck_v` rad/s), load-dependent gear friction (N*m per N*m of motor torque; `load_mu_ext`
# per N*m of the links' load on the joint: the direction asymmetry), gear play on every joint
# (rad), the firmware's compliance registers (NaN: the robot description's), and the rotors'
# reflected inertia as a factor on the robot description's (`armature`).
STRUCTURE_DEFAULTS = {"stribeck": 0.0, "stribeck_v": 0.1, "load_mu": 0.0, "load_mu_ext": 0.0, "backlash": 0.0,
                      "compliance_margin": math.nan, "compliance_slope": math.nan, "punch": math.nan,
                      "armature": 1.0}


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
    offset: np.ndarray  # (3,) rad the link sits off its reading (loop and sensor agree: a slipped horn)
    reading_offset: np.ndarray  # (3,) rad added to the reported angle only (the loop holds the true one)
    delay_steps: int
    stribeck: np.ndarray | float = 0.0  # N*m of breakaway friction above the Coulomb level (the gear's)
    stribeck_v: np.ndarray | float = 0.1  # rad/s over which it falls
    load_mu: np.ndarray | float = 0.0  # gear friction per N*m of motor torque
    load_mu_ext: np.ndarray | float = 0.0  # per N*m of the links' load on the joint (BAM's directional term)
    lut_id: np.ndarray | int = 0  # which compliance curve (LegPlant.compliance_lut; 0: the robot's)
    armature: np.ndarray | float = 0.0  # (3,) kg m^2 reflected rotor inertia (LegPlant._fold always sets it)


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
        self.compliance = (int(s.compliance_margin), int(s.compliance_slope), int(s.punch))
        self._lut = self._curve(*self.compliance)
        self._luts = {self.compliance: 0}  # registers -> index into compliance_tables (0: the robot's)
        self.compliance_tables = [self._lut]
        self._flat = self._lut
        self._stall = s.stall_torque * s.supply_voltage / 12.0

    def _curve(self, margin: float, slope: float, punch: float) -> np.ndarray:
        """The firmware's compliance curve for these registers: drive voltage per integer tick
        error (-MAX_TICK..MAX_TICK), the Torque Limit register the robot's."""
        s = self.robot.servo
        e = np.arange(-MAX_TICK, MAX_TICK + 1, dtype=float)
        tl = s.torque_limit / MAX_TICK
        punch = min(punch, s.torque_limit) / MAX_TICK
        excess = np.abs(e) - margin
        ramp = punch + (tl - punch) * np.clip(excess / float(quantize_slope(slope)), 0.0, 1.0)
        return np.where(excess > 0, ramp, 0.0) * np.sign(e) * s.supply_voltage

    def compliance_lut(self, margin: float, slope: float, punch: float) -> int:
        """The index of the compliance curve for these registers (integers: margin 0-254,
        slope 1-254, punch 0-1023, as the firmware takes them), built once."""
        if not all(math.isfinite(x) for x in (margin, slope, punch)):
            raise ValueError(f"compliance registers must be finite, got {margin}, {slope}, {punch}")
        regs = tuple(int(round(x)) for x in (margin, slope, punch))
        if not (0 <= regs[0] <= 254 and 1 <= regs[1] <= 254 and 0 <= regs[2] <= 1023):
            raise ValueError(f"compliance registers out of range: margin {regs[0]}, slope {regs[1]}, punch {regs[2]}")
        if regs not in self._luts:
            self._luts[regs] = len(self.compliance_tables)
            self.compliance_tables.append(self._curve(*regs))
        return self._luts[regs]

    def compliance_flat(self) -> np.ndarray:
        """Every compliance curve built so far, end to end (curve i at i * (2 MAX_TICK + 1))."""
        if len(self._flat) != len(self.compliance_tables) * len(self._lut):
            self._flat = np.concatenate(self.compliance_tables)
        return self._flat

    def structure_rungs(self):
        """The reference's ladder of structures for this plant (lab/gap/ladder.py `leg_rungs`);
        none when `learn_structure` is off (the four M1 numbers calibrated, as before)."""
        if not self.learn_structure:
            return ()
        from lab.gap.ladder import leg_rungs

        return leg_rungs(self)

    learn_structure = True  # the reference's ladder; False: M1 only (torque scale, damping, friction, delay)
    ladder_segments = (32, 64)  # the ladder's fit and held-out segments at most (a leg replay costs ~50x a bench's)
    ladder_m1_nfev = 30  # the base fit converged first (12 evaluations left the torque scale 9 % short on a foreign leg)
    m1_title = "the plant's calibration (torque scale, gear damping and Coulomb friction, transport delay)"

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
        """The candidates. Every point inside their bounds is a physical leg, the bounds
        derived from the robot's own numbers: a payload takes at most 80 % of a link's mass
        away, and a negative extra friction or damping (a gear running easier than the
        reference's) at most EASIER_GEAR of the nominal gear's (and at most 0.05 N*m, 0.15
        N*m*s/rad); the physics also floors every total friction and damping at 0 (a
        calibration lower than nominal), gains, plays, caps and delays are positive."""
        r = self.robot
        s = r.servo
        easier_friction = min(0.05, EASIER_GEAR * s.reflected_friction)
        easier_damping = min(0.15, EASIER_GEAR * s.reflected_damping)
        out = []
        for j, name in enumerate(JOINT_NAMES):
            if name == "coxa":
                continue  # a coxa payload does not show on the block (module doc)
            m = r.links[j].mass
            out.append(EffectSite("payload", name, (ParamSpec("mass", -0.8 * m, 0.3, 0.0, "kg"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("spring", name, (ParamSpec("stiffness", 0.0, 1.0, 0.2, "N*m/rad"),
                                                  ParamSpec("rest", -3.0, 3.0, 0.0, "rad"))))
        for name in JOINT_NAMES:
            out.append(EffectSite("backlash", name, (ParamSpec("play", 0.002, 0.5, 0.05, "rad"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("coulomb_friction", name, (ParamSpec("friction", -easier_friction, 0.5, 0.0, "N*m"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("viscous_friction", name, (ParamSpec("damping", -easier_damping, 1.0, 0.0, "N*m*s/rad"),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("gain", name, (ParamSpec("factor", 0.2, 3.0, 1.0, ""),)))
        for name in JOINT_NAMES:
            out.append(EffectSite("torque_limit", name, (ParamSpec("torque", 0.05, 1.5, 0.5, "N*m"),)))
        out.append(EffectSite("delay", "all", (ParamSpec("delay", 0.0, MAX_DELAY, 0.01, "s"),)))
        for name in JOINT_NAMES:  # the link sits off (a slipped horn): only the gravity load shows it
            out.append(EffectSite("offset", name, (ParamSpec("offset", -0.5, 0.5, 0.0, "rad"),)))
        for name in JOINT_NAMES:  # the reported angle is off, the loop is not: a bias at rest
            out.append(EffectSite("reading_offset", name, (ParamSpec("offset", -0.5, 0.5, 0.0, "rad"),)))
        return tuple(out)

    resolution = RAD_PER_TICK  # the potentiometer's quantum; the diagnosis discounts its noise

    def gravity_load(self, q: np.ndarray) -> np.ndarray:
        """(n, 3) gravity torque on each joint at positions q (N*m), for localisation."""
        *_, gf, gt = self._base_leg.terms(tuple(np.asarray(q, dtype=float).T), (0.0, 0.0, 0.0), _ARRAY)
        return np.column_stack([np.zeros(len(q)), gf, gt])

    def load_reversal(self, segments: Sequence[Segment], joint: str) -> np.ndarray:
        """Per segment, how far the joint's load swings to its smaller side: min(max, -min) of
        the links' gravity and inertia torque on the joint, from the measured motion (5-row
        running mean, then central differences; the history rows give the edges), N*m. It is
        > 0 only where the load changes sign, i.e. where a play there opens: elsewhere the
        link rests on one tooth and a replay does not depend on the play, so only these
        segments can tell one play from another (docs/gap.md, "Backlash")."""
        j = JOINT_NAMES.index(joint)
        out = np.full(len(segments), -np.inf)
        k = np.ones(5) / 5
        for i, s in enumerate(segments):
            h = 0 if s.before_meas is None else len(s.before_meas)
            q = s.meas if not h else np.vstack([s.before_meas, s.meas])
            if len(q) < 5:
                continue
            q = np.column_stack([np.convolve(np.pad(q[:, c], 2, mode="edge"), k, "valid") for c in range(3)])
            qd = np.gradient(q, self.period, axis=0)
            qdd = np.gradient(qd, self.period, axis=0)
            dcc, dff, dft, dtt, hc, hf, ht, gf, gt = self._base_leg.terms(tuple(q.T), tuple(qd.T), _ARRAY, self._rods)
            load = (dcc * qdd[:, 0] + hc, dff * qdd[:, 1] + dft * qdd[:, 2] + hf + gf,
                    dft * qdd[:, 1] + dtt * qdd[:, 2] + ht + gt)[j][h:]
            out[i] = min(load.max(), -load.min())
        return out

    def check_log(self, log) -> list[str]:
        warnings = []
        legs = log.legs() if hasattr(log, "legs") else ()
        if legs and self.leg_name not in legs:
            warnings.append(f"the log is of leg {', '.join(legs)}, the plant models {self.leg_name}")
        return warnings

    # --- folding ------------------------------------------------------------------------------
    def _fold(self, calibration: Mapping[str, float], effects: Effects) -> _Folded:
        cal = {p.name: p.start for p in self.calibration_params()}
        unknown = set(calibration) - set(cal) - set(STRUCTURE_DEFAULTS)
        if unknown:
            raise ValueError(f"unknown calibration parameter(s) {', '.join(sorted(unknown))}")
        cal.update(STRUCTURE_DEFAULTS)
        cal.update({k: float(v) for k, v in calibration.items()})
        for k in ("stribeck", "load_mu", "backlash"):
            if not cal[k] >= 0:
                raise ValueError(f"structure parameter {k} must be >= 0, got {cal[k]:g}")
        if not (cal["armature"] > 0 and math.isfinite(cal["armature"])):
            raise ValueError(f"structure parameter armature (rotor inertia, times the servo's) must be > 0, "
                             f"got {cal['armature']:g}")
        if not cal["stribeck_v"] > 0 or not math.isfinite(cal["load_mu_ext"]):
            raise ValueError(f"structure parameters: stribeck_v must be > 0 and load_mu_ext finite "
                             f"(got {cal['stribeck_v']:g}, {cal['load_mu_ext']:g})")
        regs = [self.compliance[i] if math.isnan(cal[k]) else cal[k]
                for i, k in enumerate(("compliance_margin", "compliance_slope", "punch"))]
        lut_id = 0 if tuple(regs) == self.compliance else self.compliance_lut(*regs)
        mass = list(self._base_leg.mass)
        com = list(self._base_leg.com)
        inertia = list(self._rods)
        gain = np.ones(3)
        cap = np.full(3, np.inf)
        extra_damping, extra_friction = np.zeros(3), np.zeros(3)
        spring_k, spring_moment = np.zeros(3), np.zeros(3)
        play, offset, reading_offset = np.full(3, cal["backlash"]), np.zeros(3), np.zeros(3)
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
            elif e == "reading_offset":
                reading_offset[j] += v[0]
            else:
                raise ValueError(f"the leg plant does not model effect {e!r}")
        b = self._base_leg
        leg = LegDynamics(b.a_c, b.a_f, b.a_t, tuple(com), tuple(mass), False, b.g)
        drive = self._motor.drive_gain * cal["torque_scale"] * gain
        return _Folded(leg, tuple(inertia), drive, drive * self._motor.back_emf, cap, cal["damping"],
                       cal["friction"], extra_damping, extra_friction, spring_k, spring_moment, play, offset,
                       reading_offset, int(round(min(max(delay, 0.0), 2 * MAX_DELAY) / (self.period / self.substeps))),
                       cal["stribeck"], cal["stribeck_v"], cal["load_mu"], cal["load_mu_ext"], lut_id,
                       np.full(3, self._armature * cal["armature"]))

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
        Sets run in one pass per number of joints with a backlash: those with play need 1 ms
        steps, the coupled constraint solve and the start-state fit, the others do not. A
        set's replay does not depend on which others share its pass."""
        if not segments or not pairs:
            return [[] for _ in pairs]
        for s in segments:
            if s.set.ndim != 2 or s.set.shape[1] != 3 or s.meas.shape != s.set.shape or len(s) < 2:
                raise ValueError("leg plant segments must be (n >= 2, 3) set and meas arrays")
        folds = [self._fold(c, e) for c, e in pairs]
        passes: dict[int, list[int]] = {}
        for i, f in enumerate(folds):
            passes.setdefault(int((f.play > 0).sum()), []).append(i)
        out: list = [None] * len(pairs)
        for loose in sorted(passes):
            group = passes[loose]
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
        q = out[0] - p.offset - p.reading_offset  # link angles
        v = np.tile(vel0, (M, 1))
        q, v, qm, vm = self._start_state(p, q, v, segments, M)
        run(self, p, goal_ticks, q, v, qm, vm, out)  # reports link + offset: what the loop reads
        if p.reading_offset.any():
            out[1:] += p.reading_offset  # what the host reads
        return [[out[:n, m * S + i].copy() for i, n in enumerate(lengths)] for m in range(M)]

    soft_friction = True  # MuJoCo's soft frictionloss (as the world); False: hard stick-slip
    soft_tooth = True  # backlash teeth as the world's soft joint limit; False: inelastic, rigid
    coupled = True  # with play: friction and teeth solved together (LegSteps.coupled_step); False: one by one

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
        vh = np.tile(np.array([_initial_velocity(hq[:, i], self.period) for i in range(S)]), (M * K, 1))
        hq = np.tile(hq, (1, M * K, 1))  # rows: guess-major, then set, then segment
        pk = _repeat(p, K)
        if pk.reading_offset.any():
            hq -= pk.reading_offset  # the history as the loop read it (what `run` reports)
        ticks = np.clip(np.rint(CENTER_TICK + self._sign * (np.tile(hg, (1, M * K, 1)) + self._map_offset) / RAD_PER_TICK),
                        0, MAX_TICK)
        frac = np.repeat([g[0] for g in guesses], M * S)[:, None]
        dvm = np.repeat([g[1] for g in guesses], M * S)[:, None]
        qh = hq[0] - pk.offset
        qmh, vmh = qh + frac * (pk.play / 2), vh + dvm * (pk.play > 0)
        out = np.empty_like(hq)
        out[0] = hq[0]
        # guesses far from the best stop early (their sse is then +inf; they are not tied)
        run_guesses(self, pk, ticks, qh, vh, qmh, vmh, out, hq, M * S, GUESS_TIE)
        sse = ((out - hq) ** 2).sum(axis=(0, 2)).reshape(K, M * S)
        # a history that does not tell (a still link) keeps the guess nearest the gravity side
        prior = np.abs(qmh - qh - np.tile(resting - q, (K, 1))).sum(axis=1).reshape(K, M * S)
        tied = sse <= sse.min(axis=0) * (1 + GUESS_TIE[0]) + GUESS_TIE[1]
        best = np.where(tied, prior, np.inf).argmin(axis=0) * (M * S) + np.arange(M * S)
        # the whole leg's state from the replay: the loose link is pushed by the others
        has = np.tile(lengths >= MIN_HISTORY, M)[:, None] & play.any(axis=1, keepdims=True)
        cell = RAD_PER_TICK / 2  # the link is where its row-0 reading says, within the rounding
        q_fit = np.clip(qh[best], q - cell, q + cell)
        rel = np.clip(qmh[best] - qh[best], -half, half)
        return (np.where(has, q_fit, q), np.where(has, vh[best], v),
                np.where(has, q_fit + rel, resting), np.where(has, vmh[best], v))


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
        col(lambda f: f.play), col(lambda f: f.offset), col(lambda f: f.reading_offset),
        col(lambda f: f.delay_steps)[:, 0].astype(np.int64),
        col(lambda f: f.stribeck), col(lambda f: f.stribeck_v), col(lambda f: f.load_mu),
        col(lambda f: f.load_mu_ext), col(lambda f: f.lut_id)[:, 0].astype(np.int64), col(lambda f: f.armature),
    )


def _repeat(p: _Folded, k: int) -> _Folded:
    """The per-row parameters of `p` repeated k times (rows: copy-major)."""
    def t(x):
        return np.concatenate([x] * k)

    leg = LegDynamics(p.leg.a_c, p.leg.a_f, p.leg.a_t, tuple(t(c) for c in p.leg.com),
                      tuple(t(m) for m in p.leg.mass), False, p.leg.g)
    return _Folded(leg, tuple(t(i) for i in p.inertia), t(p.drive), t(p.brake), t(p.cap), t(p.damping),
                   t(p.friction), t(p.extra_damping), t(p.extra_friction), t(p.spring_k), t(p.spring_moment),
                   t(p.play), t(p.offset), t(p.reading_offset), t(p.delay_steps), t(p.stribeck), t(p.stribeck_v),
                   t(p.load_mu), t(p.load_mu_ext), t(p.lut_id), t(p.armature))


def _initial_velocity(meas: np.ndarray, period: float, window: int = 4) -> np.ndarray:
    """Velocity at row 0 from the quantised measurements: slope of a line through the first
    `window` rows (a two-point difference of 10-bit ticks is too noisy)."""
    w = min(window, len(meas))
    if w < 2:
        return np.zeros(meas.shape[1])
    t = np.arange(w) * period
    t = t - t.mean()
    return (t[:, None] * (meas[:w] - meas[:w].mean(axis=0))).sum(axis=0) / (t * t).sum()
