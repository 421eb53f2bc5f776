"""Structures the world can take on beyond the robot description: another position loop in the
servo firmware, a friction law past Coulomb + viscous, a potentiometer that is not linear or not
quiet, gear play on every joint, a supply that sags under load.

A `WorldVariant` is data (validated, frozen, JSON-able); `VariantPhysics` applies it inside
`World.step`, one physics step at a time. The default variant is the world as it always was,
and the world then takes its plain path, bit for bit. The lab's generator of test realities
(`lab.realities`) draws variants; nothing here draws anything.

What each structure does to the physics: docs/design/test-realities.md.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from hal.emulator.effects import MAX_BACKLASH, Effect
from hal.emulator.servo_model import AX12_LOOP, PositionLoop

FRICTION_LAWS = ("coulomb_viscous", "stribeck", "load")


@dataclass(frozen=True)
class FrictionLaw:
    """The joint's friction beyond the viscous term. `coulomb_viscous`: MuJoCo's frictionloss
    at the servo's (and the effects') Coulomb level. `stribeck`: the breakaway level is
    `static_ratio` times that, falling to it as exp(-(v / stribeck_speed)^2). `load`: the
    Coulomb level grows by `load_coefficient` per N*m the motor applies (gear mesh friction
    under load, BAM's load-dependent model)."""

    kind: str = "coulomb_viscous"
    static_ratio: float = 1.0
    stribeck_speed: float = 0.1  # rad/s
    load_coefficient: float = 0.0  # N*m of friction per N*m of motor torque

    def __post_init__(self):
        if self.kind not in FRICTION_LAWS:
            raise ValueError(f"friction law: kind must be one of {', '.join(FRICTION_LAWS)}, got {self.kind!r}")
        if not (self.static_ratio >= 1.0 and self.stribeck_speed > 0 and self.load_coefficient >= 0):
            raise ValueError(f"friction law: needs static_ratio >= 1, stribeck_speed > 0, load_coefficient >= 0 "
                             f"(got {self.static_ratio}, {self.stribeck_speed}, {self.load_coefficient})")


@dataclass(frozen=True)
class PotSensor:
    """The potentiometer's reading of the output angle q: q + amplitude * sin(2 pi q / period +
    phase_j) + N(0, noise^2), before the 10-bit ADC. The servo's own loop sees the same reading
    as the host (it is one sensor). Phases and noise come from `seed`, one phase per joint."""

    amplitude: float = 0.0  # rad
    period: float = 1.0  # rad
    noise: float = 0.0  # rad, standard deviation per reading
    seed: int = 0

    def __post_init__(self):
        if not (self.amplitude >= 0 and self.period > 0 and self.noise >= 0):
            raise ValueError(f"pot sensor: needs amplitude >= 0, period > 0, noise >= 0 "
                             f"(got {self.amplitude}, {self.period}, {self.noise})")

    @property
    def distorts(self) -> bool:
        return self.amplitude > 0 or self.noise > 0


@dataclass(frozen=True)
class WorldVariant:
    """One test reality's structures (module docstring). `gear_play` is backlash on every joint
    (rad); `supply_resistance` (ohm) drops the bus voltage by the servos' summed current."""

    loop: PositionLoop = field(default_factory=lambda: AX12_LOOP)
    friction: FrictionLaw = field(default_factory=FrictionLaw)
    sensor: PotSensor = field(default_factory=PotSensor)
    gear_play: float = 0.0
    supply_resistance: float = 0.0

    def __post_init__(self):
        if not 0 <= self.gear_play <= MAX_BACKLASH:
            raise ValueError(f"world variant: gear_play must be in [0, {MAX_BACKLASH}] rad, got {self.gear_play}")
        if not self.supply_resistance >= 0:
            raise ValueError(f"world variant: supply_resistance must be >= 0 ohm, got {self.supply_resistance}")

    @property
    def is_default(self) -> bool:
        return self == WorldVariant()

    @property
    def steps_in_python(self) -> bool:
        """True when some structure acts at every physics step (the world's slower path)."""
        return self.friction.kind != "coulomb_viscous" or self.sensor.distorts

    def effects(self) -> tuple[Effect, ...]:
        """The structures that are vocabulary effects on every joint (gear play)."""
        return (Effect("backlash", "all", (self.gear_play,)),) if self.gear_play > 0 else ()

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WorldVariant":
        return cls(loop=PositionLoop(**d.get("loop", {})), friction=FrictionLaw(**d.get("friction", {})),
                   sensor=PotSensor(**d.get("sensor", {})), gear_play=float(d.get("gear_play", 0.0)),
                   supply_resistance=float(d.get("supply_resistance", 0.0)))

    def describe(self) -> str:
        parts = []
        if self.loop.kind != "compliance":
            parts.append(f"pd loop kp {self.loop.kp:g}/tick kd {self.loop.kd:g} s/rad deadband {self.loop.deadband}")
        f = self.friction
        if f.kind == "stribeck":
            parts.append(f"stribeck friction x{f.static_ratio:.2f} below {f.stribeck_speed:g} rad/s")
        elif f.kind == "load":
            parts.append(f"load-dependent friction {f.load_coefficient:g} N*m per N*m")
        if self.sensor.distorts:
            parts.append(f"pot nonlinearity {self.sensor.amplitude * 1e3:.1f} mrad, noise {self.sensor.noise * 1e3:.1f} mrad")
        if self.gear_play:
            parts.append(f"gear play {self.gear_play * 1e3:.1f} mrad")
        if self.supply_resistance:
            parts.append(f"supply {self.supply_resistance:g} ohm")
        return "; ".join(parts) or "the plain world"


class VariantPhysics:
    """Applies a variant's per-step structures to one World's MuJoCo model and data.

    `sense(q)` is the pot's reading of the output angles (the array passed to the firmware),
    `before_step()` sets the friction of the motor joints for the coming physics step, and
    `after_settle(servos)` sags the supply from the servos' current (every slow update)."""

    def __init__(self, variant: WorldVariant, model, data, dof_indices: np.ndarray, supply_voltage: float):
        self.variant = variant
        self._model, self._data = model, data
        self._dofs = np.asarray(dof_indices)
        self._coulomb = model.dof_frictionloss[self._dofs].copy()  # the servo's + the effects' level
        f = variant.friction
        self._stribeck = f.kind == "stribeck"
        self._load = f.kind == "load"
        if self._stribeck:
            model.dof_frictionloss[self._dofs] = self._coulomb * f.static_ratio
            self._relief = self._coulomb * (f.static_ratio - 1.0)
            # MuJoCo's friction is a soft constraint: below its level a torque creeps at about
            # torque * timeconst / inertia, fast enough on a servo joint to read as motion and
            # release the breakaway. The stiffest stable time constant (two steps) holds it.
            model.dof_solref[self._dofs] = (2 * model.opt.timestep, 1.0)
        s = variant.sensor
        n = len(self._dofs)
        rng = np.random.default_rng(s.seed)
        self._phase = rng.uniform(0.0, 2 * math.pi, n)
        self._rng = rng
        self._sensed = np.zeros(n)
        self._v0 = supply_voltage

    def sense(self, q: np.ndarray) -> np.ndarray:
        s = self.variant.sensor
        if not s.distorts:
            return q
        out = self._sensed
        np.multiply(q, 2 * math.pi / s.period, out=out)
        out += self._phase
        np.sin(out, out=out)
        out *= s.amplitude
        out += q
        if s.noise:
            out += self._rng.normal(0.0, s.noise, len(out))
        return out

    def before_step(self) -> None:
        d, dofs = self._data, self._dofs
        if self._stribeck:
            v = d.qvel[dofs]
            f = self.variant.friction
            # frictionloss holds the breakaway level; along the motion, give back what the
            # Stribeck curve loses at this speed, so the net level is Coulomb at speed.
            d.qfrc_applied[dofs] = self._relief * (1.0 - np.exp(-(v / f.stribeck_speed) ** 2)) * np.sign(v)
        elif self._load:
            load = np.abs(d.actuator_force)  # the last physics step's motor torques
            self._model.dof_frictionloss[dofs] = self._coulomb + self.variant.friction.load_coefficient * load

    def after_settle(self, servos) -> None:
        r = self.variant.supply_resistance
        if r:
            sagged = max(self._v0 - r * float(np.sum(servos.current)), 0.0)
            if servos.voltage[0] != sagged:
                servos.voltage[:] = sagged
