"""The robot description as a URDF, for ROS tools, viewers and other simulators.

`robot_urdf(robot)` writes the tree of `gait.link_frames`: links `base_link` and per leg
`{LEG}_coxa`, `{LEG}_femur`, `{LEG}_tibia`, `{LEG}_foot`; revolute joints named like the MuJoCo
world's (`hal.emulator.world.build_mjcf`) joints, `{LEG}_coxa`, `{LEG}_femur`, `{LEG}_tibia`, and a
fixed joint `{LEG}_foot` (tibia tip). Each joint's origin is its child frame at angle zero and
its axis makes the URDF joint value the DESIGN section 4 joint angle, zero and sign: coxa about
+z, femur and tibia about -y. Limits are the description's; effort is the servo's stall torque,
velocity its no-load speed; damping and friction are the servo's, seen at the output shaft.

Inertials are those of the MuJoCo world: the trunk a uniform box (body_mass, body_size), each
link a rod with its mass at its com distance along the link, perpendicular inertia m L^2 / 12
and axial m r^2 / 2 with r the world's collision radius (`LINK_RADIUS`). Visuals and collisions
are primitives: the trunk box, a cylinder per link, the foot sphere (foot_radius) at the tibia
tip (in the tibia link, as in the world; `{LEG}_foot` is a bare frame, massless).
Details and the tests that prove the agreement: docs/design/urdf.md.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

from gait.link_frames import LEG_LINKS, LINK_BASE
from gait.robot import JOINT_NAMES, Link, Robot

# Collision radii of coxa, femur, tibia (m): the MuJoCo world's (hal.emulator.world.LINK_RADIUS,
# equal by test; gait may not import the emulator).
LINK_RADIUS = (0.012, 0.012, 0.007)
# Joint axes in the child frame, and each link's direction from its proximal joint at q = 0.
AXES = ((0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (0.0, -1.0, 0.0))
DIRECTIONS = ((1.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
COLOURS = {"trunk": (0.2, 0.2, 0.25, 1.0), "coxa": (0.85, 0.55, 0.1, 1.0), "femur": (0.75, 0.75, 0.78, 1.0),
           "tibia": (0.85, 0.55, 0.1, 1.0), "foot": (0.1, 0.1, 0.1, 1.0)}


def _f(v: float) -> str:
    """A float as the shortest text that reads back to the same value (no rounding)."""
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"non-finite value {v!r} in the robot description")
    return repr(v + 0.0)  # + 0.0 turns -0.0 into 0.0


def _v(*values: float) -> str:
    return " ".join(_f(v) for v in values)


def rod_inertial(link: Link, radius: float) -> tuple[float, float, float, float]:
    """(mass, com, perpendicular, axial) of a link as the world models it: a rod with its mass
    at `com` from the proximal joint, m L^2 / 12 about the CoM across it, m r^2 / 2 along it."""
    return link.mass, link.com, link.mass * link.length**2 / 12.0, link.mass * radius**2 / 2.0


def _origin(parent: ET.Element, xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> None:
    ET.SubElement(parent, "origin", xyz=_v(*xyz), rpy=_v(*rpy))


def _inertial(link_el: ET.Element, mass: float, com, diagonal) -> None:
    el = ET.SubElement(link_el, "inertial")
    _origin(el, com)
    ET.SubElement(el, "mass", value=_f(mass))
    ixx, iyy, izz = diagonal
    ET.SubElement(el, "inertia", ixx=_f(ixx), ixy="0", ixz="0", iyy=_f(iyy), iyz="0", izz=_f(izz))


def _shape(link_el: ET.Element, name: str, material: str, xyz, rpy, geometry: str, **size: str) -> None:
    """The same primitive as the link's visual (`NAME_visual`) and its collision (`NAME`)."""
    for kind in ("visual", "collision"):
        el = ET.SubElement(link_el, kind, name=f"{name}_visual" if kind == "visual" else name)
        _origin(el, xyz, rpy)
        ET.SubElement(ET.SubElement(el, "geometry"), geometry, **size)
        if kind == "visual":
            ET.SubElement(el, "material", name=material)


def robot_urdf(robot: Robot) -> str:
    """The URDF of `robot` (see the module docstring), as an XML document string."""
    root = ET.Element("robot", name=robot.name)
    for name, rgba in COLOURS.items():
        ET.SubElement(ET.SubElement(root, "material", name=name), "color", rgba=_v(*rgba))

    base = ET.SubElement(root, "link", name=LINK_BASE)
    sx, sy, sz = robot.body_size
    m = robot.body_mass
    _inertial(base, m, (0.0, 0.0, 0.0), (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12))
    _shape(base, "trunk", "trunk", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "box", size=_v(sx, sy, sz))

    servo = robot.servo
    for leg in robot.legs:
        parent = LINK_BASE
        for j, jname in enumerate(JOINT_NAMES):
            link = robot.links[j]
            name = f"{leg.name}_{jname}"
            link_el = ET.SubElement(root, "link", name=name)
            mass, com, perpendicular, axial = rod_inertial(link, LINK_RADIUS[j])
            d = DIRECTIONS[j]
            diagonal = [perpendicular] * 3
            diagonal[[abs(c) for c in d].index(1.0)] = axial
            _inertial(link_el, mass, tuple(c * com for c in d), diagonal)
            # a cylinder is along its own z: turned onto x for coxa and femur
            rpy = (0.0, math.pi / 2, 0.0) if d[0] else (0.0, 0.0, 0.0)
            _shape(link_el, name, jname, tuple(c * link.length / 2 for c in d), rpy, "cylinder",
                   radius=_f(LINK_RADIUS[j]), length=_f(link.length))
            if j == 2:
                _shape(link_el, f"{leg.name}_foot", "foot", tuple(c * link.length for c in d), (0.0, 0.0, 0.0),
                       "sphere", radius=_f(robot.foot_radius))

            joint = ET.SubElement(root, "joint", name=name, type="revolute")
            if j == 0:
                _origin(joint, leg.mount, (0.0, 0.0, leg.yaw))
            else:
                _origin(joint, (robot.links[j - 1].length, 0.0, 0.0))
            ET.SubElement(joint, "parent", link=parent)
            ET.SubElement(joint, "child", link=name)
            ET.SubElement(joint, "axis", xyz=_v(*AXES[j]))
            limits = leg.joints[j]
            ET.SubElement(joint, "limit", lower=_f(limits.lower), upper=_f(limits.upper),
                          effort=_f(servo.stall_torque), velocity=_f(servo.no_load_speed))
            ET.SubElement(joint, "dynamics", damping=_f(servo.reflected_damping),
                          friction=_f(servo.reflected_friction))
            parent = name

        foot = f"{leg.name}_{LEG_LINKS[3]}"
        ET.SubElement(root, "link", name=foot)
        joint = ET.SubElement(root, "joint", name=foot, type="fixed")
        _origin(joint, (0.0, 0.0, -robot.tibia.length))
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=foot)

    ET.indent(root)
    comment = ("<!-- Generated by gait.urdf.robot_urdf from the robot description; joint values are "
               "the DESIGN section 4 joint angles. Do not edit by hand. -->\n")
    return '<?xml version="1.0"?>\n' + comment + ET.tostring(root, encoding="unicode") + "\n"
