"""The robot description: a TOML file loaded into frozen dataclasses.

Everything geometric or servo-related that the controller, the world and the bus need is read
from here, so the simulated robot can never drift from the configured one. A bad file raises
`RobotConfigError` naming the key and what is wrong with it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from gait.toml_file import load_toml, parse_toml

LEG_NAMES = ("LF", "LM", "LR", "RF", "RM", "RR")
JOINT_NAMES = ("coxa", "femur", "tibia")
DEFAULT_ROBOT = "scarab.toml"
N_JOINTS = len(LEG_NAMES) * len(JOINT_NAMES)


def joint_name(j: int) -> str:
    """The name of canonical joint j (0..17, leg-major in LEG_NAMES order): 4 -> "LM.femur"."""
    if not 0 <= j < N_JOINTS:
        raise ValueError(f"joint index {j} is outside 0..{N_JOINTS - 1}")
    return f"{LEG_NAMES[j // 3]}.{JOINT_NAMES[j % 3]}"


def leg_joints(leg: int) -> slice:
    """Where leg `leg`'s coxa, femur and tibia sit in an 18-joint array."""
    return slice(3 * leg, 3 * leg + 3)


class RobotConfigError(ValueError):
    """A robot description that cannot be used; the message names the key."""


@dataclass(frozen=True)
class Link:
    length: float  # m, proximal joint to distal joint (or foot)
    com: float  # m, centre of mass from the proximal joint along the link
    mass: float  # kg


@dataclass(frozen=True)
class Joint:
    name: str
    servo_id: int
    sign: int  # +1 or -1: servo rotation direction against the joint convention
    offset: float  # rad, added to the joint angle before conversion to servo ticks
    lower: float  # rad
    upper: float  # rad


@dataclass(frozen=True)
class Leg:
    name: str
    index: int
    mount: tuple[float, float, float]  # coxa axis position in the body frame, m
    yaw: float  # rad, leg-frame x axis direction in the body frame
    bus: str
    joints: tuple[Joint, Joint, Joint]


@dataclass(frozen=True)
class Servo:
    model: str
    model_number: int
    rotor_inertia: float
    viscous_friction: float
    static_friction: float
    gear_ratio: float
    torque_constant: float
    stall_torque: float
    no_load_speed: float
    supply_voltage: float
    compliance_margin: int
    compliance_slope: int
    punch: int
    torque_limit: int

    @property
    def reflected_inertia(self) -> float:
        """Rotor inertia seen at the output shaft, J * N^2 (kg m^2)."""
        return self.rotor_inertia * self.gear_ratio**2

    @property
    def reflected_damping(self) -> float:
        """Motor-side viscous friction seen at the output shaft, B * N^2 (N m s/rad)."""
        return self.viscous_friction * self.gear_ratio**2

    @property
    def reflected_friction(self) -> float:
        """Motor-side static friction seen at the output shaft, F * N (N m)."""
        return self.static_friction * self.gear_ratio


@dataclass(frozen=True)
class Bus:
    name: str
    port: str
    baudrate: int


@dataclass(frozen=True)
class GaitDefaults:
    stand_height: float
    stand_reach: float
    sit_height: float
    sit_reach: float
    max_stride: float
    swing_step: float
    swing_ramp: float
    body_duration: float
    stand_duration: float
    search_depth: float
    swing_height: float
    triangle_circumradius: float
    max_level_tilt: float


@dataclass(frozen=True)
class Robot:
    name: str
    body_mass: float
    body_size: tuple[float, float, float]
    foot_radius: float
    coxa: Link
    femur: Link
    tibia: Link
    servo: Servo
    buses: tuple[Bus, ...]
    legs: tuple[Leg, ...]
    gait: GaitDefaults

    def leg(self, name: str) -> Leg:
        for leg in self.legs:
            if leg.name == name:
                return leg
        raise KeyError(f"unknown leg {name!r}; legs are {', '.join(LEG_NAMES)}")

    @property
    def links(self) -> tuple[Link, Link, Link]:
        return (self.coxa, self.femur, self.tibia)

    @property
    def total_mass(self) -> float:
        return self.body_mass + len(self.legs) * sum(link.mass for link in self.links)


# --- parsing -------------------------------------------------------------------------------


def _get(table: dict[str, Any], key: str, where: str) -> Any:
    if not isinstance(table, dict):
        raise RobotConfigError(f"{where}: expected a table")
    if key not in table:
        raise RobotConfigError(f"{where}.{key}: missing" if where else f"{key}: missing")
    return table[key]


def _number(table, key, where, *, positive=False, minimum=None) -> float:
    value = _get(table, key, where)
    name = f"{where}.{key}" if where else key
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RobotConfigError(f"{name}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise RobotConfigError(f"{name}: must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise RobotConfigError(f"{name}: must be >= {minimum}, got {value!r}")
    return float(value)


def _integer(table, key, where, lo, hi) -> int:
    value = _get(table, key, where)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise RobotConfigError(f"{where}.{key}: expected an integer in [{lo}, {hi}], got {value!r}")
    return value


def _vector(table, key, where, n) -> tuple[float, ...]:
    value = _get(table, key, where)
    ok = isinstance(value, list) and len(value) == n and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value
    )
    if not ok:
        raise RobotConfigError(f"{where}.{key}: expected a list of {n} numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _link(data, name) -> Link:
    where = f"links.{name}"
    table = _get(_get(data, "links", ""), name, "links")
    link = Link(
        length=_number(table, "length", where, positive=True),
        com=_number(table, "com", where, minimum=0.0),
        mass=_number(table, "mass", where, positive=True),
    )
    if link.com > link.length:
        raise RobotConfigError(f"{where}.com: {link.com} lies beyond the link length {link.length}")
    return link


def _servo(data) -> Servo:
    t = _get(data, "servo", "")
    w = "servo"
    return Servo(
        model=str(_get(t, "model", w)),
        model_number=_integer(t, "model_number", w, 0, 65535),
        rotor_inertia=_number(t, "rotor_inertia", w, positive=True),
        viscous_friction=_number(t, "viscous_friction", w, minimum=0.0),
        static_friction=_number(t, "static_friction", w, minimum=0.0),
        gear_ratio=_number(t, "gear_ratio", w, positive=True),
        torque_constant=_number(t, "torque_constant", w, positive=True),
        stall_torque=_number(t, "stall_torque", w, positive=True),
        no_load_speed=_number(t, "no_load_speed", w, positive=True),
        supply_voltage=_number(t, "supply_voltage", w, positive=True),
        compliance_margin=_integer(t, "compliance_margin", w, 0, 254),
        compliance_slope=_integer(t, "compliance_slope", w, 1, 254),
        punch=_integer(t, "punch", w, 0, 1023),
        torque_limit=_integer(t, "torque_limit", w, 0, 1023),
    )


def _buses(data) -> tuple[Bus, ...]:
    table = _get(data, "buses", "")
    if not isinstance(table, dict) or not table:
        raise RobotConfigError("buses: expected at least one [buses.NAME] table")
    buses = []
    for name, t in table.items():
        w = f"buses.{name}"
        port = _get(t, "port", w)
        if not isinstance(port, str) or not port:
            raise RobotConfigError(f"{w}.port: expected a device path, got {port!r}")
        buses.append(Bus(name, port, _integer(t, "baudrate", w, 9600, 4_500_000)))
    return tuple(buses)


def _leg(t, i, bus_names) -> Leg:
    w = f"legs[{i}]"
    name = _get(t, "name", w)
    if name not in LEG_NAMES:
        raise RobotConfigError(f"{w}.name: {name!r} is not one of {', '.join(LEG_NAMES)}")
    w = f"legs[{i}] ({name})"
    bus = _get(t, "bus", w)
    if bus not in bus_names:
        raise RobotConfigError(f"{w}.bus: {bus!r} is not a configured bus ({', '.join(bus_names)})")
    ids = _get(t, "servo_ids", w)
    if not (isinstance(ids, list) and len(ids) == 3 and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 253 for v in ids)):
        raise RobotConfigError(f"{w}.servo_ids: expected 3 servo IDs in [0, 253], got {ids!r}")
    signs = _get(t, "sign", w)
    if not (isinstance(signs, list) and len(signs) == 3 and all(s in (1, -1) and not isinstance(s, bool) for s in signs)):
        raise RobotConfigError(f"{w}.sign: expected 3 values, each 1 or -1, got {signs!r}")
    offsets = _vector(t, "offset", w, 3)
    limits = _get(t, "limits", w)
    joints = []
    for j, jname in enumerate(JOINT_NAMES):
        lim = _vector(limits, jname, f"{w}.limits", 2)
        if not lim[0] < lim[1]:
            raise RobotConfigError(f"{w}.limits.{jname}: expected [lower, upper] with lower < upper, got {list(lim)}")
        if lim[0] < -2.6 or lim[1] > 2.6:
            raise RobotConfigError(f"{w}.limits.{jname}: {list(lim)} exceeds the AX-12 range of +-2.6 rad")
        joints.append(Joint(jname, ids[j], signs[j], offsets[j], lim[0], lim[1]))
    mount = _vector(t, "mount", w, 3)
    yaw = math.radians(_number(t, "yaw_deg", w))
    return Leg(name, i, mount, yaw, bus, tuple(joints))


def _gait(data) -> GaitDefaults:
    t = _get(data, "gait", "")
    fields = GaitDefaults.__dataclass_fields__
    values = {k: _number(t, k, "gait", positive=True) for k in fields}
    g = GaitDefaults(**values)
    if g.sit_height >= g.stand_height:
        raise RobotConfigError("gait.sit_height: must be below gait.stand_height")
    return g


def parse_robot(data: dict[str, Any]) -> Robot:
    """Build a Robot from parsed TOML, validating every key."""
    r = _get(data, "robot", "")
    buses = _buses(data)
    leg_tables = _get(data, "legs", "")
    if not isinstance(leg_tables, list) or len(leg_tables) != 6:
        raise RobotConfigError(f"legs: expected 6 [[legs]] tables, got {len(leg_tables) if isinstance(leg_tables, list) else leg_tables!r}")
    legs = [_leg(t, i, [b.name for b in buses]) for i, t in enumerate(leg_tables)]
    names = [leg.name for leg in legs]
    if sorted(names) != sorted(LEG_NAMES):
        raise RobotConfigError(f"legs: each of {', '.join(LEG_NAMES)} must appear once, got {names}")
    ids = [j.servo_id for leg in legs for j in leg.joints]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise RobotConfigError(f"legs.servo_ids: duplicate servo IDs {dup}")
    # Store legs in the canonical order so index == LEG_NAMES.index(name) everywhere.
    legs.sort(key=lambda leg: LEG_NAMES.index(leg.name))
    legs = [Leg(leg.name, i, leg.mount, leg.yaw, leg.bus, leg.joints) for i, leg in enumerate(legs)]
    size = _vector(r, "body_size", "robot", 3)
    if min(size) <= 0:
        raise RobotConfigError(f"robot.body_size: every extent must be > 0, got {list(size)}")
    return Robot(
        name=str(_get(r, "name", "robot")),
        body_mass=_number(r, "body_mass", "robot", positive=True),
        body_size=size,
        foot_radius=_number(r, "foot_radius", "robot", positive=True),
        coxa=_link(data, "coxa"),
        femur=_link(data, "femur"),
        tibia=_link(data, "tibia"),
        servo=_servo(data),
        buses=buses,
        legs=tuple(legs),
        gait=_gait(data),
    )


def load_robot(path: str | Path | None = None) -> Robot:
    """Load a robot description; None loads the SCARAB default shipped with the package."""
    if path is None:
        where = f"<default {DEFAULT_ROBOT}>"
        text = resources.files("gait").joinpath("robots", DEFAULT_ROBOT).read_text()
        data = parse_toml(text, where, RobotConfigError)
    else:
        where = str(path)
        data = load_toml(path, RobotConfigError)
    try:
        return parse_robot(data)
    except RobotConfigError as exc:
        raise RobotConfigError(f"{where}: {exc}") from None
