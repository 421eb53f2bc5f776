"""The DESIGN section 5.3 effect vocabulary: leg modifications the world can apply.

Spec strings are `EFFECT:SITE:P1[,P2]`, e.g. `payload:tibia:+0.031` or `backlash:LF.tibia:0.02`.
SITE is a joint/link name (coxa | femur | tibia: on every leg), `LEG.name` for one leg, or
`all`. Effects: payload, spring, backlash, coulomb_friction, viscous_friction, gain,
torque_limit, delay, offset (the link sits off: sensor and loop agree), reading_offset (the
reported angle is off, the loop is not); parameters are SI. Everything here is pure: parsing, validation
and description. The world applies effects.

Each effect's parameters: docs/design/emulator.md ("Effects").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

from gait.robot import JOINT_NAMES, LEG_NAMES, Robot, load_robot

MAX_DELAY = 1.0  # s; the servo model's delay line is sized for it
MAX_BACKLASH = 0.5  # rad
MAX_OFFSET = 1.0  # rad


@dataclass(frozen=True)
class EffectKind:
    name: str
    site: str  # "link", "joint" or "all"
    params: tuple[str, ...]  # parameter names with units, for messages
    required: int  # how many parameters must be given (the rest have defaults)


KINDS: dict[str, EffectKind] = {
    k.name: k
    for k in (
        EffectKind("payload", "link", ("mass kg", "position m"), 1),
        EffectKind("spring", "joint", ("stiffness N*m/rad", "rest angle rad"), 1),
        EffectKind("backlash", "joint", ("free play rad",), 1),
        EffectKind("coulomb_friction", "joint", ("friction N*m",), 1),
        EffectKind("viscous_friction", "joint", ("damping N*m*s/rad",), 1),
        EffectKind("gain", "joint", ("factor",), 1),
        EffectKind("torque_limit", "joint", ("torque N*m",), 1),
        EffectKind("delay", "all", ("delay s",), 1),
        EffectKind("offset", "joint", ("offset rad",), 1),
        EffectKind("reading_offset", "joint", ("offset rad",), 1),
    )
}


def _site_parts(site: str) -> tuple[str | None, str]:
    """'tibia' -> (None, 'tibia'); 'LF.tibia' -> ('LF', 'tibia'); 'all' -> (None, 'all')."""
    if "." in site:
        leg, name = site.split(".", 1)
        return leg, name
    return None, site


@dataclass(frozen=True)
class Effect:
    """One modification: `effect` at `site` with SI `params` (validated on construction)."""

    effect: str
    site: str
    params: tuple[float, ...]

    def __post_init__(self):
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        kind = KINDS.get(self.effect)
        if kind is None:
            raise ValueError(f"unknown effect {self.effect!r}; effects are {', '.join(KINDS)}")
        self._check_site(kind)
        n = len(self.params)
        if not kind.required <= n <= len(kind.params):
            want = str(kind.required) if kind.required == len(kind.params) else f"{kind.required} or {len(kind.params)}"
            raise ValueError(
                f"{self.effect}: expected {want} parameter(s) ({', '.join(kind.params)}), got {n}"
            )
        for name, value in zip(kind.params, self.params):
            if not math.isfinite(value):
                raise ValueError(f"{self.effect}: parameter {name} must be finite, got {value}")
        self._check_values()

    def _check_site(self, kind: EffectKind) -> None:
        leg, name = _site_parts(self.site)
        if kind.site == "all":
            if self.site != "all":
                raise ValueError(f"{self.effect}: site must be 'all' (it acts on the whole bus), got {self.site!r}")
            return
        if leg is not None and leg not in LEG_NAMES:
            raise ValueError(f"{self.effect}: unknown leg {leg!r} in site {self.site!r}; legs are {', '.join(LEG_NAMES)}")
        if name == "all" and leg is None:
            if kind.site == "link":
                raise ValueError(f"{self.effect}: site must be a link (coxa|femur|tibia or LEG.link), not 'all'")
            return
        if name not in JOINT_NAMES:
            raise ValueError(
                f"{self.effect}: unknown {kind.site} {name!r} in site {self.site!r}; "
                f"use {'|'.join(JOINT_NAMES)}, LEG.{kind.site} or {'all' if kind.site == 'joint' else 'no other'}"
            )

    def _check_values(self) -> None:
        p = self.params
        e = self.effect
        if e == "spring" and p[0] < 0:
            raise ValueError(f"spring: stiffness must be >= 0 N*m/rad, got {p[0]}")
        if e == "backlash" and not 0 < p[0] <= MAX_BACKLASH:
            raise ValueError(f"backlash: free play must be in (0, {MAX_BACKLASH}] rad, got {p[0]}")
        if e == "gain" and p[0] < 0:
            raise ValueError(f"gain: factor must be >= 0, got {p[0]}")
        if e == "torque_limit" and p[0] <= 0:
            raise ValueError(f"torque_limit: torque must be > 0 N*m, got {p[0]}")
        if e == "delay" and not 0 <= p[0] <= MAX_DELAY:
            raise ValueError(f"delay: must be in [0, {MAX_DELAY}] s, got {p[0]}")
        if e in ("offset", "reading_offset") and abs(p[0]) > MAX_OFFSET:
            raise ValueError(f"{e}: must be within +-{MAX_OFFSET} rad, got {p[0]}")

    # --- sites ------------------------------------------------------------------------------
    def targets(self) -> tuple[tuple[int, int], ...]:
        """(leg_index, joint_index) pairs the effect acts on, canonical order."""
        leg, name = _site_parts(self.site)
        legs = range(len(LEG_NAMES)) if leg is None else (LEG_NAMES.index(leg),)
        joints = range(len(JOINT_NAMES)) if name == "all" else (JOINT_NAMES.index(name),)
        return tuple((i, j) for i in legs for j in joints)

    def joint_indices(self) -> tuple[int, ...]:
        """Indices into the canonical (18,) joint vector."""
        return tuple(i * len(JOINT_NAMES) + j for i, j in self.targets())

    # --- robot-dependent checks ------------------------------------------------------------
    def check(self, robot: Robot) -> None:
        """Checks that need the robot's numbers; raises ValueError."""
        if self.effect == "payload":
            _, name = _site_parts(self.site)
            link = robot.links[JOINT_NAMES.index(name)]
            mass = link.mass + self.params[0]
            if mass <= 0:
                raise ValueError(
                    f"payload: {self.params[0]:+g} kg would make the {name} mass {mass:g} kg (must stay > 0; "
                    f"the link weighs {link.mass:g} kg)"
                )
            position = self.payload_position(robot)
            if not 0.0 <= position <= link.length:
                raise ValueError(f"payload: position {position:g} m lies outside the {name} (0..{link.length:g} m)")
        elif self.effect in ("coulomb_friction", "viscous_friction"):
            nominal = robot.servo.reflected_friction if self.effect == "coulomb_friction" else robot.servo.reflected_damping
            if nominal + self.params[0] < 0:
                raise ValueError(
                    f"{self.effect}: {self.params[0]:g} would make the joint's total negative "
                    f"(nominal {nominal:.4g})"
                )

    def payload_position(self, robot: Robot) -> float:
        _, name = _site_parts(self.site)
        return self.params[1] if len(self.params) > 1 else robot.links[JOINT_NAMES.index(name)].com

    # --- text -------------------------------------------------------------------------------
    def describe(self) -> str:
        p = self.params
        where = _where(self.site, KINDS[self.effect].site)
        e = self.effect
        if e == "payload":
            at = f"{p[1] * 1000:.1f} mm from its proximal joint" if len(p) > 1 else "its centre of mass"
            verb = "added to" if p[0] >= 0 else "removed from"
            return f"payload: {abs(p[0]) * 1000:.1f} g {verb} {where} at {at}"
        if e == "spring":
            rest = p[1] if len(p) > 1 else 0.0
            return f"spring: {p[0]:g} N*m/rad about {rest:g} rad on {where}"
        if e == "backlash":
            return f"backlash: {p[0]:g} rad ({math.degrees(p[0]):.2f} deg) of free play in {where}"
        if e == "coulomb_friction":
            return f"coulomb friction: {p[0]:+g} N*m on {where}"
        if e == "viscous_friction":
            return f"viscous friction: {p[0]:+g} N*m*s/rad on {where}"
        if e == "gain":
            return f"gain: servo torque x{p[0]:g} on {where}"
        if e == "torque_limit":
            return f"torque limit: servo torque capped at {p[0]:g} N*m on {where}"
        if e == "delay":
            return f"delay: {p[0] * 1000:g} ms from command to motion on every servo"
        if e == "reading_offset":
            return (f"reading offset: {where} is reported {p[0]:+g} rad ({math.degrees(p[0]):+.2f} deg) off; "
                    f"the servo's loop holds the true angle")
        return (f"offset: the position sensor of {where} reads {p[0]:+g} rad ({math.degrees(p[0]):+.2f} deg) off "
                f"and the servo's loop closes on it (a horn slipped on its spline: the link sits off, only "
                f"the load shows it)")


def _where(site: str, kind: str) -> str:
    leg, name = _site_parts(site)
    if name == "all":
        return "every joint"
    noun = "link" if kind == "link" else "joint"
    return f"the {name} {noun} of {leg}" if leg else f"the {name} {noun} of every leg"


def _format_number(value: float) -> str:
    return repr(float(value))


def format_effect(effect: Effect) -> str:
    """The spec string; `parse_effect(format_effect(e)) == e`."""
    return f"{effect.effect}:{effect.site}:{','.join(_format_number(p) for p in effect.params)}"


@lru_cache(maxsize=1)
def _default_robot() -> Robot:
    return load_robot()


def parse_effect(text: str, robot: Robot | None = None) -> Effect:
    """Parse `EFFECT:SITE:P1[,P2]`; ValueError names the bad part. Robot: default SCARAB."""
    parts = text.strip().split(":")
    if len(parts) != 3:
        raise ValueError(f"effect {text!r}: expected EFFECT:SITE:P1[,P2] (three ':'-separated parts)")
    name, site, params = (s.strip() for s in parts)
    if name not in KINDS:
        raise ValueError(f"effect {text!r}: unknown effect {name!r}; effects are {', '.join(KINDS)}")
    values = []
    for i, item in enumerate(params.split(","), start=1):
        try:
            values.append(float(item))
        except ValueError:
            raise ValueError(f"effect {text!r}: parameter {i} ({item.strip()!r}) is not a number") from None
    try:
        effect = Effect(name, site, tuple(values))
        effect.check(robot if robot is not None else _default_robot())
    except ValueError as exc:
        raise ValueError(f"effect {text!r}: {exc}") from None
    return effect
