"""Our AX-12 against a real AX-12A: step responses, the servo constants fitted, the bar named.

    scarab gap ax12a-step [--realdata DIR] [--json PATH] [--doc MD] [--figure PNG] [--robot-out TOML]

The real side: Dynamixel Wizard recordings of a third party's AX-12A stepped from 0 to about
500 ticks, bare horn (NOLOAD, three trials) and with an inertial bar (LOAD1, three trials),
read at run time from DIR (never copied into the repository: they carry no license). The
simulated side: the world's servo, the firmware and motor of hal.emulator.servo_model with a
robot description's [servo] constants, driving a one-joint MuJoCo model made as the world
makes a leg joint (armature J*R^2, damping B*R^2, frictionloss F*R; Euler, 1 ms, the servo's
drive every physics step and its motor line as an affine actuator) turning a horn, no gravity.
Both are measured by lab.gap.step_response.measure_step.

The fit (weighted least squares on the position trace, each run's unknown command time a fitted
shift) calibrates three output-side constants (damping, Coulomb friction, inertia; the drive
stays the datasheet's) on the bare-horn runs at the recording's supply (RECORDING_SUPPLY,
assumed), two runs at a time with the third held out, then on all three; with them the LOAD1
runs are explained by one added inertia, fitted on the rise and first peak and compared with
the two bars the recording's notes list. `gap_tool` asks `scarab gap`'s bench plant the same
question. Design, choices and results: docs/design/ax12-calibration.md.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from gait.robot import Servo
from hal.ax12 import CENTER_TICK, RAD_PER_TICK

SCHEMA = "scarab-ax12a-step/1"
# The study starts from the seed thesis's constants (Table 2), the world's servo before it was
# calibrated; the default description (scarab.toml) carries the calibrated ones.
SEED_SERVO_ROBOT = "scarab-seed-servo.toml"
DATA_SET = "ax12a-step"
HORN_INERTIA = 2e-7  # kg m^2: a ~3 g plastic horn of ~12 mm radius (1/30000 of the rotor's)
TIMESTEP = 0.001  # s, the world's physics step and servo tick
SIM_SECONDS = 1.6  # s simulated after the goal changes
WINDOW = (-0.15, 1.2)  # s around the measured motion start: the part of each run that is fitted
SHIFT_RANGE = 0.03  # s: the command time is searched this far either side of the aligned guess
RECORDING_SUPPLY = 12.0  # V, assumed: not documented; ROBOTIS's rating and the usual bench supply
BAR_AFTER_PEAK = 0.05  # s: the bar is fitted on each LOAD1 run up to this long after its peak
# Errors in the recording: the reading is an integer (plus a tick of flicker at rest), and the
# time stamps are the host's, in ~16 ms USB frames, so they jitter by several ms; on the rise
# (1.3 ticks/ms) that alone is +-10 ticks. The fit weights each sample by its effective
# standard deviation sqrt(SIGMA_TICKS^2 + (slope * SIGMA_TIME)^2) (effective variance).
SIGMA_TICKS = 0.5  # ticks
SIGMA_TIME = 0.005  # s
# The bars of the recording's notes (rectangular, turning about their centre): J = m (h^2 + b^2) / 12.
BAR_HEIGHT = 0.01915  # m
BARS = {"0.146 kg x 0.613 m": (0.146, 0.61277), "0.088 kg x 0.372 m": (0.088, 0.37227)}


def bar_inertia(mass: float, length: float, height: float = BAR_HEIGHT) -> float:
    """A rectangular bar about its centre, kg m^2."""
    return mass * (height ** 2 + length ** 2) / 12.0


# --- the simulated bench -------------------------------------------------------------------------


def _joint_attributes(servo: Servo) -> str:
    return (f'armature="{servo.reflected_inertia:.9g}" damping="{servo.reflected_damping:.9g}" '
            f'frictionloss="{servo.reflected_friction:.9g}"')


def bench_mjcf(servo: Servo, load_inertia: float = 0.0, timestep: float = TIMESTEP) -> str:
    """One servo joint as hal.emulator.world.build_mjcf makes a leg joint (the same joint
    attributes and solver options), turning a horn (plus `load_inertia`) about z, no gravity."""
    inertia = HORN_INERTIA + load_inertia
    return f"""<mujoco model="ax12a-step">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="{timestep:.9g}" gravity="0 0 0" integrator="Euler" cone="pyramidal"
          solver="Newton" iterations="30" ls_iterations="10" tolerance="1e-8"/>
  <worldbody>
    <body name="horn">
      <joint name="arm" type="hinge" axis="0 0 1" {_joint_attributes(servo)}/>
      <inertial pos="0 0 0" mass="0.01" diaginertia="{inertia:.9g} {inertia:.9g} {inertia:.9g}"/>
    </body>
  </worldbody>
  <actuator><general name="arm" joint="arm" gear="1" gainprm="0" biastype="affine" biasprm="0 0 0"/></actuator>
</mujoco>
"""


@dataclass(frozen=True)
class SimulatedStep:
    t: np.ndarray  # (N,) s after the goal changed (the sample after each physics step)
    position: np.ndarray  # (N,) ticks, continuous (the shaft angle in tick units)
    reading: np.ndarray  # (N,) ticks, the 10-bit potentiometer reading (what a host reads)

    def with_rest(self, initial: float, rest: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
        """(t, reading) with `rest` s of the initial reading before the goal change, for
        measure_step (which needs a rest before the motion)."""
        n = int(round(rest / TIMESTEP))
        t = np.concatenate([np.arange(-n, 1) * TIMESTEP, self.t])
        return t, np.concatenate([np.full(n + 1, float(initial)), self.reading])


def simulate_step(servo: Servo, initial: int, goal: int, *, load_inertia: float = 0.0,
                  seconds: float = SIM_SECONDS) -> SimulatedStep:
    """The servo at rest on `initial` (ticks) with torque on, its goal set to `goal` at t = 0;
    the world's firmware and motor (ServoModel.drive + motor_line) every 1 ms physics step, at
    the servo table's supply voltage. The compliance settings are the table's (SCARAB's are
    the factory margin 1, slope 32, punch 32). The slow part of the servo model (settle():
    heat, alarms) is not run: nothing in it acts on a 1.6 s step."""
    import mujoco

    from hal.emulator.servo_model import ServoModel

    model = mujoco.MjModel.from_xml_string(bench_mjcf(servo, load_inertia))
    data = mujoco.MjData(model)
    # Mount: reading = position in ticks (tick 0 = angle 0), i.e. ticks = 512 + (q + offset)/RAD_PER_TICK.
    sm = ServoModel(servo, 1, offset=np.array([-CENTER_TICK * RAD_PER_TICK]), timestep=TIMESTEP)
    sm.power_up()
    data.qpos[0] = initial * RAD_PER_TICK
    mujoco.mj_forward(model, data)
    sm.goal[:] = initial
    sm.torque_enable[:] = 1
    sm.latch()
    sm.reset_delay_line()
    sm.goal[:] = goal
    sm.latch()
    gain, damping, cap, _ = sm.motor_line()
    model.actuator_gainprm[0, 0] = gain[0]
    model.actuator_biasprm[0, 2] = -damping[0]
    if np.isfinite(cap[0]):
        model.actuator_forcelimited[0] = 1
        model.actuator_forcerange[0] = (-cap[0], cap[0])
    n = int(round(seconds / TIMESTEP))
    q, qd, ctrl = data.qpos[0:1], data.qvel[0:1], data.ctrl
    out = np.empty(n)
    drive, step = sm.drive, mujoco.mj_step
    for k in range(n):
        drive(q, qd, ctrl)
        step(model, data)
        out[k] = q[0]
    position = out / RAD_PER_TICK
    return SimulatedStep(np.arange(1, n + 1) * TIMESTEP, position, np.floor(position + 0.5))


# --- the servo constants the fit moves ---------------------------------------------------------

# The output-side quantities the motion of a horn depends on (what a position trace can
# identify), written back into the description's [servo] keys by `servo_with`.
CONSTANTS = {
    "drive": "N m",  # a = stall_torque * V / 12: the torque at full duty, at rest, at supply V
    "damping": "N m s/rad",  # b = (stall_torque - F R) / no_load_speed: gear viscous + back-EMF
    "friction": "N m",  # F R: the gear's Coulomb friction
    "inertia": "kg m^2",  # J R^2: the reflected rotor inertia
}
# What the calibration fits. The drive is held at the datasheet's stall torque at the assumed
# supply: a step pins the ratio of drive to damping (the no-load speed) to a fraction of a
# percent but not the two apart (fitted free, drive and damping correlate at ~0.9 and move
# together between folds); see docs/design/ax12-calibration.md ("Identifiability").
FITTED = ("damping", "friction", "inertia")


def output_side(servo: Servo, supply_voltage: float | None = None) -> dict[str, float]:
    """The four output-side constants of a servo table at `supply_voltage` (default: its own)."""
    v = servo.supply_voltage if supply_voltage is None else supply_voltage
    f = servo.reflected_friction
    return {"drive": servo.stall_torque * v / 12.0, "damping": (servo.stall_torque - f) / servo.no_load_speed,
            "friction": f, "inertia": servo.reflected_inertia}


def servo_with(seed: Servo, values: dict[str, float], supply_voltage: float | None = None) -> Servo:
    """The servo table whose output-side constants at `supply_voltage` are `values` (missing
    ones: the seed's); its own supply_voltage stays the seed's.

    stall_torque = a * 12 / V and no_load_speed = (stall - F R) / b, so that the firmware's
    motor line (MotorConstants: k_e set by the no-load speed net of the gear friction) has the
    total damping b. How b splits between the gear's viscous friction (joint damping) and the
    motor's back-EMF does not show in a position trace; it stays the seed's (its gear share),
    which also keeps the back-EMF constant positive."""
    v = seed.supply_voltage if supply_voltage is None else supply_voltage
    base = output_side(seed, v)
    p = {**base, **values}
    r = seed.gear_ratio
    stall = p["drive"] * 12.0 / v
    if not stall > p["friction"]:
        raise ValueError(f"a drive torque of {p['drive']:g} N m does not overcome the friction {p['friction']:g} N m")
    gear_share = seed.reflected_damping / base["damping"]
    return replace(seed, stall_torque=stall, no_load_speed=(stall - p["friction"]) / p["damping"],
                   static_friction=p["friction"] / r, rotor_inertia=p["inertia"] / r ** 2,
                   viscous_friction=gear_share * p["damping"] / r ** 2)


def no_load_speed(servo: Servo, supply_voltage: float) -> float:
    """rad/s the servo turns a bare shaft at, at `supply_voltage` (drive net of friction over damping)."""
    p = output_side(servo, supply_voltage)
    return (p["drive"] - p["friction"]) / p["damping"]


def at_supply(servo: Servo, supply_voltage: float) -> Servo:
    return replace(servo, supply_voltage=supply_voltage)


# --- the real runs ---------------------------------------------------------------------------------

NOLOAD = ("AX12A_NOLOAD_1", "AX12A_NOLOAD_2", "AX12A_NOLOAD_3")
LOAD1 = ("AX12A_LOAD1_1", "AX12A_LOAD1_2", "AX12A_LOAD1_3")
REALDATA_ENV = "SCARAB_REALDATA"


class RealDataMissing(FileNotFoundError):
    """The recordings are not where they were looked for; str() says where and how to point at them."""


def default_realdata() -> Path:
    """Where the recordings are looked for: $SCARAB_REALDATA/ax12a-step if set, else
    realdata/ax12a-step in the `shared` folder beside the checkout (they are not in the
    repository: there is no license to copy them)."""
    env = os.environ.get(REALDATA_ENV)
    if env:
        return Path(env) / DATA_SET
    return Path(__file__).resolve().parents[3] / "shared" / "realdata" / DATA_SET


@dataclass(frozen=True)
class RealRun:
    name: str  # file stem, e.g. AX12A_NOLOAD_1
    t: np.ndarray  # (N,) s, the file's time
    ticks: np.ndarray  # (N,) int
    response: object  # lab.gap.step_response.StepResponse of the reading
    initial: int  # ticks, the rest reading
    goal: int  # ticks, estimated (the recording does not log it)
    dropped: int  # rows the reader dropped

    @property
    def t_rel(self) -> np.ndarray:
        """Time after the measured motion start, s."""
        return self.t - self.response.motion_start


def load_runs(realdata: str | Path | None = None, names: Sequence[str] = NOLOAD + LOAD1) -> dict[str, RealRun]:
    """The named recordings in `realdata` (default `default_realdata()`), read by lab.gap.wizard_csv."""
    from lab.gap.wizard_csv import estimate_goal, read_wizard_csv

    folder = Path(realdata) if realdata is not None else default_realdata()
    missing = [n for n in names if not (folder / f"{n}.csv").is_file()]
    if missing:
        raise RealDataMissing(f"{folder}: no {', '.join(m + '.csv' for m in missing)} (the real AX-12A step "
                              f"recordings; point at their folder with --realdata or ${REALDATA_ENV})")
    runs = {}
    for n in names:
        rec = read_wizard_csv(folder / f"{n}.csv")
        resp = rec.step()
        goal = estimate_goal(rec.t, rec.ticks, resp)
        runs[n] = RealRun(n, rec.t, rec.ticks, resp, int(round(resp.initial)), goal.goal, len(rec.dropped))
    return runs


# --- alignment and residuals ---------------------------------------------------------------------


@dataclass(frozen=True)
class Aligned:
    shift: float  # s: model time (after its goal change) = time after the run's motion start + shift
    t_rel: np.ndarray  # (n,) s after the run's measured motion start: the fitted window
    real: np.ndarray  # (n,) ticks
    model: np.ndarray  # (n,) ticks, the model's shaft position at those instants
    sigma: np.ndarray  # (n,) ticks, each sample's effective standard deviation

    @property
    def residual(self) -> np.ndarray:
        return self.model - self.real

    @property
    def weighted(self) -> np.ndarray:
        return self.residual / self.sigma

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residual ** 2)))


class _ModelTrace:
    """The model's trace from its rest at t = 0, and its slope: what `at` interpolates, built
    once per simulation (an alignment reads it at every candidate shift)."""

    def __init__(self, sim: SimulatedStep, initial: float):
        self.initial = float(initial)
        self.t = np.concatenate([[0.0], sim.t])
        self.x = np.concatenate([[self.initial], sim.position])
        self.slope = np.gradient(self.x, self.t)

    def at(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's position (ticks) and the effective standard deviation at model times tau."""
        sigma = np.hypot(SIGMA_TICKS, np.interp(tau, self.t, self.slope, left=0.0) * SIGMA_TIME)
        return np.interp(tau, self.t, self.x, left=self.initial), sigma


def align(sim: SimulatedStep, run: RealRun, end: float | None = None) -> Aligned:
    """The model against the run's window [WINDOW[0], end or WINDOW[1]] s after its motion
    start, the run's unknown command time fitted: from both motion starts coinciding (each
    measured by measure_step), the shift within +-SHIFT_RANGE that minimises the weighted
    squared residual (1 ms grid, then the vertex of a parabola)."""
    from lab.gap.step_response import measure_step

    model_start = measure_step(*sim.with_rest(run.initial)).motion_start
    t_rel = run.t_rel
    keep = (t_rel >= WINDOW[0]) & (t_rel <= (WINDOW[1] if end is None else end))
    t_rel, real = t_rel[keep], run.ticks[keep].astype(float)
    shifts = model_start + np.arange(-SHIFT_RANGE, SHIFT_RANGE + 1e-9, TIMESTEP)
    trace = _ModelTrace(sim, run.initial)
    sse = []
    for s in shifts:
        x, sigma = trace.at(t_rel + s)
        sse.append(np.sum(((x - real) / sigma) ** 2))
    sse = np.array(sse)
    i = int(np.argmin(sse))
    best = shifts[i]
    if 0 < i < len(shifts) - 1:
        den = sse[i - 1] - 2 * sse[i] + sse[i + 1]
        if den > 0:
            best += 0.5 * TIMESTEP * (sse[i - 1] - sse[i + 1]) / den
    x, sigma = trace.at(t_rel + best)
    return Aligned(float(best), t_rel, real, x, sigma)


def simulate_run(servo: Servo, run: RealRun, load_inertia: float = 0.0) -> SimulatedStep:
    """The servo (at its table's supply) stepped as `run` was: its rest reading and goal."""
    return simulate_step(servo, run.initial, run.goal, load_inertia=load_inertia)


def bar_window(run: RealRun) -> float:
    """End of the part of a LOAD1 run the bar is fitted on (s after its motion start)."""
    return float(run.response.peak_time + BAR_AFTER_PEAK)


# --- the fits ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fit:
    servo: Servo  # the description's servo table (its own supply voltage)
    values: dict  # the fitted values (output-side constants at the fit's supply, or load_inertia)
    runs: tuple[str, ...]
    rms: float  # ticks, unweighted, over the fitted windows
    stderr_pct: dict  # standard errors, % of each value (from the Jacobian and the weighted residual)
    correlation: list  # of the fitted parameters
    evaluations: int

    def to_dict(self) -> dict:
        return {"runs": list(self.runs), "values": self.values, "stderr_pct": self.stderr_pct,
                "correlation": self.correlation, "rms_ticks": self.rms, "evaluations": self.evaluations,
                "servo": servo_table(self.servo)}


def servo_table(servo: Servo) -> dict:
    keys = ("rotor_inertia", "viscous_friction", "static_friction", "stall_torque", "no_load_speed", "supply_voltage")
    return {k: float(getattr(servo, k)) for k in keys}


def _least_squares(residuals, x0, lo, hi, names, max_nfev):
    from scipy.optimize import least_squares

    res = least_squares(residuals, x0, bounds=(lo, hi), diff_step=0.01, max_nfev=max_nfev)
    dof = max(len(res.fun) - len(names), 1)
    try:
        cov = np.linalg.inv(res.jac.T @ res.jac) * float(res.fun @ res.fun) / dof
        sd = np.sqrt(np.diag(cov))
        corr = (cov / np.outer(sd, sd)).round(3).tolist()
        stderr = {n: float(100 * d / v) for n, d, v in zip(names, sd, res.x)}
    except np.linalg.LinAlgError:
        corr = np.full((len(names), len(names)), np.nan).tolist()
        stderr = {n: float("nan") for n in names}
    return res, stderr, corr


def fit_constants(seed: Servo, runs: Sequence[RealRun], free: Sequence[str] = FITTED,
                  supply_voltage: float = RECORDING_SUPPLY, max_nfev: int = 40) -> Fit:
    """Weighted least squares on the runs' position traces over the `free` output-side
    constants at `supply_voltage` (multipliers on the seed's, bounded to [1/4, 4]); each run
    aligned by its own shift (a nuisance parameter, solved inside every evaluation)."""
    names = tuple(free)
    base = output_side(seed, supply_voltage)
    scale = np.array([base[n] for n in names])
    count = [0]

    def servo_of(x) -> Servo:
        return servo_with(seed, {n: float(v * s) for n, v, s in zip(names, x, scale)}, supply_voltage)

    def residuals(x):
        count[0] += 1
        bench = at_supply(servo_of(x), supply_voltage)
        return np.concatenate([align(simulate_run(bench, r), r).weighted for r in runs])

    res, stderr, corr = _least_squares(residuals, np.ones(len(names)), np.full(len(names), 0.25),
                                       np.full(len(names), 4.0), names, max_nfev)
    servo = servo_of(res.x)
    bench = at_supply(servo, supply_voltage)
    rms = float(np.sqrt(np.mean(np.concatenate([align(simulate_run(bench, r), r).residual for r in runs]) ** 2)))
    return Fit(servo, {n: float(v * s) for n, v, s in zip(names, res.x, scale)}, tuple(r.name for r in runs),
               rms, stderr, corr, count[0])


LOAD_SCAN = tuple(float(k) for k in np.geomspace(0.25, 4.0, 9))  # multiples of the start the bar fit scans


def fit_load_inertia(servo: Servo, runs: Sequence[RealRun], start: float,
                     supply_voltage: float = RECORDING_SUPPLY, max_nfev: int = 20, whole_window: bool = False) -> Fit:
    """The inertia (kg m^2) added to the horn that best explains the runs, the servo fixed;
    fitted on each run's rise and first peak (`bar_window`; the whole WINDOW with
    `whole_window`), as fit_constants otherwise. The least squares starts from the best of a
    scan of `start` x LOAD_SCAN: the cost is rough on the scale of its finite-difference step
    (a 10-bit reading, each run's shift solved inside), and from `start` itself the fit can stop
    on a bump far from the minimum."""
    bench = at_supply(servo, supply_voltage)
    count = [0]
    end = (lambda r: None) if whole_window else bar_window

    def residuals(x):
        count[0] += 1
        return np.concatenate([align(simulate_run(bench, r, x[0] * start), r, end(r)).weighted for r in runs])

    x0 = min(LOAD_SCAN, key=lambda k: float(np.sum(residuals(np.array([k])) ** 2)))
    res, stderr, corr = _least_squares(residuals, np.array([x0]), np.zeros(1), np.full(1, 20.0), ("load_inertia",),
                                       max_nfev)
    j = float(res.x[0] * start)
    rms = float(np.sqrt(np.mean(np.concatenate([align(simulate_run(bench, r, j), r, end(r)).residual
                                                 for r in runs]) ** 2)))
    return Fit(servo, {"load_inertia": j}, tuple(r.name for r in runs), rms, stderr, corr, count[0])


# --- the study -----------------------------------------------------------------------------------

OVERSHOOT_TOLERANCE = 0.5  # percentage points: the calibrated model against each real bare-horn run
PEAK_TOLERANCE = 0.020  # s
ORIGIN = ("treydufrene/meiosis_dev at a0feeed977b73c5ed3f311f3261c889fed59abbf, "
          "MATLAB/dynamixel/data/AX12A/AX12A_{NOLOAD,LOAD1}_{1,2,3}.csv (no license: read at run time, never copied)")
_METRICS = ("overshoot_pct", "peak_time", "departure", "rise_10_90", "t10", "slew", "start_tau", "trough_time",
            "undershoot_pct", "settled")


def model_response(servo: Servo, run: RealRun, load_inertia: float = 0.0):
    """(StepResponse, SimulatedStep): the servo stepped as `run` was, measured by measure_step
    on its 1 ms potentiometer reading."""
    from lab.gap.step_response import measure_step

    sim = simulate_run(servo, run, load_inertia)
    return measure_step(*sim.with_rest(run.initial)), sim


def issue_style(sim: SimulatedStep, initial: float) -> dict:
    """Overshoot and peak time as the first measurement of the issue took them: the shaft
    angle's maximum against its final value, timed from the first change of the reading."""
    moved = np.flatnonzero(sim.reading != initial)
    k = int(np.argmax(sim.position))
    final = float(sim.position[-1])
    return {"overshoot_pct": float(100 * (sim.position[k] - final) / (final - initial)),
            "peak_time": float(sim.t[k] - sim.t[moved[0]])}


def _metrics(resp) -> dict:
    d = resp.to_dict()
    return {k: d[k] for k in _METRICS}


def compare(servo: Servo, run: RealRun, load_inertia: float = 0.0, end: float | None = None) -> dict:
    """The model (servo at its table's supply) against one run: both responses, their
    differences, and the aligned trace RMS (ticks) over the window."""
    resp, sim = model_response(servo, run, load_inertia)
    al = align(sim, run, end)
    real = run.response
    return {"model": _metrics(resp), "real": _metrics(real), "rms_ticks": al.rms, "shift_s": al.shift,
            "d_overshoot_pct": resp.overshoot_pct - real.overshoot_pct, "d_peak_time": resp.peak_time - real.peak_time,
            "d_rise": resp.rise_10_90 - real.rise_10_90}


def within_tolerance(rows: dict) -> bool:
    return all(abs(r["d_overshoot_pct"]) <= OVERSHOOT_TOLERANCE and abs(r["d_peak_time"]) <= PEAK_TOLERANCE
               for r in rows.values())


@dataclass
class Study:
    result: dict  # the scarab-ax12a-step/1 JSON
    runs: dict  # name -> RealRun
    seed: Servo
    calibrated: Servo
    load_inertia: float


def seed_servo_path():
    """The description with the seed's servo constants (gait/robots/), the study's start."""
    from importlib import resources

    return resources.files("gait").joinpath("robots", SEED_SERVO_ROBOT)


def run_study(realdata: str | Path | None = None, seed: Servo | None = None, progress=None) -> Study:
    """The whole comparison (module docstring); about a minute and a half."""
    import time

    from gait.robot import load_robot

    t_start = time.monotonic()
    tick = progress or (lambda f: None)
    seed = seed or load_robot(seed_servo_path()).servo
    runs = load_runs(realdata)
    noload, load1 = [runs[n] for n in NOLOAD], [runs[n] for n in LOAD1]
    v_rec, v_robot = RECORDING_SUPPLY, seed.supply_voltage
    result = {
        "schema": SCHEMA,
        "data": {"origin": ORIGIN, "folder": str(realdata or default_realdata())},
        "assumptions": {"recording_supply_v": v_rec, "robot_supply_v": v_robot,
                        "compliance": "factory: margin 1, slope 32, punch 32",
                        "horn_inertia": HORN_INERTIA, "sigma_ticks": SIGMA_TICKS, "sigma_time_s": SIGMA_TIME,
                        "window_s": list(WINDOW), "bar_after_peak_s": BAR_AFTER_PEAK},
        "tolerance": {"overshoot_pct": OVERSHOOT_TOLERANCE, "peak_time_s": PEAK_TOLERANCE},
        "runs": {r.name: {"initial": r.initial, "goal_estimated": r.goal, "dropped_rows": r.dropped,
                          "response": r.response.to_dict()} for r in runs.values()},
    }
    sim0 = simulate_step(seed, 0, 500)
    result["reproduction"] = {"step": "0 -> 500 ticks at the robot's supply", "issue_style": issue_style(sim0, 0),
                              "this_measurement": _metrics(model_response(seed, replace(noload[0], initial=0, goal=500))[0])}
    result["seed"] = {"servo": servo_table(seed), "output_side_at_recording_supply": output_side(seed, v_rec),
                      "robot_supply": {r.name: compare(seed, r) for r in noload + load1},
                      "recording_supply": {r.name: compare(at_supply(seed, v_rec), r) for r in noload + load1}}
    tick(0.05)

    folds = []
    for k, held in enumerate(noload):
        fit_on = [r for r in noload if r is not held]
        fit = fit_constants(seed, fit_on, supply_voltage=v_rec)
        bench = at_supply(fit.servo, v_rec)
        folds.append({"held_out": held.name, "fit": fit.to_dict(), "held": compare(bench, held),
                      "fitted": {r.name: compare(bench, r) for r in fit_on}})
        tick(0.05 + 0.2 * (k + 1))
    cal = fit_constants(seed, noload, supply_voltage=v_rec)
    bench = at_supply(cal.servo, v_rec)
    four = fit_constants(seed, noload, tuple(CONSTANTS), v_rec)
    result["identifiability"] = {"all_four_free": four.to_dict(),
                                 "no_load_speed_at_recording_supply": {"fitted": no_load_speed(cal.servo, v_rec),
                                                                       "all_four_free": no_load_speed(four.servo, v_rec)}}
    result["folds"] = folds
    result["calibrated"] = {**cal.to_dict(),
                            "recording_supply": {r.name: compare(bench, r) for r in noload},
                            "robot_supply": {r.name: compare(cal.servo, r) for r in noload},
                            "robot_supply_v": v_robot}
    tick(0.8)

    candidates = {label: bar_inertia(m, b) for label, (m, b) in BARS.items()}
    start = float(np.sqrt(np.prod(list(candidates.values()))))
    bar = fit_load_inertia(cal.servo, load1, start, v_rec)
    j = bar.values["load_inertia"]
    bar_folds = []
    for held in load1:
        f = fit_load_inertia(cal.servo, [r for r in load1 if r is not held], j, v_rec)
        bar_folds.append({"held_out": held.name, "load_inertia": f.values["load_inertia"],
                          "held": compare(bench, held, f.values["load_inertia"], bar_window(held))})
    tick(0.9)
    cand = {}
    for label, inertia in candidates.items():
        rows = {r.name: compare(bench, r, inertia, bar_window(r)) for r in load1}
        cand[label] = {"inertia": inertia, "ratio_to_fit": inertia / j,
                       "rms_ticks": float(np.sqrt(np.mean([c["rms_ticks"] ** 2 for c in rows.values()]))), "runs": rows}
    named = min(cand, key=lambda k: abs(math.log(cand[k]["ratio_to_fit"])))
    whole = fit_load_inertia(cal.servo, load1, j, v_rec, whole_window=True)
    result["bar"] = {
        "fit": bar.to_dict(), "load_inertia": j, "stderr_pct": bar.stderr_pct["load_inertia"],
        "folds": bar_folds, "candidates": cand, "named": named, "named_inertia": candidates[named],
        "with_bar": {r.name: compare(bench, r, j, bar_window(r)) for r in load1},
        "whole_window_fit": {"load_inertia": whole.values["load_inertia"], "rms_ticks": whole.rms,
                             "runs": {r.name: compare(bench, r, whole.values["load_inertia"]) for r in load1}},
        "without_bar": {r.name: compare(bench, r, 0.0, bar_window(r)) for r in load1},
    }
    folder = realdata or default_realdata()
    result["gap_tool"] = {"as_is": gap_tool(at_supply(seed, v_rec), noload, folder),
                          "calibrated": gap_tool(bench, noload, folder)}
    result["verdict"] = {
        "calibrated_within_tolerance": within_tolerance(result["calibrated"]["recording_supply"]),
        "held_out_within_tolerance": within_tolerance({f["held_out"]: f["held"] for f in folds}),
        "bar": named,
    }
    result["elapsed_s"] = time.monotonic() - t_start
    tick(1.0)
    return Study(result, runs, seed, cal.servo, j)


# --- outputs: the robot description, the figure, the docs section ---------------------------------

DOC_BEGIN = "<!-- ax12a-step: generated by `scarab gap ax12a-step --doc`; edit the generator, not this -->"
DOC_END = "<!-- ax12a-step: end -->"
SECTION_TITLE = "## Our AX-12 against a real AX-12A"
_SERVO_KEYS = ("rotor_inertia", "viscous_friction", "static_friction", "stall_torque", "no_load_speed")


def calibrated_description(default_text: str, study: Study) -> str:
    """The default robot description with the calibrated [servo] constants (and a comment on
    where they come from); everything outside [servo] is left as it is."""
    import re

    lines = default_text.splitlines()
    start = lines.index("[servo]")
    end = next(i for i in range(start + 1, len(lines)) if lines[i].startswith("["))
    r = study.result
    note = [
        "# Calibrated against a real AX-12A (scarab gap ax12a-step; docs/design/ax12-calibration.md):",
        "# bare-horn step responses recorded with Dynamixel Wizard by a third party",
        "# (treydufrene/meiosis_dev a0feeed9, MATLAB/dynamixel/data/AX12A, three trials), fitted by",
        f"# weighted least squares at an assumed {RECORDING_SUPPLY:g} V supply (not documented). Fitted: the",
        "# damping (-> no_load_speed, viscous_friction keeps the seed's gear share), the Coulomb",
        "# friction and the rotor inertia; stall_torque stays the datasheet's (not separable from the",
        f"# damping in a step). Held-out trace RMS {min(f['held']['rms_ticks'] for f in r['folds']):.1f}-"
        f"{max(f['held']['rms_ticks'] for f in r['folds']):.1f} ticks. Seed Table 2 values in scarab-seed-servo.toml.",
    ]
    body = lines[start + 1:end]
    for key in _SERVO_KEYS:
        value = getattr(study.calibrated, key)
        pattern = re.compile(rf"^{key}\s*=\s*[^#]*?(\s*#.*)?$")
        for i, line in enumerate(body):
            m = pattern.match(line)
            if m:
                comment = (m.group(1) or "").strip()
                text = f"{key} = {_toml_number(value)}"
                body[i] = f"{text:<29}{comment}" if comment else text
                break
        else:
            raise ValueError(f"[servo] has no {key} line")
    header = start
    while header > 0 and lines[header - 1].startswith("#"):
        header -= 1
    out = lines[:header] + note + ["[servo]"] + body + lines[end:]
    return "\n".join(out) + "\n"


def _toml_number(value: float) -> str:
    """4 significant digits, small values as 1.368e-7 (the description's style)."""
    if value != 0 and abs(value) < 1e-2:
        mantissa, exponent = f"{value:.3e}".split("e")
        return f"{mantissa}e{int(exponent)}"
    return f"{value:.4g}"


def _aligned_trace(servo: Servo, run: RealRun, load_inertia: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    sim = simulate_run(servo, run, load_inertia)
    al = align(sim, run)
    return sim.t - al.shift, sim.position


def write_figure(study: Study, path: str | Path) -> None:
    """Real traces (dots) against the world's servo before (dotted: as it is, at the robot's
    supply) and after calibration (solid: at the recording's supply), bare horn and bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v_rec = RECORDING_SUPPLY
    bench = at_supply(study.calibrated, v_rec)
    colours = ("C0", "C1", "C2")
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    panels = (
        (NOLOAD, ((study.seed, 0.0, ":", f"seed servo ({study.seed.supply_voltage:g} V)"),
                  (bench, 0.0, "-", f"calibrated ({v_rec:g} V)"))),
        (LOAD1, ((bench, 0.0, ":", "calibrated, no bar"),
                 (bench, study.load_inertia, "-", f"calibrated + {1e3 * study.load_inertia:.2f}e-3 kg m² bar"))),
    )
    for row, (names, models) in enumerate(panels):
        for c, name in zip(colours, names):
            run = study.runs[name]
            for servo, inertia, style, label in models:
                t, x = _aligned_trace(servo, run, inertia)
                for ax in axes[row]:
                    ax.plot(t, x, style, color=c, lw=1.0, label=f"{name[6:]}: {label}")
            for ax in axes[row]:
                ax.plot(run.t_rel, run.ticks, "o", color=c, ms=3, label=f"{name[6:]}: real")
        title = "bare horn (NOLOAD)" if row == 0 else "inertial bar (LOAD1)"
        axes[row, 0].set(xlim=(-0.05, 1.0), ylim=(-10, 545), title=f"{title}: 0 -> ~500 ticks",
                         xlabel="s after the motion start", ylabel="Present Position, ticks")
        axes[row, 1].set(xlim=(0.3, 0.8), ylim=(475, 535), title=f"{title}: overshoot and ring",
                         xlabel="s after the motion start")
        axes[row, 0].legend(fontsize=7, ncol=1, loc="lower right")
        for ax in axes[row]:
            ax.grid(alpha=0.3)
    fig.suptitle("Our AX-12 (servo model + MuJoCo, 1 ms) against a real AX-12A (Dynamixel Wizard, ~60 Hz)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _ms_span(seconds) -> str:
    """"7-8" for a range of times in ms, "7" when its ends round alike."""
    lo, hi = _ms(min(seconds)), _ms(max(seconds))
    return lo if lo == hi else f"{lo}-{hi}"


def _ms(x: float) -> str:
    return f"{1000 * x:.0f}"


def section_markdown(result: dict, figure: str) -> str:
    """The docs section (markdown, between DOC_BEGIN and DOC_END) from a result."""
    r = result
    v_rec, v_robot = r["assumptions"]["recording_supply_v"], r["assumptions"]["robot_supply_v"]
    seed_rob, seed_rec = r["seed"]["robot_supply"], r["seed"]["recording_supply"]
    cal = r["calibrated"]
    held = {f["held_out"]: f["held"] for f in r["folds"]}
    rep = r["reproduction"]["issue_style"]
    out = [SECTION_TITLE, "", DOC_BEGIN, ""]
    out += [
        "A real AX-12A's step responses against the world's AX-12 (the firmware and motor model of "
        "`hal/emulator/servo_model.py` on a one-joint MuJoCo bench built as the world builds a leg joint), "
        "both measured by one function (`lab/gap/step_response.py`). The recordings: a third party's "
        "Dynamixel Wizard exports, 0 to about 500 ticks, three trials on a bare horn (NOLOAD) and three with "
        "an inertial bar (LOAD1); from the repository "
        "[treydufrene/meiosis_dev](https://github.com/treydufrene/meiosis_dev) at commit "
        "`a0feeed977b73c5ed3f311f3261c889fed59abbf`, folder `MATLAB/dynamixel/data/AX12A/`. It has no license, "
        "so the files are read from where they lie at run time and never copied here; the tests that need "
        "them skip without them. How it is measured and fitted, and what it does not cover: "
        "[design/ax12-calibration.md](design/ax12-calibration.md).",
        "",
        "```text",
        "scarab gap ax12a-step --realdata DIR --json ax12a.json --doc docs/gap.md \\",
        "    --figure docs/figures/ax12a-step.png --robot-out gait/robots/scarab.toml",
        "scarab log import wizard DIR/AX12A_NOLOAD_*.csv -o noload.csv   # one recording set as scarab-log v1",
        "```",
        "",
        f"The seed servo (the world's until 2026-12-21), measured as first reported (peak of the shaft angle, timed from the first "
        f"change of the reading): {rep['overshoot_pct']:.1f} % overshoot, peak at {_ms(rep['peak_time'])} ms. "
        "Below, times are after the motion start as `measure_step` fits it (a first-order speed-up from rest; "
        "a 60 Hz recording's first moving sample only brackets it to 16-32 ms), peaks timed at the middle of "
        "the plateau of the highest reading.",
        "",
        f"![real and simulated step responses]({figure})",
        "",
        f"**Bare horn.** Overshoot % / 10-90 % rise ms / peak ms after the motion start, and the trace RMS "
        f"(ticks, each run's command time aligned) of the model. *As is*: the world's servo unchanged, at the "
        f"robot's {v_robot:g} V and at the recording's {v_rec:g} V (assumed). *Calibrated*: fitted on all three "
        "runs. *Held out*: fitted on the other two runs, checked on this one.",
        "",
        "| run | real | as is, %g V | as is, %g V | calibrated | held out | held-out RMS |" % (v_robot, v_rec),
        "|---|---|---|---|---|---|---|",
    ]

    def cell(c, part="model"):
        m = c[part]
        return f"{m['overshoot_pct']:.1f} / {_ms(m['rise_10_90'])} / {_ms(m['peak_time'])}"

    for name in NOLOAD:
        row = [name, cell(cal["recording_supply"][name], "real"),
               f"{cell(seed_rob[name])} ({seed_rob[name]['rms_ticks']:.1f})",
               f"{cell(seed_rec[name])} ({seed_rec[name]['rms_ticks']:.1f})",
               f"{cell(cal['recording_supply'][name])} ({cal['recording_supply'][name]['rms_ticks']:.1f})",
               cell(held[name]), f"{held[name]['rms_ticks']:.2f}"]
        out.append("| " + " | ".join(row) + " |")
    tol = r["tolerance"]
    worst_os = max(abs(h["d_overshoot_pct"]) for h in held.values())
    worst_pk = max(abs(h["d_peak_time"]) for h in held.values())
    ok = r["verdict"]["calibrated_within_tolerance"] and r["verdict"]["held_out_within_tolerance"]
    out += [
        "",
        f"Held out, the calibrated model is within {worst_os:.2f} % of overshoot and {_ms(worst_pk)} ms of peak "
        f"time of every run ({'within' if ok else 'NOT within'} the {tol['overshoot_pct']:g} % / "
        f"{_ms(tol['peak_time_s'])} ms asked). Its rise is "
        f"{_ms_span([abs(c['d_rise']) for c in cal['recording_supply'].values()])} ms "
        f"{'short' if cal['recording_supply'][NOLOAD[0]]['d_rise'] < 0 else 'long'} and its ring slower "
        f"(trough {_ms(cal['recording_supply'][NOLOAD[0]]['model']['trough_time'])} ms against "
        f"{_ms_span([c['real']['trough_time'] for c in cal['recording_supply'].values()])} ms).",
    ]
    g0, g1 = r["gap_tool"]["as_is"], r["gap_tool"]["calibrated"]

    def named(g):
        if not g["effects"]:
            return f"verdict `{g['status']}`"
        e = g["effects"][0]
        params = ", ".join(f"{k} {v:.3g}" for k, v in e["params"].items())
        return (f"it names `{e['effect']}:{e['site']}` ({params}), held-out gap after "
                f"{g['gap_after_mrad']:.1f} mrad ({100 * g['shrink']:.0f} % shrink)")

    others = ", ".join(f"`{c['effect']}` " + ",".join(f"{v:.3g}" for v in c["params"].values())
                       + f" ({c['gap_after_mrad']:.1f})" for c in g0["candidates"][1:3])
    period, before, after = GAP_LOG
    out += [
        "",
        f"**What `scarab gap` names.** The bench plant `lab/gap/plants/{g0['plant']}` runs the AX-12 compliance "
        "firmware (`firmware = \"ax12-compliance\"`, the world's curve). Calibrated on our model's steps "
        f"(at {g0['reference_supply_v']:g} V; it then replays them to {g0['reference_gap_mrad']:.1f} mrad above the "
        "10-bit floor) and asked about the "
        f"real ones (`scarab log import wizard --period {period:g} --before {before:g} --after {after:g}`: each run two "
        f"replay segments, the second run's step held out): with the seed servo, held-out gap "
        f"{g0['gap_before_mrad']:.1f} mrad; {named(g0)}. The next candidates: {others}. A payload at the top of "
        "its bounds is the tool asking for more inertia than its vocabulary can add to a horn (its bounds are a "
        "pendulum's); a gain does nothing where the curve saturates at full duty, and friction effects only add. "
        f"With the calibrated model as the reference: held-out gap {g1['gap_before_mrad']:.1f} mrad, {named(g1)}. "
        "The tool points at inertia but cannot say how much, nor that the damping is lower, so the constants "
        "are fitted directly:",
        "",
        "**The constants.** The output-side quantities a step depends on; stall torque held at the datasheet's "
        f"(at {v_rec:g} V it is not separable from the damping: fitted free too, the two correlate at "
        f"{r['identifiability']['all_four_free']['correlation'][0][1]:.2f}), supply {v_rec:g} V assumed.",
        "",
        "| constant | seed (scarab-seed-servo.toml) | calibrated (scarab.toml) | held-out folds | ± (Jacobian) |",
        "|---|---|---|---|---|",
    ]
    seed_o = r["seed"]["output_side_at_recording_supply"]
    labels = {"damping": ("damping b = (stall - F R) / no-load speed", "N m s/rad", 1.0),
              "friction": ("Coulomb friction F R", "N m", 1.0), "inertia": ("reflected rotor inertia J R²", "kg m²", 1e3)}
    for key, (label, unit, k) in labels.items():
        folds = [f["fit"]["values"][key] * k for f in r["folds"]]
        scale = " (x1e-3)" if k != 1.0 else ""
        out.append(f"| {label}, {unit}{scale} | {seed_o[key] * k:.4g} | {cal['values'][key] * k:.4g} | "
                   f"{min(folds):.4g}-{max(folds):.4g} | {cal['stderr_pct'][key]:.1f} % |")
    nl = r["identifiability"]["no_load_speed_at_recording_supply"]["fitted"]
    out += [
        f"| no-load speed at {v_rec:g} V, rad/s | {r['seed']['servo']['no_load_speed']:.4g} | {nl:.4g} | | |",
        "",
        f"In the description's units: `rotor_inertia` {cal['servo']['rotor_inertia']:.4g} kg m² (seed "
        f"{r['seed']['servo']['rotor_inertia']:.4g}), `static_friction` {cal['servo']['static_friction']:.4g} N m "
        f"({r['seed']['servo']['static_friction']:.4g}), `no_load_speed` {cal['servo']['no_load_speed']:.4g} rad/s "
        f"({r['seed']['servo']['no_load_speed']:.4g}), `viscous_friction` {cal['servo']['viscous_friction']:.4g} N m s "
        f"({r['seed']['servo']['viscous_friction']:.4g}); `gait/robots/scarab.toml` carries them "
        "(the world's servo since 2026-12-21; the seed's in `gait/robots/scarab-seed-servo.toml`). At the robot's "
        f"{v_robot:g} V the calibrated servo would step a bare horn with "
        f"{cal['robot_supply'][NOLOAD[0]]['model']['overshoot_pct']:.1f} % overshoot, peak at "
        f"{_ms(cal['robot_supply'][NOLOAD[0]]['model']['peak_time'])} ms.",
        "",
    ]
    b = r["bar"]
    out += [
        f"**The bar.** With the calibrated servo, the LOAD1 runs are explained by an added inertia of "
        f"{1e3 * b['load_inertia']:.2f}e-3 kg m² (± {b['stderr_pct']:.0f} %; "
        f"{1e3 * min(f['load_inertia'] for f in b['folds']):.2f}-{1e3 * max(f['load_inertia'] for f in b['folds']):.2f}e-3 "
        "fitted on two runs at a time), fitted on each run's rise and first peak (to "
        f"{_ms(r['assumptions']['bar_after_peak_s'])} ms after it). The two bars of the recording's notes, "
        "J = m (h² + b²) / 12:",
        "",
        "| bar | J, kg m² (x1e-3) | / fitted | trace RMS, ticks (not fitted) |",
        "|---|---|---|---|",
    ]
    for label, c in b["candidates"].items():
        out.append(f"| {label}{' (named)' if label == b['named'] else ''} | {1e3 * c['inertia']:.3g} | "
                   f"{c['ratio_to_fit']:.2f} | {c['rms_ticks']:.1f} |")
    wb, nb = b["with_bar"], b["without_bar"]
    out += [
        "",
        f"It is the **{b['named']}** bar. Overshoot % / rise ms / peak ms with the fitted bar against the real "
        "runs: " + "; ".join(f"{n[6:]} {cell(wb[n])} against {cell(wb[n], 'real')}" for n in LOAD1) + ". "
        f"Without the bar the model peaks at {_ms(nb[LOAD1[0]]['model']['peak_time'])} ms with "
        f"{nb[LOAD1[0]]['model']['overshoot_pct']:.1f} %. After the first peak the real servo with the bar rings "
        f"faster than any added inertia can make it (trough {_ms(min(c['real']['trough_time'] for c in wb.values()))}-"
        f"{_ms(max(c['real']['trough_time'] for c in wb.values()))} ms, the model's "
        f"{_ms(wb[LOAD1[0]]['model']['trough_time'])} ms), so a fit of the whole trace settles on "
        f"{1e3 * b['whole_window_fit']['load_inertia']:.2f}e-3 kg m², a compromise that matches neither the peak nor "
        "the ring; that residual is named in the design note as what an inertia does not explain.",
        "",
        DOC_END,
    ]
    return "\n".join(out) + "\n"


def update_doc(path: str | Path, section: str) -> None:
    """Replace the section (from its title to DOC_END) in the markdown file, or append it."""
    path = Path(path)
    text = path.read_text()
    if SECTION_TITLE in text and DOC_END in text:
        a = text.index(SECTION_TITLE)
        b = text.index(DOC_END, a) + len(DOC_END)
        rest = text[b:].lstrip("\n")
        text = text[:a] + section + ("\n" + rest if rest else "")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    _write_text(path, text)


def _write_text(path: Path, text: str) -> None:
    """Through a temporary file and a rename: never a partial file."""
    import tempfile

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


# --- the command ---------------------------------------------------------------------------------


def run_command(realdata: str | None, json_path: str | None, doc: str | None, figure: str | None,
                robot_out: str | None, progress=None) -> tuple[dict, list[str]]:
    """`scarab gap ax12a-step`: the study and its outputs; returns (result, summary lines).
    Raises UserError for bad options or missing recordings, before any output is written."""
    from importlib import resources

    from scarabd.cliutil import UserError, check_output_path, write_json_atomic

    for option, path in (("--json", json_path), ("--figure", figure), ("--robot-out", robot_out)):
        try:
            check_output_path(path)
        except UserError as exc:
            raise UserError(f"{option}: {exc}") from None
    if figure is not None and Path(figure).suffix.lower() != ".png":
        raise UserError(f"--figure: {figure} is not a .png file")
    if doc is not None:
        if not Path(doc).is_file():
            raise UserError(f"--doc: {doc}: no such file (the markdown file the section goes into)")
        if figure is None:
            raise UserError("--doc needs --figure: the section embeds the figure")
    folder = Path(realdata) if realdata is not None else default_realdata()
    try:
        load_runs(folder)
    except RealDataMissing as exc:
        raise UserError(str(exc)) from None
    except ValueError as exc:  # a recording that is not a usable Wizard export
        raise UserError(str(exc)) from None
    study = run_study(folder, progress=progress)
    r = study.result
    if figure is not None:
        tmp = Path(figure).with_name(f".{Path(figure).name}.tmp.png")
        write_figure(study, tmp)
        os.replace(tmp, figure)
    if doc is not None:
        rel = os.path.relpath(Path(figure).resolve(), Path(doc).resolve().parent)
        update_doc(doc, section_markdown(r, Path(rel).as_posix()))
    if robot_out is not None:
        default = resources.files("gait").joinpath("robots", "scarab.toml").read_text()
        _write_text(Path(robot_out), calibrated_description(default, study))
    if json_path is not None:
        write_json_atomic(json_path, r)
    held = r["folds"]
    cal = r["calibrated"]
    lines = [
        f"seed servo ({study.seed.supply_voltage:g} V): {r['reproduction']['issue_style']['overshoot_pct']:.1f} % "
        f"overshoot, peak {_ms(r['reproduction']['issue_style']['peak_time'])} ms (as first measured)",
        f"calibrated at {RECORDING_SUPPLY:g} V: " + ", ".join(
            f"{k} {v:.4g} {CONSTANTS[k]}" for k, v in cal["values"].items()),
    ]
    for f in held:
        h = f["held"]
        lines.append(f"  held out {f['held_out']}: overshoot {h['model']['overshoot_pct']:.2f} % (real "
                     f"{h['real']['overshoot_pct']:.2f}), peak {_ms(h['model']['peak_time'])} ms (real "
                     f"{_ms(h['real']['peak_time'])}), trace RMS {h['rms_ticks']:.2f} ticks")
    b = r["bar"]
    lines.append(f"bar: added inertia {b['load_inertia']:.3g} kg m^2 = the {b['named']} bar "
                 f"({b['named_inertia']:.3g} kg m^2); within tolerance: calibrated "
                 f"{r['verdict']['calibrated_within_tolerance']}, held out {r['verdict']['held_out_within_tolerance']}; "
                 f"{r['elapsed_s']:.0f} s")
    return r, lines


# --- logs for the gap tool -----------------------------------------------------------------------

# The logs for `scarab gap` (period, s before and after each step): at 0.01 s each run fills
# two 100-row replay segments, the step and its settling, so the diagnosis's held-out part (every
# third segment) holds the second run's step.
GAP_LOG = (0.01, 0.2, 1.79)


def simulated_log(servo: Servo, runs: Sequence[RealRun], period: float = GAP_LOG[0], before: float = GAP_LOG[1],
                  after: float = GAP_LOG[2]):
    """Our model stepped as each run was, as `scarab log import wizard --period --before
    --after` makes a log of the recordings: its reading every `period` from `before` s ahead of
    the step to `after` s past it, runs one after another with a 1 s hole."""
    from lab.gap.wizard_csv import RUN_GAP_S, ticks_to_rad
    from lab.logio import JointLog

    ts, sets, meas, start = [], [], [], 0.0
    for run in runs:
        sim = simulate_run(servo, run)
        seconds = min(float(run.t_rel[-1]), after)
        grid = -before + np.arange(int(math.floor((seconds + before) / period + 1e-9)) + 1) * period
        reading = np.interp(grid, sim.t, sim.reading, left=float(run.initial))
        reading = np.where(grid <= 0, float(run.initial), reading)
        ts.append(start + grid - grid[0])
        sets.append(ticks_to_rad(np.where(grid < 0, run.initial, run.goal)))
        meas.append(ticks_to_rad(reading))
        start = float(ts[-1][-1] + RUN_GAP_S)
    meta = {"period": f"{period:g}", "source": f"simulated AX-12 (hal.emulator.servo_model) at {servo.supply_voltage:g} V "
            + " ".join(r.name for r in runs), "servo": "AX-12A", "runs": str(len(runs)),
            "goal_ticks": ";".join(str(r.goal) for r in runs)}
    return JointLog(meta=meta, t=np.concatenate(ts), leg=None, joints=("arm",),
                    set=np.concatenate(sets)[:, None], meas=np.concatenate(meas)[:, None])


PLANT_TOML = Path(__file__).parent / "plants" / "ax12a-horn.toml"


def gap_tool(servo: Servo, runs: Sequence[RealRun], realdata: str | Path) -> dict:
    """`scarab gap REAL --reference MODEL --plant lab/gap/plants/ax12a-horn.toml`, in process:
    the bench plant (AX-12 compliance firmware) calibrated on our model's steps (`servo` at its
    table's supply), then asked what differs in the real ones."""
    from lab.gap.bench_plant import load_bench_plant
    from lab.gap.diagnose import diagnose
    from lab.gap.wizard_csv import read_wizard_csv, recordings_to_log

    period, before, after = GAP_LOG
    real, _ = recordings_to_log([read_wizard_csv(Path(realdata) / f"{r.name}.csv") for r in runs],
                                period, before=before, after=after)
    model = simulated_log(servo, runs, period, before, after)
    diag = diagnose(load_bench_plant(PLANT_TOML), real, model, target_name="real", reference_name="model")
    r = diag.result
    v = r["verdict"]
    return {"plant": str(PLANT_TOML.name), "reference_supply_v": servo.supply_voltage,
            "calibration": r["calibration"]["params"],
            "reference_gap_mrad": 1000 * r["calibration"]["reference_gap"]["total"],
            "gap_before_mrad": 1000 * r["gap_before"]["total"], "status": v["status"], "effects": v["effects"],
            "gap_after_mrad": 1000 * v["gap_after"]["total"], "shrink": v["shrink"],
            "candidates": [{"effect": c["effect"], "site": c["site"], "params": c["params"],
                            "gap_after_mrad": 1000 * c["gap_after"]["total"]} for c in r["candidates"][:4]],
            "segments": r["segments"]}
