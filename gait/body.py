"""Body motion and levelling as rigid transforms of the stance feet in the body frame.

A body move is applied to the feet, not the body: if the body translates by d and yaws by psi,
a foot fixed on the ground appears at R_z(-psi) (p - d) in the new body frame. Levelling rotates
and lifts the body so that the plane fitted through the actual footholds becomes horizontal at
the stand height. Without an IMU (SCARAB has position feedback only), the foothold plane is the
best available estimate of the ground's attitude under the body.

The arithmetic is on plain floats (`gait.vec3`): a body phase handles six 3-vectors and a 3x3
rotation per tick, sizes at which each numpy call costs more than the arithmetic it does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gait.vec3 import IDENTITY, Mat3, Vec3, mat_mul, mat_vec, norm, rodrigues


def rot_z(angle: float) -> Mat3:
    c, s = math.cos(angle), math.sin(angle)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


def rotvec_to_matrix(v) -> Mat3:
    """Rodrigues' formula."""
    theta = norm(v)
    if theta < 1e-12:
        return IDENTITY
    return rodrigues((v[0] / theta, v[1] / theta, v[2] / theta), theta)


def matrix_to_rotvec(r: Mat3) -> Vec3:
    cos = max(-1.0, min(1.0, (r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0))
    theta = math.acos(cos)
    if theta < 1e-9:
        return (0.0, 0.0, 0.0)
    k = theta / (2.0 * math.sin(theta))
    return ((r[2][1] - r[1][2]) * k, (r[0][2] - r[2][0]) * k, (r[1][0] - r[0][1]) * k)


@dataclass(frozen=True)
class FootTransform:
    """p_new = rotation @ p + translation, interpolated along s in [0, 1] (the rotation by the
    fraction s of its angle about its axis, the translation scaled by s)."""

    rotvec: Vec3
    translation: Vec3

    @classmethod
    def identity(cls) -> "FootTransform":
        return cls((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    def at(self, s: float) -> tuple[Mat3, Vec3]:
        v, t = self.rotvec, self.translation
        return rotvec_to_matrix((v[0] * s, v[1] * s, v[2] * s)), (t[0] * s, t[1] * s, t[2] * s)

    def apply_rows(self, points, s: float = 1.0) -> list[Vec3]:
        """The transform at s of each point (rows of 3 floats)."""
        (r0, r1, r2), (tx, ty, tz) = self.at(s)
        return [(r0[0] * x + r0[1] * y + r0[2] * z + tx, r1[0] * x + r1[1] * y + r1[2] * z + ty,
                 r2[0] * x + r2[1] * y + r2[2] * z + tz) for x, y, z in points]

    def apply(self, points: np.ndarray, s: float = 1.0) -> np.ndarray:
        """(n, 3) points -> (n, 3) transformed at s."""
        return np.array(self.apply_rows(np.asarray(points, dtype=float).tolist(), s))


def fit_plane(points) -> tuple[float, float, float]:
    """Least-squares z = a x + b y + c through the points (rows of 3 numbers).

    The centred 2x2 normal equations in closed form; degenerate (collinear) footholds fall
    back to lstsq's minimum-norm answer."""
    pts = points.tolist() if isinstance(points, np.ndarray) else points
    n = len(pts)
    mx = sum(p[0] for p in pts) / n
    my = sum(p[1] for p in pts) / n
    mz = sum(p[2] for p in pts) / n
    sxx = syy = sxy = sxz = syz = 0.0
    for x, y, z in pts:
        dx, dy, dz = x - mx, y - my, z - mz
        sxx += dx * dx
        syy += dy * dy
        sxy += dx * dy
        sxz += dx * dz
        syz += dy * dz
    det = sxx * syy - sxy * sxy
    if det <= 1e-12 * max(sxx * syy, 1e-30):
        a = np.array([[p[0], p[1], 1.0] for p in pts])
        (ca, cb, cc), *_ = np.linalg.lstsq(a, np.array([p[2] for p in pts]), rcond=None)
        return float(ca), float(cb), float(cc)
    ca = (sxz * syy - syz * sxy) / det
    cb = (syz * sxx - sxz * sxy) / det
    return ca, cb, mz - ca * mx - cb * my


def levelling_rotation(up, max_tilt: float) -> Vec3:
    """Rotation vector turning the direction `up` (body frame) to +z, limited to `max_tilt`."""
    length = norm(up)
    nx, ny, nz = up[0] / length, up[1] / length, up[2] / length
    ax, ay = ny, -nx  # n x (0, 0, 1)
    s = math.hypot(ax, ay)
    if s < 1e-12:
        return (0.0, 0.0, 0.0)
    angle = min(math.atan2(s, nz), max_tilt)
    return (ax / s * angle, ay / s * angle, 0.0)


def plane_normal(plane: tuple[float, float, float]) -> Vec3:
    a, b, _ = plane
    length = math.sqrt(a * a + b * b + 1.0)
    return (-a / length, -b / length, 1.0 / length)


def body_step(
    footholds,
    *,
    up=None,
    stand_height: float,
    max_tilt: float,
    max_lift: float,
    displacement,
    yaw: float,
) -> FootTransform:
    """The stance-feet transform of one body phase: levelling (if footholds) then motion.

    footholds: (n, 3) actual foot positions in the body frame (rows of 3 numbers), or None for
        no levelling.
    up: the world's vertical in the body frame (leg odometry); without it the body is levelled
        parallel to the plane through the footholds.
    displacement: body translation (x, y) in the levelled frame; yaw: body rotation, rad.
    """
    r_lev = IDENTITY
    oz = 0.0
    if footholds is not None and len(footholds) >= 3:
        pts = footholds.tolist() if isinstance(footholds, np.ndarray) else footholds
        normal = plane_normal(fit_plane(pts)) if up is None else up
        r_lev = rotvec_to_matrix(levelling_rotation(normal, max_tilt))
        # Height above the footholds' plane under the body centre, seen in the levelled frame;
        # the change per phase is limited.
        intercept = fit_plane([mat_vec(r_lev, p) for p in pts])[2]
        oz = min(max(intercept + stand_height, -max_lift), max_lift)
    r_move = rot_z(-yaw)
    tx, ty, tz = mat_vec(r_move, (float(displacement[0]), float(displacement[1]), oz))
    return FootTransform(matrix_to_rotvec(mat_mul(r_move, r_lev)), (-tx, -ty, -tz))


def smoothstep(u: float) -> float:
    """3u^2 - 2u^3 on [0, 1]: a move that starts and ends at rest."""
    return u * u * (3.0 - 2.0 * u)


@dataclass
class FeetMove:
    """A straight Cartesian move of all feet from `start` to `end` (6, 3) over `ticks` ticks
    (standing up, sitting down); `tick` counts the ticks done."""

    start: np.ndarray
    end: np.ndarray
    ticks: int
    tick: int = 0

    def feet(self) -> np.ndarray:
        return self.start + (self.end - self.start) * smoothstep(self.tick / self.ticks)

    @property
    def done(self) -> bool:
        return self.tick >= self.ticks


@dataclass
class BodyPhase:
    """One body phase: the stance feet `start` (6, 3) carried along `transform` over `ticks`
    ticks; `tick` counts the ticks done."""

    transform: FootTransform
    start: np.ndarray
    ticks: int
    tick: int = 0

    def __post_init__(self):
        self._rows = self.start.tolist()

    def feet_rows(self) -> list[Vec3]:
        """The feet at this tick, rows of 3 floats."""
        return self.transform.apply_rows(self._rows, smoothstep(self.tick / self.ticks))

    def feet(self) -> np.ndarray:
        return np.array(self.feet_rows())

    def final_foot(self, leg: int) -> np.ndarray:
        """Where the phase leaves the foot of `leg` (its last tick's, to the bit)."""
        return np.array(self.transform.apply_rows(self._rows[leg : leg + 1], 1.0)[0])

    @property
    def done(self) -> bool:
        return self.tick >= self.ticks
