"""The robot's link frames: the pose of every link in its parent's frame at joint angles q.

The tree (DESIGN section 4 conventions), per leg in LEG_NAMES order:

    base_link --coxa--> {LEG}_coxa --femur--> {LEG}_femur --tibia--> {LEG}_tibia --fixed--> {LEG}_foot

* coxa frame: origin at the leg mount, rotated by yaw + theta_c about the body z axis;
* femur frame: a_c along coxa x, rotated by theta_f about coxa -y (+ = femur tip up);
* tibia frame: a_f along femur x, rotated by theta_t about femur -y (+ = tibia outward/up);
  the tibia lies along its frame's -z (theta_t = 0: perpendicular to the femur, pointing down);
* foot frame: a_t along tibia -z, not rotated.

So the foot origin in base_link is `LegKinematics.foot_body(tc, tf, tt)`, and these are the
frames of the URDF (`gait.urdf`). Plain floats and `math`: the per-robot constants are built
once (`LinkFrames`, cached per Robot object) and a call costs a few tens of microseconds
(docs/design/urdf.md).
"""
from __future__ import annotations

import math
from typing import NamedTuple

from gait.robot import LEG_NAMES, N_JOINTS, Robot

LINK_BASE = "base_link"
LEG_LINKS = ("coxa", "femur", "tibia", "foot")

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # (x, y, z, w)


class LinkTransform(NamedTuple):
    """The pose of `child` in `parent`'s frame (immutable; a tuple, so cheap to build)."""

    parent: str
    child: str
    translation: Vec3  # m, child origin in the parent frame
    rotation: Quat  # unit quaternion (x, y, z, w), child frame in the parent frame


def link_names(robot: Robot) -> tuple[str, ...]:
    """"base_link", then per leg in LEG_NAMES order its coxa, femur, tibia and foot links."""
    return frames_of(robot).names


def link_transforms(robot: Robot, q) -> list[LinkTransform]:
    """The 24 parent->child transforms at joint angles q (18, leg-major, gait.robot order):
    per leg its coxa (parent base_link), femur, tibia and foot (fixed) in that order."""
    return frames_of(robot).transforms(q)


class LinkFrames:
    """One robot's link-frame constants (mounts, yaws, link lengths) and its `transforms`."""

    __slots__ = ("robot", "names", "_legs", "_foot")

    def __init__(self, robot: Robot):
        if tuple(leg.name for leg in robot.legs) != LEG_NAMES:
            raise ValueError(f"robot legs must be {', '.join(LEG_NAMES)} in that order")
        self.robot = robot
        self.names = (LINK_BASE,) + tuple(f"{leg}_{link}" for leg in LEG_NAMES for link in LEG_LINKS)
        a_c, a_f = robot.coxa.length, robot.femur.length
        # per leg: names, the coxa translation, half the mount yaw, the femur/tibia translations
        self._legs = tuple(
            (f"{leg.name}_coxa", f"{leg.name}_femur", f"{leg.name}_tibia",
             tuple(map(float, leg.mount)), 0.5 * leg.yaw, (a_c, 0.0, 0.0), (a_f, 0.0, 0.0))
            for leg in robot.legs
        )
        # The foot transforms do not depend on q: built once, shared (they are immutable).
        foot = (0.0, 0.0, -robot.tibia.length)
        self._foot = tuple(LinkTransform(f"{leg.name}_tibia", f"{leg.name}_foot", foot, (0.0, 0.0, 0.0, 1.0))
                           for leg in robot.legs)

    def transforms(self, q) -> list[LinkTransform]:
        """See `link_transforms`."""
        if hasattr(q, "tolist"):  # numpy: one conversion beats 18 scalar reads
            q = q.tolist()
        if len(q) != N_JOINTS:
            raise ValueError(f"q: expected {N_JOINTS} joint angles, got {len(q)}")
        sin, cos, new = math.sin, math.cos, LinkTransform
        out = []
        append = out.append
        for i, (coxa, femur, tibia, mount, half_yaw, t_femur, t_tibia) in enumerate(self._legs):
            hc = half_yaw + 0.5 * q[3 * i]
            hf = 0.5 * q[3 * i + 1]
            ht = 0.5 * q[3 * i + 2]
            # about +z by yaw + theta_c; about -y by theta_f and by theta_t
            append(new(LINK_BASE, coxa, mount, (0.0, 0.0, sin(hc), cos(hc))))
            append(new(coxa, femur, t_femur, (0.0, -sin(hf), 0.0, cos(hf))))
            append(new(femur, tibia, t_tibia, (0.0, -sin(ht), 0.0, cos(ht))))
            append(self._foot[i])
        return out


_CACHE: dict[int, tuple[Robot, LinkFrames]] = {}
_CACHE_SIZE = 16


def frames_of(robot: Robot) -> LinkFrames:
    """The `LinkFrames` of this Robot object, built on first use (looked up by identity: hashing
    a Robot would cost more than the transforms)."""
    hit = _CACHE.get(id(robot))
    if hit is not None and hit[0] is robot:
        return hit[1]
    frames = LinkFrames(robot)
    if len(_CACHE) >= _CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)), None)
    _CACHE[id(robot)] = (robot, frames)
    return frames


# --- composing (tests, plots; not the control tick) ----------------------------------------


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """The rotation a then b in a's frame (a * b), quaternions (x, y, z, w)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def quat_rotate(q: Quat, v: Vec3) -> Vec3:
    """v rotated by the unit quaternion q (x, y, z, w)."""
    x, y, z, w = q
    vx, vy, vz = v
    # t = 2 (q_xyz x v); v' = v + w t + q_xyz x t
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz, vz + w * tz + x * ty - y * tx)


def base_poses(robot: Robot, q) -> dict[str, tuple[Vec3, Quat]]:
    """Every link's (translation, rotation) in base_link at q, the transforms composed."""
    poses: dict[str, tuple[Vec3, Quat]] = {LINK_BASE: ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))}
    for t in link_transforms(robot, q):
        p, r = poses[t.parent]
        d = quat_rotate(r, t.translation)
        poses[t.child] = ((p[0] + d[0], p[1] + d[1], p[2] + d[2]), quat_multiply(r, t.rotation))
    return poses
