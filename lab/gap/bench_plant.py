"""A single-joint bench plant for `scarab gap`: a position servo swinging a mass on an arm.

Described by a small TOML file (`lab/gap/plants/xl330-pendulum.toml` is the XL-330 of the
Rhoban BAM pendulum bench, `lab/gap/plants/ax12a-horn.toml` an AX-12A turning its horn);
`load_bench_plant(path)` returns a `Plant` (lab/gap/plant.py).
Physics: the servo model of BAM (Duclusaud et al., arXiv:2410.08650), all segments at once.
The TOML's [servo] `firmware` chooses how the servo turns position error into duty:
`p-duty` (default, BAM's servos: duty = kp * error_gain * error) or `ax12-compliance` (the
AX-12's compliance curve of the integer error of its 10-bit reading, margin/slope/punch/torque
limit, hal.emulator.servo_model.compliance_duty: the world's own curve).
With p-duty the P gain `kp` comes from each segment's log header; the TOML's kp is the fallback. Nominal
model = Coulomb + viscous friction (BAM's M1), calibrated on kt, R, armature, coulomb and
viscous; effects at site `arm` (`delay` at `all`): DESIGN 5.3 plus `stribeck_friction` and
`load_friction`.

The equations and the backlash: docs/design/bench-plant.md ("The plant").
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from lab.gap.bam import parse_kp_by_time
from lab.gap.checks import GapInputError
from lab.gap.plant import Effects, EffectSite, ParamSpec, Segment

G = 9.81
BACKLASH_TORQUE_SCALE = 0.01  # N.m over which the gear changes flank (smooths the sign)
MAX_SPEED = 100.0  # rad/s, a numerical guard only
MAX_SEEN_LOGS = 8
_CALIBRATION_UNITS = {"kt": "N.m/A", "R": "ohm", "armature": "kg.m^2", "coulomb": "N.m", "viscous": "N.m.s/rad"}
_CALIBRATION_NAMES = tuple(_CALIBRATION_UNITS)
FIRMWARES = ("p-duty", "ax12-compliance")
AX12_FACTORY_COMPLIANCE = (1, 32, 32, 1023)  # margin (ticks), slope (ticks), punch, torque limit


# Structure parameters beyond M1 that a calibration may carry (the reference's ladder,
# lab/gap/ladder.py, folds its winner into the nominal plant this way), at their neutral value
# when absent. `load_mu_ext` (NaN: = load_mu) is BAM's directional term; the compliance keys
# (NaN: the TOML's registers) are the AX-12 curve as fitted. Effects act on top of them.
STRUCTURE_DEFAULTS = {"stribeck": 0.0, "stribeck_v": 0.2, "load_mu": 0.0, "load_mu_ext": math.nan, "backlash": 0.0,
                      "delay": 0.0, "duty_gain": 1.0, "torque_limit": math.inf, "offset": 0.0,
                      "compliance_margin": math.nan, "compliance_slope": math.nan, "punch": math.nan}


class BenchPlantError(ValueError):
    """A bench plant description that cannot be used; str() names the file and the key."""


PAYLOAD_KEEP = 0.2  # a payload leaves at least this share of the arm's own inertia and gravity moment


def _effect_sites(joint: str, mass: float, length: float, arm_mass: float) -> tuple[EffectSite, ...]:
    """The candidates and their bounds. Every point inside the bounds is a physical plant: a
    payload sits up to twice the arm's length out, and a negative one (mass taken away) takes
    at most 1 - PAYLOAD_KEEP of the arm's own inertia and gravity moment even there; frictions,
    springs, plays and delays are not negative."""
    P = ParamSpec
    reach = 2 * length
    inertia = mass * length ** 2 + arm_mass * length ** 2 / 3
    moment = (mass + arm_mass / 2) * length
    removable = (1 - PAYLOAD_KEEP) * min(inertia / reach ** 2, moment / reach)
    return (
        EffectSite("payload", joint, (P("mass", -removable, 0.5, 0.0, "kg"), P("position", 0.0, reach, length, "m"))),
        EffectSite("spring", joint, (P("stiffness", 0.0, 2.0, 0.0, "N.m/rad"), P("rest", -1.6, 1.6, 0.0, "rad"))),
        EffectSite("backlash", joint, (P("play", 0.0, 0.1, 0.0, "rad"),)),
        EffectSite("coulomb_friction", joint, (P("torque", 0.0, 0.3, 0.0, "N.m"),)),
        EffectSite("viscous_friction", joint, (P("damping", 0.0, 0.5, 0.0, "N.m.s/rad"),)),
        EffectSite("gain", joint, (P("factor", 0.05, 3.0, 1.0, ""),)),  # down to 1/20: a P-gain register set 8x lower
        EffectSite("torque_limit", joint, (P("torque", 0.05, 2.0, 2.0, "N.m"),)),
        EffectSite("delay", "all", (P("delay", 0.0, 0.05, 0.0, "s"),)),
        # a link offset (the loop closes on the reading; gravity sees the reading minus it),
        # as the leg plant's `offset`; a reading-only offset is not a candidate here
        EffectSite("offset", joint, (P("offset", -0.1, 0.1, 0.0, "rad"),)),
        EffectSite("stribeck_friction", joint, (P("torque", 0.0, 0.3, 0.0, "N.m"), P("velocity", 0.01, 1.0, 0.2, "rad/s"))),
        EffectSite("load_friction", joint, (P("coefficient", 0.0, 0.5, 0.0, ""),)),
    )


@dataclass(frozen=True)
class BenchPlant:
    """A servo on a pendulum bench; implements lab.gap.plant.Plant."""

    name: str
    joint: str
    period: float
    substeps: int
    kp: float
    error_gain: float
    max_duty: float
    vin: float
    mass: float
    length: float
    arm_mass: float
    calibration: tuple[ParamSpec, ...]
    resolution: float = 2 * math.pi / 4096  # rad per encoder count (read by the diagnosis)
    firmware: str = "p-duty"  # one of FIRMWARES
    compliance: tuple[int, int, int, int] = AX12_FACTORY_COMPLIANCE  # ax12-compliance: margin, slope, punch, TL
    # Logs seen by check_log: (their set array, their header). Segments carry no header when
    # the framework cuts them without copying the log's meta into Segment.info, so the P-gain
    # of a segment is found through the log array its `set` is a view of.
    _seen_logs: list = field(default_factory=list, compare=False, repr=False)

    @property
    def joints(self) -> tuple[str, ...]:
        return (self.joint,)

    def calibration_params(self) -> tuple[ParamSpec, ...]:
        return self.calibration

    def effect_sites(self) -> tuple[EffectSite, ...]:
        return _effect_sites(self.joint, self.mass, self.length, self.arm_mass)

    @property
    def compliance_firmware(self) -> bool:
        return self.firmware == "ax12-compliance"

    def describe(self) -> str:
        if self.compliance_firmware:
            margin, slope, punch, tl = self.compliance
            servo = f"AX-12 compliance firmware (margin {margin}, slope {slope}, punch {punch}, torque limit {tl}"
        else:
            servo = f"servo (kp register from each log, else {self.kp:g}"
        return (f"bench plant {self.name}: {servo}; {self.vin:g} V) swinging {self.mass:g} kg at {self.length:g} m, "
                f"{self.substeps} steps per {self.period:g} s sample")

    def check_log(self, log) -> list[str]:
        if log.joints != self.joints:
            raise GapInputError(f"the log's joints {','.join(log.joints)} are not this bench plant's ({self.joint})")
        if self.compliance_firmware:  # no P-gain register: the compliance settings are the plant's
            return []
        if "kp_by_time" in log.meta:
            try:
                parse_kp_by_time(log.meta["kp_by_time"])
            except ValueError as exc:
                raise GapInputError(f"header: {exc}") from None
        elif log.meta.get("kp", "").lower() == "mixed":
            raise GapInputError("header: kp=mixed without kp_by_time=; which segment has which P-gain is unknown")
        elif "kp" in log.meta:
            try:
                if not float(log.meta["kp"]) > 0:
                    raise ValueError
            except ValueError:
                raise GapInputError(f"header: kp={log.meta['kp']!r} is not a positive number") from None
        self._seen_logs.append((log.set, dict(log.meta)))
        del self._seen_logs[:-MAX_SEEN_LOGS]
        warnings = []
        if "kp_by_time" not in log.meta and "kp" not in log.meta:
            warnings.append(f"the log header has no kp=; every segment is replayed at the plant's kp={self.kp:g}")
        for key, ours in (("mass", self.mass), ("length", self.length)):
            try:
                theirs = float(log.meta[key])
            except (KeyError, ValueError):
                continue
            if not math.isclose(theirs, ours, rel_tol=0.02):
                warnings.append(f"the log's {key}={theirs:g} differs from the plant's {ours:g}")
        return warnings

    # --- replay --------------------------------------------------------------------------

    def gravity_load(self, q: np.ndarray) -> np.ndarray:
        """(n, 1) gravity torque on the arm at angles q (N*m, nominal load), for localisation."""
        mgl = (self.mass + self.arm_mass / 2) * self.length * G
        return -mgl * np.sin(np.asarray(q, dtype=float).reshape(-1, 1))

    def segment_kp(self, segment: Segment) -> float:
        """The P-gain register in force during `segment` (from the log header it came from)."""
        info = segment.info or {}
        if "kp_by_time" not in info and "kp" not in info:
            for array, meta in reversed(self._seen_logs):
                if np.shares_memory(array, segment.set):
                    info = meta
                    break
        if "kp_by_time" in info:
            try:
                marks = parse_kp_by_time(str(info["kp_by_time"]))
            except ValueError as exc:
                raise GapInputError(f"segment at t={segment.t0:g}: {exc}") from None
            kp = marks[0][1]
            for t, value in marks:
                if t <= segment.t0 + 1e-9:
                    kp = value
            return kp
        if "kp" in info and str(info["kp"]) != "mixed":
            try:
                return float(info["kp"])
            except ValueError:
                raise GapInputError(f"segment at t={segment.t0:g}: kp={info['kp']!r} is not a number") from None
        return self.kp

    def simulate(self, segments: Sequence[Segment], calibration: Mapping[str, float],
                 effects: Effects) -> list[np.ndarray]:
        return self.simulate_variants(segments, [(calibration, effects)])[0]

    def simulate_many(self, segments: Sequence[Segment], calibration: Mapping[str, float],
                      effect_sets: Sequence[Effects]) -> list[list[np.ndarray]]:
        """`simulate` for several effect sets in one vectorised pass (the framework's fit)."""
        return self.simulate_variants(segments, [(calibration, e) for e in effect_sets])

    def simulate_variants(self, segments: Sequence[Segment],
                          variants: Sequence[tuple[Mapping[str, float], Effects]]) -> list[list[np.ndarray]]:
        """`simulate` for several (calibration, effects) variants in one vectorised pass (a
        joint fit's finite-difference Jacobian needs one replay per parameter)."""
        if not segments or not variants:
            return [[] for _ in variants]
        lens = np.array([len(s) for s in segments])
        if (lens < 1).any():
            raise ValueError("a segment has no samples")
        n = int(lens.max())
        s_count = len(segments)
        goal = np.empty((s_count, n))
        for i, s in enumerate(segments):
            if s.set.shape != (len(s), 1) or s.meas.shape != (len(s), 1):
                raise ValueError(f"segment {i}: set/meas must be (n, 1) for the single joint {self.joint}")
            goal[i, : len(s)] = s.set[:, 0]
            goal[i, len(s):] = s.set[-1, 0]  # padding, cut from the output
        q0 = np.array([s.meas[0, 0] for s in segments])
        dq0 = np.array([_start_speed(s, self.period) for s in segments])
        kp = np.array([self.segment_kp(s) for s in segments])

        params = [self._resolve(cal, eff) for cal, eff in variants]
        v_count = len(params)
        batch = {k: np.repeat([p[k] for p in params], s_count) for k in params[0]}
        y = _rollout(np.tile(goal, (v_count, 1)), np.tile(q0, v_count), np.tile(dq0, v_count),
                     np.tile(kp, v_count), batch, self)
        y = y.reshape(v_count, s_count, n)
        return [[y[v, i, : lens[i]].reshape(-1, 1).copy() for i in range(s_count)] for v in range(v_count)]

    def _resolve(self, calibration: Mapping[str, float], effects: Effects) -> dict[str, float]:
        """Calibration and effects folded into the plain numbers the integrator uses."""
        cal = {p.name: float(calibration.get(p.name, p.start)) for p in self.calibration}
        unknown = set(calibration) - set(cal) - set(STRUCTURE_DEFAULTS)
        if unknown:
            raise ValueError(f"unknown calibration parameter(s) {', '.join(sorted(unknown))}")
        nominal = {k: float(calibration.get(k, d)) for k, d in STRUCTURE_DEFAULTS.items()}
        if math.isnan(nominal["load_mu_ext"]):
            nominal["load_mu_ext"] = nominal["load_mu"]
        for k, reg in zip(("compliance_margin", "compliance_slope", "punch"), self.compliance):
            if math.isnan(nominal[k]):
                nominal[k] = float(reg)
        p = dict(cal, **nominal, spring_k=0.0, spring_k_rest=0.0, stribeck2=0.0, stribeck2_v=0.2,
                 mgl=(self.mass + self.arm_mass / 2) * self.length * G,
                 inertia=self.mass * self.length ** 2 + self.arm_mass * self.length ** 2 / 3)
        p["gain"] = p.pop("duty_gain")
        offered = {site.key: site for site in self.effect_sites()}
        seen = set()
        for site, values in effects:
            if site.key not in offered:
                raise ValueError(f"bench plant {self.name} cannot model {site.key}")
            if site.key in seen:
                raise ValueError(f"effect {site.key} given twice")
            seen.add(site.key)
            v = [float(x) for x in values]
            if len(v) != len(offered[site.key].params):
                raise ValueError(f"{site.key} takes {len(offered[site.key].params)} value(s), got {len(v)}")
            e = site.effect
            if e == "payload":
                p["mgl"] += v[0] * v[1] * G
                p["inertia"] += v[0] * v[1] ** 2
            elif e == "spring":
                p["spring_k"], p["spring_k_rest"] = v[0], v[0] * v[1]
            elif e == "backlash":
                p["backlash"] += v[0]
            elif e == "coulomb_friction":
                p["coulomb"] += v[0]
            elif e == "viscous_friction":
                p["viscous"] += v[0]
            elif e == "gain":
                p["gain"] *= v[0]
            elif e == "torque_limit":
                p["torque_limit"] = v[0]
            elif e == "delay":
                p["delay"] += v[0]
            elif e == "offset":
                p["offset"] += v[0]
            elif e == "stribeck_friction":  # a second term beside a nominal one
                p["stribeck2"], p["stribeck2_v"] = v[0], v[1]
            elif e == "load_friction":
                p["load_mu"] += v[0]
                p["load_mu_ext"] += v[0]
        p["inertia"] += p["armature"]
        odd = sorted(k for k, x in p.items() if not (math.isfinite(x) or (k == "torque_limit" and x == math.inf)))
        if odd:
            raise ValueError(f"bench plant {self.name}: {', '.join(odd)} not finite")
        if p["inertia"] <= 1e-6:
            raise ValueError(f"the arm's inertia {p['inertia']:g} kg.m^2 is not positive (payload too negative)")
        if p["mgl"] < 0:
            raise ValueError(f"the arm's gravity moment {p['mgl']:g} N.m is negative (payload too negative)")
        return p


START_ROWS = 3  # the start speed: a line through the readings this many rows either side of row 0


def _start_speed(segment: Segment, period: float) -> float:
    """The arm's speed at row 0: the slope of a line through the readings from START_ROWS rows
    before it (the segment's history, same run) to START_ROWS after. A two-point difference of
    12-bit readings 5 ms apart is off by ~0.15 rad/s RMS, which the lightly damped pendulum
    carries as a swing of several mrad: on a synthetic XL-330 reference the true model's replay
    RMSE is 5.0 mrad with it, 1.7 with this line (1.5 from the exact speed; the quantisation
    floor is 0.44). docs/design/gap-ladder.md, "The floor"."""
    before = segment.before_meas
    hist = before[-START_ROWS:, 0] if before is not None and len(before) else np.empty(0)
    y = np.r_[hist, segment.meas[:START_ROWS + 1, 0]]
    if len(y) < 2:
        return 0.0
    x = np.arange(len(y)) - len(hist) - 0.0
    x = x - x.mean()
    return float(np.dot(x, y - y.mean()) / np.dot(x, x) / period)


def _delayed(goal: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """goal[:, k - shift] by linear interpolation, per row (shift in samples, >= 0); the
    command before the segment's first row is taken to be its first row."""
    n = goal.shape[1]
    if not np.any(shift):
        return goal
    pos = np.clip(np.arange(n)[None, :] - shift[:, None], 0.0, n - 1)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, n - 1)
    frac = pos - i0
    return (1 - frac) * np.take_along_axis(goal, i0, 1) + frac * np.take_along_axis(goal, i1, 1)


def _compliance_curve(plant: BenchPlant) -> np.ndarray:
    """Duty for every integer error -1023..1023 of the AX-12 firmware (index error + 1023)."""
    from hal.emulator.servo_model import compliance_duty

    margin, slope, punch, tl = plant.compliance
    return compliance_duty(np.arange(-1023, 1024), margin, margin, slope, slope, punch, tl)


def _compliance_tables(registers, torque_limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-row compliance curves (a fit of margin, slope and punch): one table of the duty for
    every integer error -1023..1023 per distinct register set, and each row's table index."""
    from hal.emulator.servo_model import compliance_duty

    rows = np.stack([np.broadcast_to(np.round(r), registers[0].shape) for r in registers], axis=1)
    sets, index = np.unique(rows, axis=0, return_inverse=True)
    errors = np.arange(-1023, 1024)
    tables = np.stack([compliance_duty(errors, m, m, sl, sl, pu, torque_limit) for m, sl, pu in sets])
    return tables, index.reshape(-1)


def _rollout(goal, q0, dq0, kp, p: Mapping[str, np.ndarray], plant: BenchPlant) -> np.ndarray:
    """Free-run replay of B rows at once; returns the measured angle y, (B, N)."""
    b_count, n = goal.shape
    h = plant.period / plant.substeps
    g_eff = _delayed(goal, p["delay"] / plant.period)
    pgain = p["gain"] * kp * plant.error_gain
    curve = _compliance_curve(plant) if plant.compliance_firmware else None
    registers = None  # per-row compliance registers (a calibration that fits them), else the table
    if curve is not None:
        gain, res = p["gain"], plant.resolution
        regs = [np.asarray(p[k], dtype=float) for k in ("compliance_margin", "compliance_slope", "punch")]
        if any(np.any(r != c) for r, c in zip(regs, plant.compliance)):
            registers = _compliance_tables(regs, plant.compliance[3])
    kt_r = p["kt"] / p["R"]
    drive = kt_r * plant.vin
    emf = p["kt"] * kt_r
    inertia, mgl, offset = p["inertia"], p["mgl"], p["offset"]
    half_play = p["backlash"] / 2
    has_play = bool(np.any(half_play))
    tlim = p["torque_limit"]
    has_tlim = bool(np.any(np.isfinite(tlim)))
    spring_k, spring_kr = p["spring_k"], p["spring_k_rest"]
    coulomb, viscous = p["coulomb"], p["viscous"]
    stribeck, inv_vs = p["stribeck"], 1.0 / p["stribeck_v"]
    has_stribeck = bool(np.any(stribeck))
    stribeck2, inv_vs2 = p["stribeck2"], 1.0 / p["stribeck2_v"]
    has_stribeck2 = bool(np.any(stribeck2))
    load_mu, load_mu_ext = p["load_mu"], p["load_mu_ext"]
    has_load = bool(np.any(load_mu) or np.any(load_mu_ext))
    directional = bool(np.any(load_mu_ext != load_mu))
    i_over_h = inertia / h
    max_duty = plant.max_duty

    out = np.empty((b_count, n))
    q = q0.astype(float).copy()
    dq = dq0.astype(float).copy()
    tau_m = np.zeros(b_count)
    if has_play:
        # start on the flank gravity loads, so y(0) = meas[0]
        tau_m = mgl * np.sin(q0 - offset)
        q = q + half_play * np.tanh(tau_m / BACKLASH_TORQUE_SCALE)
    y = q0.astype(float).copy()
    out[:, 0] = y
    for k in range(n - 1):
        target = g_eff[:, k]
        for _ in range(plant.substeps):
            if has_play:
                y = q - half_play * np.tanh(tau_m / BACKLASH_TORQUE_SCALE)
            else:
                y = q
            if curve is None:
                duty = np.clip(pgain * (target - y), -max_duty, max_duty)
            else:  # the integer error of the 10-bit reading through the compliance curve
                error = np.clip(np.floor(target / res + 0.5) - np.floor(y / res + 0.5), -1023, 1023)
                if registers is None:
                    drive_duty = curve[error.astype(np.int64) + 1023]
                else:
                    drive_duty = registers[0][registers[1], error.astype(np.int64) + 1023]
                duty = np.clip(gain * drive_duty, -max_duty, max_duty)
            tau_m = drive * duty - emf * dq
            if has_tlim:
                tau_m = np.clip(tau_m, -tlim, tlim)
            phys = y - offset
            tau_e = -mgl * np.sin(phys) - (spring_k * phys - spring_kr)
            budget = coulomb + viscous * np.abs(dq)
            if has_stribeck:
                budget = budget + stribeck * np.exp(-np.square(dq * inv_vs))
            if has_stribeck2:
                budget = budget + stribeck2 * np.exp(-np.square(dq * inv_vs2))
            net = tau_m + tau_e
            if directional:  # BAM's directional term: external and motor side weighted apart
                budget = budget + np.abs(load_mu_ext * tau_e - load_mu * tau_m)
            elif has_load:
                budget = budget + load_mu * np.abs(tau_e - tau_m)
            tau_stop = i_over_h * dq + net
            net = net - np.sign(tau_stop) * np.minimum(np.abs(tau_stop), budget)
            dq = np.clip(dq + net / inertia * h, -MAX_SPEED, MAX_SPEED)
            q = q + dq * h
        out[:, k + 1] = q - half_play * np.tanh(tau_m / BACKLASH_TORQUE_SCALE) if has_play else q
    return out


# --- the TOML description ------------------------------------------------------------------


def _number(table: Mapping, key: str, where: str, *, positive: bool = True, default=None) -> float:
    if key not in table:
        if default is not None:
            return float(default)
        raise BenchPlantError(f"{where}: missing key {key!r}")
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BenchPlantError(f"{where}: {key} must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise BenchPlantError(f"{where}: {key} must be positive, got {v!r}")
    return float(v)


def _arm_mass(load: Mapping, where: str) -> float:
    v = _number(load, "arm_mass", f"{where} [load]", positive=False, default=0.0)
    if v < 0:
        raise BenchPlantError(f"{where} [load]: arm_mass must be >= 0, got {v!r}")
    return v


def parse_bench_plant(doc: Mapping, where: str) -> BenchPlant:
    """Validate a decoded bench-plant TOML document."""
    for section in ("plant", "servo", "load", "calibration"):
        if not isinstance(doc.get(section), dict):
            raise BenchPlantError(f"{where}: missing [{section}] table")
    plant, servo, load, cal = doc["plant"], doc["servo"], doc["load"], doc["calibration"]
    name = plant.get("name", Path(where).stem)
    joint = plant.get("joint", "arm")
    if not isinstance(joint, str) or not joint.isidentifier():
        raise BenchPlantError(f"{where}: [plant] joint must be an identifier, got {joint!r}")
    substeps = plant.get("substeps", 2)
    if isinstance(substeps, bool) or not isinstance(substeps, int) or not 1 <= substeps <= 50:
        raise BenchPlantError(f"{where}: [plant] substeps must be an integer in [1, 50], got {substeps!r}")
    specs = []
    for key in _CALIBRATION_NAMES:
        v = cal.get(key)
        if (not isinstance(v, list) or len(v) != 3
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
            raise BenchPlantError(f"{where}: [calibration] {key} must be [start, lo, hi], got {v!r}")
        start, lo, hi = (float(x) for x in v)
        if not lo <= start <= hi:
            raise BenchPlantError(f"{where}: [calibration] {key}: start {start:g} outside [{lo:g}, {hi:g}]")
        if key in ("kt", "R", "armature") and lo <= 0:
            raise BenchPlantError(f"{where}: [calibration] {key}: lower bound must be positive")
        if key in ("coulomb", "viscous") and lo < 0:
            raise BenchPlantError(f"{where}: [calibration] {key}: lower bound must be >= 0")
        specs.append(ParamSpec(key, lo, hi, start, _CALIBRATION_UNITS[key]))
    extra = set(cal) - set(_CALIBRATION_NAMES)
    if extra:
        raise BenchPlantError(f"{where}: [calibration] unknown key(s) {', '.join(sorted(extra))}")
    firmware = servo.get("firmware", "p-duty")
    if firmware not in FIRMWARES:
        raise BenchPlantError(f"{where}: [servo] firmware must be one of {', '.join(FIRMWARES)}, got {firmware!r}")
    compliance = AX12_FACTORY_COMPLIANCE
    if firmware == "ax12-compliance":
        compliance = tuple(_register(servo, key, default, lo, hi, where) for key, default, lo, hi in
                           (("compliance_margin", 1, 0, 254), ("compliance_slope", 32, 1, 254),
                            ("punch", 32, 0, 1023), ("torque_limit", 1023, 0, 1023)))
    p_duty = firmware == "p-duty"
    return BenchPlant(
        name=str(name), joint=joint, period=_number(plant, "period", f"{where} [plant]"),
        substeps=substeps, kp=_number(servo, "kp", f"{where} [servo]", default=None if p_duty else 1.0),
        error_gain=_number(servo, "error_gain", f"{where} [servo]", default=None if p_duty else 1.0),
        max_duty=_number(servo, "max_duty", f"{where} [servo]", default=1.0),
        vin=_number(servo, "vin", f"{where} [servo]"),
        mass=_number(load, "mass", f"{where} [load]"), length=_number(load, "length", f"{where} [load]"),
        arm_mass=_arm_mass(load, where),
        calibration=tuple(specs),
        resolution=_number(servo, "resolution", f"{where} [servo]", default=2 * math.pi / 4096),
        firmware=firmware, compliance=compliance,
    )


def _register(table: Mapping, key: str, default: int, lo: int, hi: int, where: str) -> int:
    """An AX-12 control-table value of the [servo] table (an integer in [lo, hi])."""
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise BenchPlantError(f"{where}: [servo] {key} must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def load_bench_plant(path: str | Path) -> BenchPlant:
    """Read a bench-plant TOML file. Raises BenchPlantError (a ValueError) for any problem."""
    where = str(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as exc:
        raise BenchPlantError(f"{where}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BenchPlantError(f"{where}: not valid TOML: {exc}") from None
    return parse_bench_plant(doc, where)
