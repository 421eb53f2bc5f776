"""Families of test realities, each a way the real robot may differ from our world in
structure, not only in numbers, with its parameters drawn at random per instance.

A `Reality` is the world's robot description (its servo constants drawn around a centre) and
a `WorldVariant` (firmware loop, friction law, pot sensor, gear play, supply). One instance
is one robot: its reference and its field logs share it; the tools under test see only logs.
The ranges are what the servo lines and the literature document, fixed before any tool was
run on them (docs/design/test-realities.md gives each range its source).

    scarab realities list [FAMILY#N ...] [--json]
"""
from __future__ import annotations

import dataclasses
import sys
import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np

from gait.robot import Robot, load_robot
from hal.ax12 import RAD_PER_TICK
from hal.emulator.servo_model import V_REF, MotorConstants, PositionLoop
from hal.emulator.world_variant import FrictionLaw, PotSensor, WorldVariant

SEED_SERVO = "scarab-seed-servo.toml"  # gait/robots/: the seed thesis's servo constants (Table 2)


@dataclass(frozen=True)
class Reality:
    family: str
    index: int
    robot: Robot  # the world's robot: geometry as ours, servo constants drawn
    variant: WorldVariant

    @property
    def name(self) -> str:
        return f"{self.family}#{self.index}"

    def servo_dict(self) -> dict:
        s = self.robot.servo
        return {k: getattr(s, k) for k in ("rotor_inertia", "viscous_friction", "static_friction",
                                           "stall_torque", "no_load_speed", "supply_voltage")}

    def as_dict(self) -> dict:
        return {"family": self.family, "index": self.index, "servo": self.servo_dict(),
                "variant": self.variant.as_dict(), "describe": self.describe()}

    def describe(self) -> str:
        s, base = self.robot.servo, load_robot().servo
        ratios = (f"inertia x{s.rotor_inertia / base.rotor_inertia:.2f}, damping x{s.viscous_friction / base.viscous_friction:.2f}, "
                  f"friction x{s.static_friction / base.static_friction:.2f}, stall x{s.stall_torque / base.stall_torque:.2f}")
        return f"{self.name}: servo {ratios}, no-load {s.no_load_speed:.2f} rad/s; {self.variant.describe()}"


def _spread(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A factor drawn log-uniformly in [lo, hi]."""
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _servo_drawn(rng: np.random.Generator, robot: Robot, wide: bool) -> Robot:
    """Unit-to-unit and wear spread of the motor constants (the AX-12A's datasheet quotes no
    tolerance; the third-party step responses differ from the seed's constants by 8-30 %)."""
    s = robot.servo
    k = 1.6 if wide else 1.25
    drawn = dataclasses.replace(
        s,
        rotor_inertia=s.rotor_inertia * _spread(rng, 1 / k, k),
        viscous_friction=s.viscous_friction * _spread(rng, 1 / k, k),
        static_friction=s.static_friction * _spread(rng, 1 / k, k),
        stall_torque=s.stall_torque * _spread(rng, 0.85, 1.1),
    )
    # The no-load speed follows from the drawn friction and the motor's back-EMF constant
    # (itself spread a little): more gear friction, a slower servo, as on the bench.
    back_emf = MotorConstants.from_servo(s).back_emf * _spread(rng, 0.9, 1.1)
    g = drawn.stall_torque / V_REF
    w0 = (V_REF - drawn.reflected_friction / g) / (drawn.reflected_damping / g + back_emf)
    return dataclasses.replace(robot, servo=dataclasses.replace(drawn, no_load_speed=w0))


def _seed_servo(rng, base):
    """Centred on the seed thesis's constants (Table 2; the world's servo before it was fitted to
    a real AX-12A): a lighter, more damped, slower servo than ours."""
    return _servo_drawn(rng, load_robot(_seed_servo_path()), wide=False), WorldVariant()


def _servo_spread(rng, base):
    """Our servo's structure, its constants spread wide (1/1.6..1.6)."""
    return _servo_drawn(rng, base, wide=True), WorldVariant()


def _pd_firmware(rng, base):
    """A proportional-derivative position loop in place of the compliance curve, as the
    Dynamixel X and Feetech STS lines run (kp 1/64..1/16 of full duty per tick; AX-12
    defaults: slope 32 = 1/32 per tick past the punch)."""
    loop = PositionLoop("pd", kp=_spread(rng, 1 / 64, 1 / 16), kd=float(rng.uniform(0.0, 0.02)),
                        deadband=int(rng.integers(0, 2)))
    return _servo_drawn(rng, base, wide=False), WorldVariant(loop=loop)


def _stribeck(rng, base):
    """Breakaway friction above the running level (BAM's Stribeck model): 1.3-3x at rest,
    falling over 0.05-0.5 rad/s."""
    law = FrictionLaw("stribeck", static_ratio=float(rng.uniform(1.3, 3.0)), stribeck_speed=_spread(rng, 0.05, 0.5))
    return _servo_drawn(rng, base, wide=False), WorldVariant(friction=law)


def _load_friction(rng, base):
    """Gear friction that grows with the transmitted torque (BAM's load-dependent model):
    0.03-0.15 N*m per N*m."""
    law = FrictionLaw("load", load_coefficient=float(rng.uniform(0.03, 0.15)))
    return _servo_drawn(rng, base, wide=False), WorldVariant(friction=law)


def _worn_sensor(rng, base):
    """A worn servo: a potentiometer 0.5-2 ticks off linear over 0.5-2 rad with 0.2-0.6 tick
    of noise, 0.2-0.8 deg of gear play, a supply behind 0.2-0.8 ohm."""
    sensor = PotSensor(amplitude=float(rng.uniform(0.5, 2.0)) * RAD_PER_TICK, period=float(rng.uniform(0.5, 2.0)),
                       noise=float(rng.uniform(0.2, 0.6)) * RAD_PER_TICK, seed=int(rng.integers(1 << 31)))
    variant = WorldVariant(sensor=sensor, gear_play=float(np.radians(rng.uniform(0.2, 0.8))),
                           supply_resistance=float(rng.uniform(0.2, 0.8)))
    return _servo_drawn(rng, base, wide=False), variant


FAMILIES: dict[str, Callable] = {
    "seed-servo": _seed_servo,
    "servo-spread": _servo_spread,
    "pd-firmware": _pd_firmware,
    "stribeck": _stribeck,
    "load-friction": _load_friction,
    "worn-sensor": _worn_sensor,
}


def _seed_servo_path():
    from importlib import resources

    return resources.files("gait").joinpath("robots", SEED_SERVO)


def draw(family: str, index: int, base: Robot | None = None) -> Reality:
    """Instance `index` of `family` (deterministic: the same pair always draws the same)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown reality family {family!r}; families are {', '.join(FAMILIES)}")
    rng = np.random.default_rng([zlib.crc32(family.encode()), index])
    robot, variant = FAMILIES[family](rng, base or load_robot())
    return Reality(family, index, robot, variant)


def parse_realities(texts) -> list[Reality]:
    """`FAMILY` (instance 0), `FAMILY#N`, or `all` (instance 0 of every family)."""
    out = []
    for t in texts:
        if t == "all":
            out.extend(draw(f, 0) for f in FAMILIES)
            continue
        family, _, index = t.partition("#")
        try:
            out.append(draw(family, int(index) if index else 0))
        except ValueError as exc:
            raise ValueError(f"reality {t!r}: {exc}") from None
    return out


def main(argv=None) -> int:
    from lab.cli.toolbox import main as scarab

    return scarab(["realities", "list", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    sys.exit(main())
