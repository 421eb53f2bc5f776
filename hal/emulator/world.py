"""The physics world: SCARAB in MuJoCo, driven by the emulated AX-12A servos at 1 kHz.

The MuJoCo model is generated from the `Robot` description (`build_mjcf`), never written by
hand, so the simulated robot cannot drift from the configured one. Joint vectors are (18,) in
the canonical order (leg_index * 3 + joint_index), radians in the DESIGN section 4 convention.
Effects (DESIGN 5.3) are applied when the model is built; a `WorldVariant` (another firmware
loop, friction law, pot sensor, gear play, supply) is applied as well, per physics step where it
must be (`hal.emulator.world_variant`).

Physics per joint and how each effect maps onto the model: docs/design/emulator.md ("The world").
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from gait.kinematics import LegKinematics
from gait.robot import JOINT_NAMES, LEG_NAMES, Robot
from hal.ax12 import JointMap
from hal.emulator.effects import Effect
from hal.emulator.servo_model import ServoModel
from hal.emulator.terrain import Flat, Terrain
from hal.emulator.world_variant import VariantPhysics, WorldVariant

BLOCK_HEIGHT = 0.30  # m, trunk height on the bench block (seed Fig. 10b)
LINK_RADIUS = (0.012, 0.012, 0.007)  # m, collision capsules of coxa, femur, tibia
FOOT_FRICTION = "1.0 0.005 0.0001"
PLAY_SOLREF = "0.004 1"  # stiff tooth contact at the ends of the backlash
PLAY_DAMPING = 1e-4  # N*m*s/rad, keeps the free link from ringing numerically
N_JOINTS = len(LEG_NAMES) * len(JOINT_NAMES)
PHYSICS_TIMESTEP = 0.001  # s; the servo firmware runs every physics step (1 kHz)
HAND_SOLREF = "0.02 1"  # the drills' hand (World.lift): a 20 ms, critically damped grip
TURN_OVER_HEIGHT = 0.5  # m: World.flip turns the robot over this far above where it lay


# --- effects gathered per joint / link -------------------------------------------------------


@dataclass
class LinkInertial:
    mass: float
    com: float  # m along the link from its proximal joint
    perpendicular: float  # kg m^2 about the CoM, perpendicular to the link
    axial: float  # kg m^2 about the link axis


@dataclass
class Modifications:
    """All effects folded into per-joint (18,) and per-link (6, 3) quantities."""

    links: list[list[LinkInertial]]
    spring_k: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    spring_moment: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))  # sum k * rest
    backlash: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    friction: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    damping: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    gain: np.ndarray = field(default_factory=lambda: np.ones(N_JOINTS))
    torque_cap: np.ndarray = field(default_factory=lambda: np.full(N_JOINTS, np.inf))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    reading_offset: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    delay: float = 0.0

    @property
    def spring_ref(self) -> np.ndarray:
        return np.divide(self.spring_moment, self.spring_k, out=np.zeros(N_JOINTS), where=self.spring_k > 0)

    @classmethod
    def collect(cls, robot: Robot, effects) -> "Modifications":
        links = [[_rod(link, LINK_RADIUS[j]) for j, link in enumerate(robot.links)] for _ in robot.legs]
        mods = cls(links)
        for effect in effects:
            if not isinstance(effect, Effect):
                raise TypeError(f"effects: expected Effect objects, got {effect!r}")
            effect.check(robot)
            p = effect.params
            idx = list(effect.joint_indices())
            kind = effect.effect
            if kind == "payload":
                position = effect.payload_position(robot)
                for leg, j in effect.targets():
                    links[leg][j] = _add_point_mass(links[leg][j], p[0], position, effect)
            elif kind == "spring":
                mods.spring_k[idx] += p[0]
                mods.spring_moment[idx] += p[0] * (p[1] if len(p) > 1 else 0.0)
            elif kind == "backlash":
                mods.backlash[idx] += p[0]
            elif kind == "coulomb_friction":
                mods.friction[idx] += p[0]
            elif kind == "viscous_friction":
                mods.damping[idx] += p[0]
            elif kind == "gain":
                mods.gain[idx] *= p[0]
            elif kind == "torque_limit":
                mods.torque_cap[idx] = np.minimum(mods.torque_cap[idx], p[0])
            elif kind == "delay":
                mods.delay += p[0]
            elif kind == "offset":
                mods.offset[idx] += p[0]
            elif kind == "reading_offset":
                mods.reading_offset[idx] += p[0]
        servo = robot.servo
        negative = (servo.reflected_friction + mods.friction < -1e-12) | (servo.reflected_damping + mods.damping < -1e-12)
        if negative.any():
            raise ValueError("effects: the combined friction effects make a joint's friction negative")
        return mods


def _rod(link, radius) -> LinkInertial:
    return LinkInertial(link.mass, link.com, link.mass * link.length**2 / 12.0, link.mass * radius**2 / 2.0)


def with_point_mass(inertial: LinkInertial, mass: float, position: float) -> LinkInertial:
    """The link with a point mass added at `position` along it (negative: removed there): its
    mass, centre of mass and inertia about that centre; unchecked (the total mass must be
    non-zero). How the world folds a payload into a link, for whoever must predict it."""
    total = inertial.mass + mass
    com = (inertial.mass * inertial.com + mass * position) / total
    perpendicular = inertial.perpendicular + inertial.mass * (inertial.com - com) ** 2 + mass * (position - com) ** 2
    return LinkInertial(total, com, perpendicular, inertial.axial)


def _add_point_mass(inertial: LinkInertial, mass: float, position: float, effect: Effect) -> LinkInertial:
    total = inertial.mass + mass
    if total <= 0:
        raise ValueError(f"{effect.describe()}: the link mass would be {total:g} kg (must stay > 0)")
    out = with_point_mass(inertial, mass, position)
    if out.perpendicular <= 0:
        raise ValueError(f"{effect.describe()}: the link inertia would not stay positive")
    return out


# --- MJCF generation (pure) ------------------------------------------------------------------


def _v(*values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def build_mjcf(robot: Robot, terrain: Terrain, block: bool, mods: Modifications, timestep: float) -> str:
    """The world's MJCF: terrain, trunk (free, or fixed on the block) and six legs."""
    fragment = terrain.mjcf()
    sx, sy, sz = robot.body_size
    m = robot.body_mass
    trunk_inertia = _v(m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)
    root = "" if block else '<freejoint name="root"/>'
    trunk_z = BLOCK_HEIGHT if block else robot.gait.stand_height + robot.foot_radius
    # Solver and collision switches that cost time and change nothing here (docs/design/
    # world-speed.md): the midphase prunes geom pairs that the few near the ground pass anyway;
    # the free robot is one kinematic tree, so one constraint island (on the block the six
    # legs are six islands, solved apart, and the island pass stays).
    island = "" if block else ' island="disable"'

    legs, actuators, tendons, sensors = [], [], [], []
    for leg in robot.legs:
        legs.append(_leg_xml(robot, leg, mods, tendons))
        for joint in JOINT_NAMES:
            # The servo's motor line, tau = gain * ctrl - damping * qd (explicit, as the servo
            # model's tick), with ctrl the firmware's drive voltage; World loads the coefficients.
            actuators.append(f'<general name="{leg.name}_{joint}" joint="{leg.name}_{joint}" gear="1" '
                             f'gainprm="0" biastype="affine" biasprm="0 0 0"/>')
        sensors.append(f'<contact name="{leg.name}_contact" subtree1="{leg.name}_coxa" num="1" data="found"/>')
    sensors.append('<contact name="trunk_contact" body1="trunk" num="1" data="found"/>')
    # Right after the contacts, so one copy per physics step records both (World.step).
    sensors.extend(f'<actuatorfrc actuator="{leg.name}_{joint}"/>' for leg in robot.legs for joint in JOINT_NAMES)
    tendon_xml = f"<tendon>{''.join(tendons)}</tendon>" if tendons else ""
    # The drills' hand (World.lift): a weld of the trunk to the world, off until a lift grips.
    hand_xml = "" if block else (f'<equality><weld name="hand" body1="world" body2="trunk" active="false" '
                                 f'solref="{HAND_SOLREF}"/></equality>')

    return f"""<mujoco model="{robot.name}">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="{timestep:.9g}" gravity="0 0 -9.81" integrator="Euler" cone="pyramidal"
          solver="Newton" iterations="30" ls_iterations="10" tolerance="1e-8">
    <flag midphase="disable"{island}/>
  </option>
  <default>
    <geom contype="2" conaffinity="1" condim="3" friction="{FOOT_FRICTION}"/>
    <default class="terrain"><geom contype="1" conaffinity="2" friction="{FOOT_FRICTION}" rgba="0.6 0.6 0.55 1"/></default>
  </default>
  <asset>{fragment.asset}</asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    {fragment.worldbody}
    <body name="trunk" pos="0 0 {trunk_z:.9g}">
      {root}
      <inertial pos="0 0 0" mass="{m:.9g}" diaginertia="{trunk_inertia}"/>
      <geom name="trunk" type="box" size="{_v(sx / 2, sy / 2, sz / 2)}" rgba="0.2 0.2 0.25 1"/>
      {''.join(legs)}
    </body>
  </worldbody>
  {tendon_xml}
  {hand_xml}
  <actuator>{''.join(actuators)}</actuator>
  <sensor>{''.join(sensors)}</sensor>
</mujoco>
"""


def _output_side(mods: Modifications, k: int, on_tendon: bool) -> str:
    """Attributes for effects acting on the link: on the joint, or (with backlash) on a tendon
    over motor + play so that they act on the link angle. Negative friction changes reduce the
    gear friction on the motor joint instead (see _leg_xml)."""
    attrs = ""
    if mods.spring_k[k] > 0:
        ref = "springlength" if on_tendon else "springref"
        rest = f"{mods.spring_ref[k]:.9g}"
        if on_tendon and float(rest) == -1.0:
            # MuJoCo reads a tendon springlength of exactly -1 as "the length at qpos0" (0 here),
            # so a band about -1 rad (Table 3's rubber bands) on a joint with play would pull
            # towards 0 instead: the nearest double to -1 is not that sentinel
            rest = repr(float(np.nextafter(-1.0, 0.0)))
        attrs += f' stiffness="{mods.spring_k[k]:.9g}" {ref}="{rest}"'
    if on_tendon and mods.friction[k] > 0:
        attrs += f' frictionloss="{mods.friction[k]:.9g}"'
    if on_tendon and mods.damping[k] > 0:
        attrs += f' damping="{mods.damping[k]:.9g}"'
    return attrs


def _leg_xml(robot: Robot, leg, mods: Modifications, tendons: list) -> str:
    """Nested coxa/femur/tibia bodies of one leg; appends backlash tendons to `tendons`."""
    servo = robot.servo
    lengths = [link.length for link in robot.links]
    axes = ("0 0 1", "0 -1 0", "0 -1 0")  # + = ccw from above; femur/tibia tip up/outward
    directions = (np.array([1.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0, 0, -1.0]))  # links at q = 0
    xml = ""
    for j, name in enumerate(JOINT_NAMES):
        k = leg.index * len(JOINT_NAMES) + j
        limits = leg.joints[j]
        jname = f"{leg.name}_{name}"
        inertial = mods.links[leg.index][j]
        d = directions[j]
        frame = f'pos="{_v(*leg.mount)}" euler="0 0 {leg.yaw:.12g}"' if j == 0 else f'pos="{_v(lengths[j - 1], 0, 0)}"'
        inertia = [inertial.perpendicular] * 3
        inertia[int(np.argmax(np.abs(d)))] = inertial.axial
        play = mods.backlash[k]
        friction, damping = servo.reflected_friction, servo.reflected_damping
        if play > 0:
            friction += min(mods.friction[k], 0.0)
            damping += min(mods.damping[k], 0.0)
            tendon = _output_side(mods, k, on_tendon=True)
            if tendon:
                tendons.append(f'<fixed name="{jname}_output"{tendon}><joint joint="{jname}" coef="1"/>'
                               f'<joint joint="{jname}_play" coef="1"/></fixed>')
            on_joint = ""
        else:
            friction += mods.friction[k]
            damping += mods.damping[k]
            on_joint = _output_side(mods, k, on_tendon=False)
        xml += (
            f'<body name="{jname}" {frame}>'
            f'<joint name="{jname}" type="hinge" axis="{axes[j]}" range="{limits.lower:.9g} {limits.upper:.9g}" '
            f'armature="{servo.reflected_inertia:.9g}" damping="{damping:.9g}" frictionloss="{friction:.9g}"{on_joint}/>'
        )
        if play > 0:
            xml += (f'<joint name="{jname}_play" type="hinge" axis="{axes[j]}" range="{-play / 2:.9g} {play / 2:.9g}" '
                    f'damping="{PLAY_DAMPING:.9g}" solreflimit="{PLAY_SOLREF}"/>')
        xml += (
            f'<inertial pos="{_v(*(d * inertial.com))}" mass="{inertial.mass:.9g}" diaginertia="{_v(*inertia)}"/>'
            f'<geom name="{jname}" type="capsule" fromto="0 0 0 {_v(*(d * lengths[j]))}" size="{LINK_RADIUS[j]:.9g}"/>'
        )
        if j == 2:
            xml += f'<geom name="{leg.name}_foot" type="sphere" pos="{_v(*(d * lengths[j]))}" size="{robot.foot_radius:.9g}"/>'
    return xml + "</body>" * len(JOINT_NAMES)


# --- the world -------------------------------------------------------------------------------


def standing_pose(robot: Robot, reach: float | None = None, height: float | None = None) -> np.ndarray:
    """(18,) joint angles putting every foot at (reach, 0, -height) in its leg frame."""
    reach = robot.gait.stand_reach if reach is None else reach
    height = robot.gait.stand_height if height is None else height
    return np.concatenate([LegKinematics.from_robot(robot, leg).ik((reach, 0.0, -height)) for leg in robot.legs])


class World:
    """SCARAB in MuJoCo with 18 emulated AX-12A servos; see the module docstring."""

    def __init__(self, robot: Robot, terrain: Terrain = Flat(), block: bool = False, effects=(),
                 timestep: float = PHYSICS_TIMESTEP, variant: WorldVariant | None = None):
        self.robot = robot
        self.terrain = terrain
        self.block = block
        self.effects = tuple(effects)
        self.variant = variant if variant is not None else WorldVariant()
        self.timestep = timestep
        self.joint_map = JointMap.from_robot(robot)
        self.modifications = Modifications.collect(robot, self.effects + self.variant.effects())
        self.mjcf = build_mjcf(robot, terrain, block, self.modifications, timestep)
        self.model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.data = mujoco.MjData(self.model)
        self._index_model()

        mods = self.modifications
        self.servos = ServoModel(robot.servo, N_JOINTS, sign=self.joint_map.sign, offset=self.joint_map.offset,
                                 timestep=timestep, max_delay=max(1.0, mods.delay), loop=self.variant.loop)
        self.servos.torque_gain[:] = mods.gain
        self.servos.torque_cap[:] = mods.torque_cap
        self.servos.goal_delay[:] = int(round(mods.delay / timestep))
        self.servos.encoder_offset[:] = mods.offset
        self.servos.reading_offset[:] = mods.reading_offset
        self._contacts = np.zeros(self._nc)
        self._physics = (VariantPhysics(self.variant, self.model, self.data, self._dadr, robot.servo.supply_voltage)
                         if not self.variant.is_default else None)
        self.reset(standing_pose(robot), BLOCK_HEIGHT if block else robot.gait.stand_height + robot.foot_radius)

    def _index_model(self) -> None:
        m, d = self.model, self.data
        names = [f"{leg}_{joint}" for leg in LEG_NAMES for joint in JOINT_NAMES]
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
        self._qadr = np.array([m.jnt_qposadr[j] for j in jid])
        self._dadr = np.array([m.jnt_dofadr[j] for j in jid])
        play = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n + "_play") for n in names]
        self._has_play = np.array([p >= 0 for p in play])
        # For joints without play the "play" index points at the motor joint, weighted 0.
        self._play_qadr = np.array([m.jnt_qposadr[p] if p >= 0 else a for p, a in zip(play, self._qadr)])
        self._play_dadr = np.array([m.jnt_dofadr[p] if p >= 0 else a for p, a in zip(play, self._dadr)])
        self._play_w = self._has_play.astype(float)
        self._ctrl = d.ctrl  # actuators are declared in canonical order
        # Sensor data: the leg and trunk contacts, then each actuator's force (build_mjcf).
        self._nc = len(LEG_NAMES) + 1
        self._sensors = d.sensordata[: self._nc + N_JOINTS]
        self._record = np.zeros((0, self._nc + N_JOINTS))  # one row per physics step of a step()
        self._ones = np.ones(0)
        self._line_epoch = None  # the servo motor line's epoch loaded into the actuators
        self._trunk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "trunk")
        self._feet = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot") for leg in LEG_NAMES])
        self._hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "hand")  # -1 on the block
        contiguous = not self._has_play.any() and np.array_equal(self._qadr, self._qadr[0] + np.arange(N_JOINTS))
        if contiguous:
            # Views into mjData: the servo model reads the state with no copy at all.
            q0, d0 = self._qadr[0], self._dadr[0]
            self._q = d.qpos[q0:q0 + N_JOINTS]
            self._qd = d.qvel[d0:d0 + N_JOINTS]
            self._gather = None
        else:
            self._q = np.zeros(N_JOINTS)
            self._qd = np.zeros(N_JOINTS)
            self._qtmp = np.zeros(N_JOINTS)
            self._qpos, self._qvel = d.qpos, d.qvel
            self._gather = self._gather_with_play

    def _gather_with_play(self) -> None:
        """Output angle = motor + play; the back-EMF sees the motor speed."""
        np.take(self._qpos, self._qadr, out=self._q)
        np.take(self._qpos, self._play_qadr, out=self._qtmp)
        np.multiply(self._qtmp, self._play_w, out=self._qtmp)
        np.add(self._q, self._qtmp, out=self._q)
        np.take(self._qvel, self._dadr, out=self._qd)

    # --- control ---------------------------------------------------------------------------
    def reset(self, q, body_height: float, body_xy=(0.0, 0.0), yaw: float = 0.0) -> None:
        """Trunk level at body_height, joints at q, at rest; servos powered up holding q."""
        q = self._joint_vector(q, "q")
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        pos = np.array([body_xy[0], body_xy[1], body_height], dtype=float)
        if self.block:
            m.body_pos[self._trunk] = pos
            m.body_quat[self._trunk] = quat
        else:
            d.qpos[0:3] = pos
            d.qpos[3:7] = quat
        d.qpos[self._qadr] = q
        mujoco.mj_forward(m, d)
        self._refresh_state()
        s = self.servos
        s.power_up()
        s.goal[:] = self.joint_map.to_ticks(q)
        s.torque_enable[:] = 1
        s.latch()
        s.reset_delay_line()
        s.sense(self._q if self._physics is None else self._physics.sense(self._q))
        self._contacts[:] = 0.0

    def set_goals(self, q_goal) -> None:
        """Goal positions (rad), sent as goal ticks the way the real servos receive them."""
        self.servos.goal[:] = self.joint_map.to_ticks(self._joint_vector(q_goal, "q_goal"))

    def set_torque(self, enabled) -> None:
        self.servos.torque_enable[:] = np.broadcast_to(np.asarray(enabled, dtype=bool), (N_JOINTS,))

    def step(self, dt: float = 0.01) -> None:
        """Advance dt (rounded to whole physics steps); the servos tick every physics step.

        Per physics step the servo firmware sets the drive voltage, MuJoCo applies the motor
        line (an affine actuator with the servo model's coefficients) and steps, and one copy
        records the contact and actuator-force sensors; the contacts, the heat and the torque
        readout are booked from those rows after the batch. Bit for bit the per-tick
        `ServoModel.tick` driving a torque motor (tests/hal/emulator/test_world_step.py)."""
        n = int(round(dt / self.timestep))
        if n < 1:
            raise ValueError(f"step: dt={dt} is shorter than the physics timestep {self.timestep}")
        servos, model, data = self.servos, self.model, self.data
        servos.latch()
        if servos.motor_line()[3] != self._line_epoch:
            self._load_motor_line()
        if len(self._record) < n:
            self._record = np.zeros((n, self._nc + N_JOINTS))
            self._ones = np.ones(n)
        record = self._record[:n]
        drive, mj_step = servos.drive, mujoco.mj_step
        q, qd, ctrl, sensors, gather = self._q, self._qd, self._ctrl, self._sensors, self._gather
        physics = self._physics
        if physics is not None and physics.variant.steps_in_python:
            sense, before = physics.sense, physics.before_step
            for k in range(n):
                if gather is not None:
                    gather()
                drive(sense(q), qd, ctrl)
                before()
                mj_step(model, data)
                record[k] = sensors
        elif gather is None:
            for k in range(n):
                drive(q, qd, ctrl)
                mj_step(model, data)
                record[k] = sensors
        else:
            for k in range(n):
                gather()
                drive(q, qd, ctrl)
                mj_step(model, data)
                record[k] = sensors
        # Contacts found per step, summed over the steps: > 0 = touched during this step().
        np.dot(self._ones[:n], record[:, : self._nc], out=self._contacts)
        servos.account(record[:, self._nc:])
        mujoco.mj_kinematics(model, data)  # poses of the final state, not of the last step's start
        self._refresh_state()
        if physics is None:
            servos.settle(n * self.timestep, q, qd)
        else:
            servos.settle(n * self.timestep, physics.sense(q), qd)
            physics.after_settle(servos)

    def _load_motor_line(self) -> None:
        """The servo model's motor line into the actuators: force = gain * ctrl + bias with
        bias = -damping * velocity, clamped to +-cap where the servo caps its torque."""
        gain, damping, cap, epoch = self.servos.motor_line()
        m = self.model
        m.actuator_gainprm[:, 0] = gain
        m.actuator_biasprm[:, 2] = -damping
        capped = np.isfinite(cap)
        m.actuator_forcelimited[:] = capped
        m.actuator_forcerange[:, 0] = np.where(capped, -cap, 0.0)
        m.actuator_forcerange[:, 1] = np.where(capped, cap, 0.0)
        self._line_epoch = epoch

    def lift(self, height: float) -> float:
        """Drill: a hand grips the trunk, picks it up `height` m at rest and holds it there, at
        the attitude it had, legs hanging free; `lift(0)` sets it down (lowered until it touches
        the ground, then let go). The grip holds position and attitude, stiff and damped, as a
        hand does: a force under the trunk's centre alone would balance the robot on a point
        below its centre of mass and let it topple. Returns the weight the hand carries, N (0
        when set down)."""
        m, d = self.model, self.data
        if self._hand < 0:
            raise ValueError("lift: the trunk is fixed on the bench block")
        if height == 0.0:
            if d.eq_active[self._hand]:
                self._set_down()
            return 0.0
        d.qpos[2] += height
        self._grip()
        return float(np.sum(m.body_mass)) * -float(m.opt.gravity[2])

    def flip(self) -> None:
        """Drill: pick the robot up, turn it over (half a turn about its x axis) and set it
        down where it was: on its back if it stood, the right way up if it lay on its back.
        The joints keep their angles; a hand holding it lets go."""
        d = self.data
        if self._hand < 0:
            raise ValueError("flip: the trunk is fixed on the bench block")
        half_turn = np.array([0.0, 1.0, 0.0, 0.0])  # about the body x axis
        turned = np.zeros(4)
        mujoco.mju_mulQuat(turned, d.qpos[3:7].copy(), half_turn)
        d.qpos[3:7] = turned
        d.qpos[2] += TURN_OVER_HEIGHT
        self._grip()
        self._set_down()

    def _grip(self) -> None:
        """The hand takes the trunk where it is now, at rest."""
        m, d = self.model, self.data
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        m.eq_data[self._hand, 3:6] = d.qpos[0:3]  # the trunk's pose relative to the world
        m.eq_data[self._hand, 6:10] = d.qpos[3:7]
        d.eq_active[self._hand] = True
        self._refresh_state()

    def _set_down(self, step: float = 0.01, resolution: float = 1e-4) -> None:
        """Lower the held trunk until the robot touches the ground (found in `step`s, then to
        `resolution`), at rest, and let go; with no ground down to TURN_OVER_HEIGHT below
        z = 0 (off a Rough field), it is let go where it is."""
        m, d = self.model, self.data
        top = float(d.qpos[2])
        low, high = 0.0, None  # descents known clear / touching
        while high is None and low < top + TURN_OVER_HEIGHT:
            d.qpos[2] = top - (low + step)
            mujoco.mj_forward(m, d)
            if self._penetrating():
                high = low + step
            else:
                low += step
        if high is None:
            low = 0.0
        else:
            while high - low > resolution:
                mid = 0.5 * (low + high)
                d.qpos[2] = top - mid
                mujoco.mj_forward(m, d)
                if self._penetrating():
                    high = mid
                else:
                    low = mid
        d.qpos[2] = top - low
        d.qvel[:] = 0.0
        d.eq_active[self._hand] = False
        mujoco.mj_forward(m, d)
        self._refresh_state()

    def _penetrating(self) -> bool:
        """Some part of the robot is inside the ground (its geoms collide with nothing else)."""
        d = self.data
        return bool(d.ncon) and bool((d.contact.dist[: d.ncon] < 0.0).any())

    def _refresh_state(self) -> None:
        if self._gather is not None:
            self._gather()

    # --- readout ---------------------------------------------------------------------------
    def measured(self) -> np.ndarray:
        """Present positions as the servos report them (10-bit ticks through sign/offset)."""
        return self.joint_map.to_joint(self.servos.present_position)

    def true_positions(self) -> np.ndarray:
        return self._q.copy()

    def velocities(self) -> np.ndarray:
        """Output-shaft (link) joint velocities, rad/s."""
        qvel = self.data.qvel
        return qvel[self._dadr] + qvel[self._play_dadr] * self._play_w

    def contacts(self) -> np.ndarray:
        """(6,) True if any geom of that leg touched anything during the last step()."""
        return self._contacts[: len(LEG_NAMES)] > 0

    def trunk_on_ground(self) -> bool:
        """True if the trunk touched the terrain during the last step()."""
        return bool(self._contacts[len(LEG_NAMES)] > 0)

    def trunk_position(self) -> np.ndarray:
        return self.data.xpos[self._trunk].copy()

    def trunk_rotation(self) -> np.ndarray:
        return self.data.xmat[self._trunk].reshape(3, 3).copy()

    def trunk_tilt(self) -> float:
        """Angle between the body z axis and the world z axis, rad."""
        return math.acos(max(-1.0, min(1.0, float(self.data.xmat[self._trunk][8]))))

    def trunk_yaw(self) -> float:
        r = self.data.xmat[self._trunk]
        return math.atan2(float(r[3]), float(r[0]))

    def feet_world(self) -> np.ndarray:
        """(6, 3) foot sphere centres (tibia tips) in the world frame."""
        return self.data.geom_xpos[self._feet].copy()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def _joint_vector(self, q, name: str) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"{name}: expected shape ({N_JOINTS},), got {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError(f"{name}: contains non-finite values")
        return q
