"""The analytic leg model of Faigl & Cizek (seed eqs. 5-9, Tables 1-2) as a contact estimator.

Leg D(q) qdd + C(q, qd) qd + G(q) = tau (seed eq. 7, three point-mass links, optionally thin
rods) driven by the seed's DC actuator with a P controller (eqs. 8-9), parameters from the
robot description; semi-implicit Euler at 1 kHz, 10 steps per 10 ms tick with the goal held.
Frames and signs: DESIGN section 4 (leg frame z up, gravity along -z, body assumed level).
Contact when |q_est - q_real| > eps_j on a checked joint (seed eqs. 5-6). The state is reset at
swing start from the measurement with zero velocity and then runs free on the goals only, so
a blocked joint keeps its error.

Equations, defaults and the decision's derivation: docs/design/dynamic-model.md.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from estimator import model_store
from gait.contact import Estimate
from gait.robot import JOINT_NAMES, Robot, load_robot
from hal.ax12 import RAD_PER_TICK, quantize_slope

G = 9.81
DATASHEET_VOLTAGE = 12.0  # V at which Servo.stall_torque is specified (reference 2.4)
DT = 0.01  # s, controller tick
SUBSTEPS = 10  # 1 kHz servo controller
# rad per joint: hand-set like the seed's eps (`fit_dynamic` derives one from data). Emulated
# walks with the default robot (compliance slope 32; 6 walks of 0.3-0.4 m over flat, rough and
# steps terrain in tripod, wave and pentapod), touchdowns detected within 3 ticks / late /
# premature stops: 0.015 153/0/51, 0.02 209/0/0, 0.025 206/3/0 (late by at most 8 ticks),
# 0.03 167/45/0. 0.025 keeps a distance from the premature edge a real leg will need.
DEFAULT_MARGIN = 0.025
KIND = "dynamic"

def firmware_slope(register: int) -> int:
    """The slope the AX-12A firmware applies for a Compliance Slope register value."""
    if not 0 <= register <= 254:
        raise ValueError(f"compliance slope {register} outside 0..254")
    return int(quantize_slope(register))


# --- scalar and array arithmetic with one implementation -------------------------------------

_SCALAR = SimpleNamespace(
    cos=math.cos, sin=math.sin,
    clip=lambda x, lo, hi: lo if x < lo else hi if x > hi else x,
    stick=lambda v, d: 0.0 if abs(v) <= d else v - math.copysign(d, v),
)
_ARRAY = SimpleNamespace(
    cos=np.cos, sin=np.sin, clip=np.clip,
    stick=lambda v, d: np.where(np.abs(v) <= d, 0.0, v - np.copysign(d, v)),
)


# --- the leg -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LegDynamics:
    """Seed Table 1 link parameters: lengths, centres of mass, masses (coxa, femur, tibia)."""

    a_c: float
    a_f: float
    a_t: float
    com: tuple[float, float, float]
    mass: tuple[float, float, float]
    rods: bool = False
    g: float = G

    @classmethod
    def from_robot(cls, robot: Robot, rods: bool = False, g: float = G) -> "LegDynamics":
        links = robot.links
        return cls(robot.coxa.length, robot.femur.length, robot.tibia.length,
                   tuple(l.com for l in links), tuple(l.mass for l in links), rods, g)

    def constants(self, inertia=None) -> tuple:
        """What `terms` computes from the leg and `inertia` alone, for states that share them
        (`terms(..., constants=)`): (mc acc^2, -acf, g mt, the links' own inertia or None,
        2 i_f, 2 i_t)."""
        (mc, mf, mt), (acc, acf, act) = self.mass, self.com
        if inertia is None and self.rods:
            inertia = (mc * self.a_c**2 / 12, mf * self.a_f * self.a_f / 12, mt * self.a_t**2 / 12)
        twice = (None, None) if inertia is None else (2 * inertia[1], 2 * inertia[2])
        return (mc * acc * acc, -acf, self.g * mt, inertia) + twice

    def terms(self, q, qd, m=_SCALAR, inertia=None, constants=None):
        """(Dcc, Dff, Dft, Dtt, hc, hf, ht, Gf, Gt): the non-zero entries of D(q), of the
        centrifugal/Coriolis torques h = C(q, qd) qd and of G(q). Scalars or arrays.

        `inertia` (i_c, i_f, i_t) adds each link's own inertia about its centre (a rod whose
        mass a payload changed, say); without it the links are thin rods of their mass and
        length when `rods` is set, else point masses. `constants`: `self.constants(inertia)`,
        made once for many calls (then `inertia` is not read). Each subexpression is computed
        once, and sin/cos of the femur and tibia angles serve both the points and the rods."""
        c, f, t = q
        vc, vf, vt = qd
        (_, mf, mt), (_, acf, act) = self.mass, self.com
        a_c, af, g = self.a_c, self.a_f, self.g
        dcc0, neg_acf, g_mt, inertia, two_if, two_it = self.constants(inertia) if constants is None else constants
        sf, cf = m.sin(f), m.cos(f)
        s_ = f + t
        ss, cs = m.sin(s_), m.cos(s_)
        vc2 = vc * vc
        # femur centre: rho = a_c + acf cf, z = acf sf; by f: (r2f, z2f), twice: (-z2f, r2f)
        z2f = acf * cf
        r2f = neg_acf * sf
        rho2 = a_c + z2f
        # tibia centre: rho = a_c + af cf + act ss, z = af sf - act cs; by t: (r3t, z3t),
        # twice by t or by f and t: (-z3t, r3t); by f: (r3f, z3f), twice: (r3ff, r3f)
        afc = af * cf
        r3t, z3t = act * cs, act * ss
        rho3 = a_c + afc + z3t
        r3f, z3f = -af * sf + r3t, afc + z3t
        r3ff = -afc - z3t

        mf_rho2, mt_rho3 = mf * rho2, mt * rho3
        dcc = dcc0 + mf_rho2 * rho2 + mt_rho3 * rho3
        dff = mf * (r2f * r2f + z2f * z2f) + mt * (r3f * r3f + z3f * z3f)
        dft = mt * (r3f * r3t + z3f * z3t)
        dtt = mt * (r3t * r3t + z3t * z3t)
        # velocity-product accelerations of the centres (second derivatives times qd qd)
        r2f_vf, r3f_vf, r3t_vt = r2f * vf, r3f * vf, r3t * vt
        r2v, z2v = -z2f * vf * vf, r2f_vf * vf
        r3v = r3ff * vf * vf - 2 * z3t * vf * vt - z3t * vt * vt  # the second derivatives by t: -z3t
        z3v = r3f_vf * vf + 2 * r3t * vf * vt + r3t_vt * vt
        hc = 2 * vc * (mf_rho2 * r2f_vf + mt_rho3 * (r3f_vf + r3t_vt))
        a2 = r2v - rho2 * vc2  # radial acceleration of the femur centre (velocity part)
        a3 = r3v - rho3 * vc2
        hf = mf * (a2 * r2f + z2v * z2f) + mt * (a3 * r3f + z3v * z3f)
        ht = mt * (a3 * r3t + z3v * z3t)
        gf = g * (mf * z2f + mt * z3f)
        gt = g_mt * z3t
        if inertia is not None:
            # rods about their centres: KE = 1/2 I0 (phi_dot^2 + vc^2 cos^2 phi), phi the
            # link's elevation (femur: f; tibia: f + t - pi/2, so cos phi = ss, sin phi = -cs)
            i_c, i_f, i_t = inertia
            dcc = dcc + i_c + i_f * cf * cf + i_t * ss * ss
            dff = dff + i_f + i_t
            dft = dft + i_t
            dtt = dtt + i_t
            tibia_c = i_t * vc2 * cs * ss
            hc = hc - two_if * sf * cf * vf * vc + two_it * cs * ss * (vf + vt) * vc
            hf = hf + i_f * vc2 * sf * cf - tibia_c
            ht = ht - tibia_c
        return dcc, dff, dft, dtt, hc, hf, ht, gf, gt

    def inverse(self, q, qd, qdd) -> np.ndarray:
        """Joint torques (3,) of eq. 7 for a motion q, qd, qdd (the inverse dynamics)."""
        dcc, dff, dft, dtt, hc, hf, ht, gf, gt = self.terms(tuple(q), tuple(qd))
        return np.array([
            dcc * qdd[0] + hc,
            dff * qdd[1] + dft * qdd[2] + hf + gf,
            dft * qdd[1] + dtt * qdd[2] + ht + gt,
        ])


# --- the servo ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ServoParams:
    """The AX-12 actuator of eq. 8 at the output shaft, and its P controller (eq. 9)."""

    inertia: float  # J N^2, kg m^2
    damping: float  # B N^2, N m s/rad
    friction: float  # F N, N m
    volt_to_torque: float  # k_v = N K / R_a, N m / V
    kp: float  # V/rad
    supply_voltage: float  # V
    back_emf: float = 0.0  # V s/rad; 0 = the seed's eq. 8, whose B stands for all damping

    @classmethod
    def from_robot(cls, robot: Robot, *, kp: float | None = None, supply_voltage: float | None = None,
                   winding_resistance: float | None = None, back_emf: float = 0.0) -> "ServoParams":
        s = robot.servo
        vs = s.supply_voltage if supply_voltage is None else supply_voltage
        ra = (s.gear_ratio * s.torque_constant * DATASHEET_VOLTAGE / s.stall_torque
              if winding_resistance is None else winding_resistance)
        if kp is None:
            kp = vs / (firmware_slope(s.compliance_slope) * RAD_PER_TICK)
        p = cls(s.reflected_inertia, s.reflected_damping, s.reflected_friction,
                s.gear_ratio * s.torque_constant / ra, float(kp), float(vs), float(back_emf))
        p.validate()
        return p

    def validate(self) -> None:
        for name, v in asdict(self).items():
            if not (math.isfinite(v) and (v > 0 or (v == 0 and name in ("damping", "friction", "back_emf")))):
                raise ValueError(f"servo parameter {name} = {v!r} must be a positive number")


# --- simulation ----------------------------------------------------------------------------------


def _advance(leg: LegDynamics, p: ServoParams, q, qd, u, substeps: int, dt: float, m):
    """Integrate leg + servos over `substeps` steps of `dt` with the goal u held."""
    c, f, t = q
    vc, vf, vt = qd
    uc, uf, ut = u
    kv, kp, vs, jr, b = p.volt_to_torque, p.kp, p.supply_voltage, p.inertia, p.damping
    kvke, fdt = kv * p.back_emf, p.friction * dt
    clip, stick, terms, constants = m.clip, m.stick, leg.terms, leg.constants()
    for _ in range(substeps):
        dcc, dff, dft, dtt, hc, hf, ht, gf, gt = terms((c, f, t), (vc, vf, vt), m, constants=constants)
        rc = kv * clip(kp * (uc - c), -vs, vs) - (b + kvke) * vc - hc
        rf = kv * clip(kp * (uf - f), -vs, vs) - (b + kvke) * vf - hf - gf
        rt = kv * clip(kp * (ut - t), -vs, vs) - (b + kvke) * vt - ht - gt
        mcc, mff, mtt = dcc + jr, dff + jr, dtt + jr
        det = mff * mtt - dft * dft
        vc = stick(vc + dt * rc / mcc, fdt / mcc)
        vf = stick(vf + dt * (mtt * rf - dft * rt) / det, fdt / mff)
        vt = stick(vt + dt * (mff * rt - dft * rf) / det, fdt / mtt)
        c, f, t = c + dt * vc, f + dt * vf, t + dt * vt
    return (c, f, t), (vc, vf, vt)


@dataclass(eq=False)
class DynamicModel:
    """Leg + servo model stepped per 10 ms tick; the offline face of the analytic estimator."""

    leg_dynamics: LegDynamics
    servo: ServoParams
    margins: np.ndarray = field(default_factory=lambda: np.full(3, DEFAULT_MARGIN))
    leg: str | None = None
    data_sha256: str | None = None
    training: dict = field(default_factory=dict)
    dt: float = DT
    substeps: int = SUBSTEPS
    kind: str = KIND
    history: int = 1
    joints: tuple[str, ...] = JOINT_NAMES

    @classmethod
    def from_robot(cls, robot: Robot | None = None, *, rods: bool = False, margins=None, **servo) -> "DynamicModel":
        robot = robot or load_robot()
        m = np.full(3, DEFAULT_MARGIN) if margins is None else np.asarray(margins, dtype=float)
        return cls(LegDynamics.from_robot(robot, rods), ServoParams.from_robot(robot, **servo), m)

    def step(self, q, qd, u) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """One tick from state (q, qd) with goal u in force: the scalar fast path."""
        return _advance(self.leg_dynamics, self.servo, tuple(map(float, q)), tuple(map(float, qd)),
                        tuple(map(float, u)), self.substeps, self.dt / self.substeps, _SCALAR)

    def step_batch(self, q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One tick for M independent states at once: (M, 3) arrays."""
        qn, qdn = _advance(self.leg_dynamics, self.servo, tuple(q.T), tuple(qd.T), tuple(u.T),
                           self.substeps, self.dt / self.substeps, _ARRAY)
        return np.column_stack(qn), np.column_stack(qdn)

    def _velocity(self, meas: np.ndarray, k: int) -> np.ndarray:
        return (meas[k] - meas[k - 1]) / self.dt if k >= 1 else np.zeros(meas.shape[1])

    def predict_segment(self, goals: np.ndarray, meas: np.ndarray, mode: str = "one_step",
                        horizon: int | None = None) -> np.ndarray:
        """Predictions of meas[k] for one contiguous segment (row 0 is NaN).

        one_step: every tick restarts from the measurement, velocity by backward difference.
        free_run: starts from meas[0] at rest and runs on the goals alone; with `horizon` it
        restarts from the measurement (backward-difference velocity) every `horizon` ticks.
        """
        goals, meas = np.asarray(goals, dtype=float), np.asarray(meas, dtype=float)
        length = len(meas)
        pred = np.full(meas.shape, np.nan)
        if length < 2:
            return pred
        if mode == "one_step":
            qd0 = np.vstack([np.zeros((1, 3)), np.diff(meas[:-1], axis=0) / self.dt])
            pred[1:], _ = self.step_batch(meas[:-1], qd0, goals[:-1])
            return pred
        if mode != "free_run":
            raise ValueError(f"mode must be 'one_step' or 'free_run', got {mode!r}")
        if not horizon:
            q, qd = meas[0], np.zeros(3)
            for k in range(1, length):
                q, qd = self.step(q, qd, goals[k - 1])
                pred[k] = q
            return pred
        # restart windows run side by side: window w starts at w*horizon
        starts = np.arange(0, length - 1, horizon)
        q = meas[starts].copy()
        qd = np.array([self._velocity(meas, k) for k in starts])
        qd[starts == 0] = 0.0
        for i in range(horizon):
            k = starts + i
            live = k + 1 < length
            if not live.any():
                break
            q[live], qd[live] = self.step_batch(q[live], qd[live], goals[k[live]])
            pred[k[live] + 1] = q[live]
        return pred

    # --- persistence ---
    def params(self) -> dict:
        return {"servo": asdict(self.servo), "leg_dynamics": {**asdict(self.leg_dynamics), "com": list(self.leg_dynamics.com),
                "mass": list(self.leg_dynamics.mass)}, "dt": self.dt, "substeps": self.substeps}

    def save(self, path: str | Path) -> None:
        model_store.save_model(path, kind=KIND, arrays={"margins": self.margins}, joints=self.joints,
                               history=self.history, leg=self.leg, data_sha256=self.data_sha256,
                               training=self.training, params=self.params())

    @classmethod
    def load(cls, path: str | Path) -> "DynamicModel":
        return cls.from_stored(model_store.load_model(path, KIND), str(path))

    @classmethod
    def from_stored(cls, s: model_store.StoredModel, where: str = "model") -> "DynamicModel":
        model_store.require_kind(s, KIND, where)
        if tuple(s.joints) != JOINT_NAMES:
            raise model_store.ModelFormatError(f"{where}: joints {s.joints} are not {JOINT_NAMES}")
        margins = s.array("margins", (3,), where)
        try:
            p = s.params
            servo = ServoParams(**{k: float(v) for k, v in p["servo"].items()})
            servo.validate()
            ld = dict(p["leg_dynamics"])
            leg = LegDynamics(float(ld["a_c"]), float(ld["a_f"]), float(ld["a_t"]),
                              tuple(map(float, ld["com"])), tuple(map(float, ld["mass"])),
                              bool(ld["rods"]), float(ld["g"]))
            dt, substeps = float(p["dt"]), int(p["substeps"])
        except (KeyError, TypeError, ValueError) as exc:
            raise model_store.ModelFormatError(f"{where}: bad dynamic-model parameters: {exc}") from None
        if (margins <= 0).any() or not (dt > 0 and substeps >= 1) or len(leg.com) != 3 or len(leg.mass) != 3:
            raise model_store.ModelFormatError(f"{where}: dynamic-model parameters out of range")
        return cls(leg, servo, margins, s.leg, s.data_sha256, s.training, dt, substeps)


# --- identification from a contact-free log ---------------------------------------------------------




def replace_servo(model: DynamicModel, **changes) -> DynamicModel:
    """A copy of `model` with some servo parameters changed."""
    servo = replace(model.servo, **changes)
    servo.validate()
    return DynamicModel(model.leg_dynamics, servo, model.margins.copy(), model.leg, model.data_sha256,
                        dict(model.training), model.dt, model.substeps)




# --- the contact estimator ---------------------------------------------------------------------------


class DynamicEstimator:
    """The analytic model as a `ContactEstimator`: free run from the swing start (module doc)."""

    def __init__(self, model: DynamicModel, margins=None, checked=None, name: str = KIND):
        self.model = model
        self.margins = np.array(model.margins if margins is None else margins, dtype=float)
        self.checked = np.ones(3, dtype=bool) if checked is None else np.array(checked, dtype=bool)
        if self.margins.shape != (3,) or not (self.margins > 0).all() or self.checked.shape != (3,):
            raise ValueError("margins must be 3 positive numbers and checked 3 booleans")
        self.name = name
        self._state: dict[int, tuple] = {}

    def start_swing(self, leg: int, measured: np.ndarray, goal: np.ndarray) -> None:
        self._state[leg] = (tuple(map(float, measured)), (0.0, 0.0, 0.0))

    def update(self, leg: int, goal: np.ndarray, measured: np.ndarray, checking: bool) -> Estimate:
        if leg not in self._state:
            self.start_swing(leg, measured, goal)
        m = self.model
        q, qd = _advance(m.leg_dynamics, m.servo, *self._state[leg], tuple(np.asarray(goal, dtype=float).tolist()),
                         m.substeps, m.dt / m.substeps, _SCALAR)  # the state is already in floats
        self._state[leg] = (q, qd)
        expected = np.array(q)
        error = expected - np.asarray(measured, dtype=float)
        contact = bool(checking and (self.checked & (np.abs(error) > self.margins)).any())
        return Estimate(expected, error, contact)
