"""Leg kinematics in the DESIGN section 4 convention, and body <-> leg frame transforms.

Foot in the leg frame (x radially outward along the mount yaw, z up, origin on the coxa axis):
    rho = a_c + a_f cos(tf) + a_t sin(tf + tt)
    z   = a_f sin(tf) - a_t cos(tf + tt)
    x = rho cos(tc),  y = rho sin(tc)
The analytic IK picks the knee-up branch (|tt| <= pi/2), the only one the SCARAB leg uses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gait.robot import Leg, Robot


class UnreachableError(ValueError):
    """An IK target outside the leg's workspace or joint limits (never a NaN)."""


@dataclass(frozen=True)
class LegKinematics:
    """FK/IK of one leg, with its mount in the body frame and its joint limits."""

    name: str
    a_c: float
    a_f: float
    a_t: float
    mount: np.ndarray  # (3,) coxa axis position in the body frame
    yaw: float
    lower: np.ndarray  # (3,) joint limits, rad
    upper: np.ndarray

    @classmethod
    def from_robot(cls, robot: Robot, leg: Leg) -> "LegKinematics":
        return cls(
            name=leg.name,
            a_c=robot.coxa.length,
            a_f=robot.femur.length,
            a_t=robot.tibia.length,
            mount=np.array(leg.mount, dtype=float),
            yaw=leg.yaw,
            lower=np.array([j.lower for j in leg.joints]),
            upper=np.array([j.upper for j in leg.joints]),
        )

    def __post_init__(self):
        # Plain floats for the per-tick IK (`ik_nearest_body`): element access on the numpy
        # fields costs more than the trigonometry.
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        object.__setattr__(self, "_frame", (c, s, *map(float, self.mount)))
        object.__setattr__(self, "_limits", tuple(zip(map(float, self.lower), map(float, self.upper))))
        a_f, a_t = self.a_f, self.a_t
        # the reachable annulus around the femur joint, and the law of cosines' constants
        object.__setattr__(self, "_ik", (abs(a_t - a_f) * 1.0001, (a_f + a_t) * 0.9999, a_f * a_f, a_t * a_t,
                                         2.0 * a_f * a_t))

    # --- forward -----------------------------------------------------------------------
    def fk(self, q) -> np.ndarray:
        """Foot position in the leg frame for joint angles q = (coxa, femur, tibia)."""
        tc, tf, tt = float(q[0]), float(q[1]), float(q[2])
        rho = self.a_c + self.a_f * math.cos(tf) + self.a_t * math.sin(tf + tt)
        z = self.a_f * math.sin(tf) - self.a_t * math.cos(tf + tt)
        return np.array([rho * math.cos(tc), rho * math.sin(tc), z])

    def fk_body(self, q) -> np.ndarray:
        return np.array(self.foot_body(float(q[0]), float(q[1]), float(q[2])))

    def foot_body(self, tc: float, tf: float, tt: float) -> tuple[float, float, float]:
        """`fk_body` in plain floats, the control tick's forward kinematics."""
        rho = self.a_c + self.a_f * math.cos(tf) + self.a_t * math.sin(tf + tt)
        z = self.a_f * math.sin(tf) - self.a_t * math.cos(tf + tt)
        x, y = rho * math.cos(tc), rho * math.sin(tc)
        c, s, mx, my, mz = self._frame
        return (c * x - s * y + mx, s * x + c * y + my, z + mz)

    # --- inverse -----------------------------------------------------------------------
    def ik(self, p) -> np.ndarray:
        """Joint angles putting the foot at p (leg frame). Raises UnreachableError."""
        q = self._solve(p)
        bad = (q < self.lower - 1e-9) | (q > self.upper + 1e-9)
        if bad.any():
            j = int(np.argmax(bad))
            names = ("coxa", "femur", "tibia")
            raise UnreachableError(
                f"{self.name}: target ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m needs {names[j]} "
                f"{q[j]:.3f} rad, outside its limits [{self.lower[j]:.3f}, {self.upper[j]:.3f}]"
            )
        return q

    def _solve(self, p) -> np.ndarray:
        """Analytic IK, knee-up branch, without the joint-limit check."""
        x, y, z = float(p[0]), float(p[1]), float(p[2])
        if not all(math.isfinite(v) for v in (x, y, z)):
            raise UnreachableError(f"{self.name}: target {x, y, z} is not finite")
        rho = math.hypot(x, y)
        if rho < 1e-6:
            raise UnreachableError(f"{self.name}: target on the coxa axis, coxa angle undefined")
        tc = math.atan2(y, x)
        r = rho - self.a_c
        d2 = r * r + z * z
        s = (d2 - self.a_f**2 - self.a_t**2) / (2.0 * self.a_f * self.a_t)
        if not -1.0 <= s <= 1.0:
            reach = "far" if s > 1.0 else "close"
            raise UnreachableError(
                f"{self.name}: target ({x:.4f}, {y:.4f}, {z:.4f}) m is too {reach} to reach "
                f"(femur-to-foot distance {math.sqrt(d2):.4f} m)"
            )
        tt = math.asin(s)
        a = self.a_f + self.a_t * s
        b = -self.a_t * math.cos(tt)
        tf = math.atan2(z, r) - math.atan2(b, a)
        tf = (tf + math.pi) % (2 * math.pi) - math.pi
        return np.array([tc, tf, tt])

    def ik_nearest(self, p) -> np.ndarray:
        """IK of the nearest reachable point: the target is pulled onto the reachable annulus
        around the femur joint and the angles are clipped to the limits. For planners that must
        never stop the robot on a slightly infeasible sample; exact targets use `ik`."""
        return np.array(self.nearest_angles(float(p[0]), float(p[1]), float(p[2])))

    def nearest_angles(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """`ik_nearest` in plain floats (leg frame), the control tick's IK (clamps written as
        conditionals: min/max calls cost more than the trigonometry here)."""
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise UnreachableError(f"{self.name}: target {x, y, z} is not finite")
        a_c, a_f, a_t = self.a_c, self.a_f, self.a_t
        d_min, d_max, ff, tt2, ft2 = self._ik
        rho = math.hypot(x, y)
        tc = math.atan2(y, x) if rho > 1e-6 else 0.0
        r = rho - a_c
        d = math.hypot(r, z)
        if d < 1e-9:
            r, z, d = d_min, 0.0, d_min
        k = (d_max if d > d_max else (d_min if d < d_min else d)) / d
        # Off the coxa axis; a target pulled within 1 mm of it may leave the annulus again,
        # so the knee angle is clipped too.
        r = a_c + r * k
        r = (r if r > 1e-3 else 1e-3) - a_c
        z *= k
        s = (r * r + z * z - ff - tt2) / ft2
        s = 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
        tt = math.asin(s)
        tf = math.atan2(z, r) - math.atan2(-a_t * math.cos(tt), a_f + a_t * s)
        tf = (tf + math.pi) % (2 * math.pi) - math.pi
        (lc, uc), (lf, uf), (lt, ut) = self._limits
        return (uc if tc > uc else (lc if tc < lc else tc), uf if tf > uf else (lf if tf < lf else tf),
                ut if tt > ut else (lt if tt < lt else tt))

    def ik_body(self, p_body) -> np.ndarray:
        return self.ik(self.body_to_leg(p_body))

    def ik_nearest_body(self, p_body) -> np.ndarray:
        return np.array(self.nearest_angles_body(float(p_body[0]), float(p_body[1]), float(p_body[2])))

    def nearest_angles_body(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        c, s, mx, my, mz = self._frame
        dx, dy = x - mx, y - my
        return self.nearest_angles(c * dx + s * dy, -s * dx + c * dy, z - mz)

    def reachable(self, p) -> bool:
        try:
            self.ik(p)
        except UnreachableError:
            return False
        return True

    # --- frames ------------------------------------------------------------------------
    def leg_to_body(self, p) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]]) + self.mount

    def body_to_leg(self, p) -> np.ndarray:
        d = np.asarray(p, dtype=float) - self.mount
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])


def ik_nearest_all(legs: tuple[LegKinematics, ...], feet_body) -> np.ndarray:
    """(n, 3) body-frame foot targets (an array or rows of 3 floats) -> (3n,) joint angles,
    `ik_nearest_body` of each leg: a stance tick's 18 joints in one array (plain floats inside;
    six numpy round trips cost more than the solves)."""
    out = []
    rows = feet_body.tolist() if isinstance(feet_body, np.ndarray) else feet_body
    for k, (x, y, z) in zip(legs, rows):
        out += k.nearest_angles_body(x, y, z)
    return np.array(out)


def robot_kinematics(robot: Robot) -> tuple[LegKinematics, ...]:
    """One LegKinematics per leg, in the canonical leg order."""
    return tuple(LegKinematics.from_robot(robot, leg) for leg in robot.legs)
