"""Leg odometry: the body pose from the feet that stand on the ground.

SCARAB has no IMU. Feet in stance do not move in the world, so the body pose is the rigid
transform that best maps their measured positions (forward kinematics of the measured joints,
body frame) onto their remembered world positions (Kabsch). A foot that lands is added at the
world position the current pose gives it. The world frame is the body frame at start-up, taken
as level. Drift comes only from slipping feet and the 10-bit joint readout; the controller pulls
the estimate's vertical toward the foothold plane's normal (`correct_up`), and levels the body
on that plane itself (docs/design/gait-controller.md). Plain floats (`gait.vec3`): a fit of up
to six feet, each body phase.
"""
from __future__ import annotations

import math

import numpy as np

from gait.vec3 import IDENTITY, Mat3, Vec3, cross, dot, mat_mul, mat_t_vec, mat_vec, norm, transpose


def kabsch(src, dst) -> tuple[Mat3, Vec3]:
    """Rotation r and translation t minimising sum |r @ src_i + t - dst_i|^2 (rows of 3 floats).

    Horn's quaternion form of Kabsch's problem, solved as QCP does (Theobald 2005): the optimal
    rotation's quaternion is the eigenvector of the largest eigenvalue of a symmetric 4x4 matrix
    built from the cross-covariance; that eigenvalue is the largest root of its characteristic
    quartic, found by Newton's method from an upper bound, and the eigenvector is a column of the
    adjugate of (N - lambda I). About 150 float operations, a third of numpy's 3x3 SVD call
    here; it agrees with the SVD solution to 1e-14, and falls back to it where the eigenvalue is
    not simple (feet in a line: no rotation is best)."""
    n = len(src)
    csx, csy, csz = (sum(p[k] for p in src) / n for k in range(3))
    cdx, cdy, cdz = (sum(p[k] for p in dst) / n for k in range(3))
    sxx = sxy = sxz = syx = syy = syz = szx = szy = szz = g = 0.0
    for (px, py, pz), (qx, qy, qz) in zip(src, dst):
        ax, ay, az, bx, by, bz = px - csx, py - csy, pz - csz, qx - cdx, qy - cdy, qz - cdz
        sxx += ax * bx
        sxy += ax * by
        sxz += ax * bz
        syx += ay * bx
        syy += ay * by
        syz += ay * bz
        szx += az * bx
        szy += az * by
        szz += az * bz
        g += ax * ax + ay * ay + az * az + bx * bx + by * by + bz * bz
    # Horn's N (trace 0), and its characteristic polynomial l^4 + c2 l^2 + c1 l + c0
    nm = ((sxx + syy + szz, syz - szy, szx - sxz, sxy - syx),
          (syz - szy, sxx - syy - szz, sxy + syx, szx + sxz),
          (szx - sxz, sxy + syx, syy - sxx - szz, syz + szy),
          (sxy - syx, szx + sxz, syz + szy, szz - sxx - syy))
    c2 = -2.0 * (sxx * sxx + sxy * sxy + sxz * sxz + syx * syx + syy * syy + syz * syz + szx * szx
                 + szy * szy + szz * szz)
    c1 = -8.0 * (sxx * (syy * szz - syz * szy) - sxy * (syx * szz - syz * szx) + sxz * (syx * szy - syy * szx))
    c0 = _det4(nm)
    lam = 0.5 * g  # >= the largest eigenvalue: Newton descends onto it
    for _ in range(50):
        l2 = lam * lam
        b = (l2 + c2) * lam
        a = b + c1
        slope = 2.0 * l2 * lam + b + a
        if slope == 0.0:  # a double root: feet in a line (or all at one point)
            break
        delta = (a * lam + c0) / slope
        lam -= delta
        if abs(delta) <= 1e-15 * abs(lam):
            break
    m = tuple(tuple(v - lam if i == j else v for j, v in enumerate(row)) for i, row in enumerate(nm))
    q = _adjugate_column0(m)
    big = max(range(4), key=lambda k: abs(q[k]))
    if big != 0 and abs(q[0]) < 0.5 * abs(q[big]):  # a turn near 180 deg: the best column is another
        q = _adjugate_column(m, big)
    qq = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    if not qq > (1e-12 * abs(lam) ** 3) ** 2:
        return _kabsch_svd(src, dst)
    k = 1.0 / math.sqrt(qq)
    w, x, y, z = q[0] * k, q[1] * k, q[2] * k, q[3] * k
    r = ((w * w + x * x - y * y - z * z, 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
         (2.0 * (x * y + w * z), w * w - x * x + y * y - z * z, 2.0 * (y * z - w * x)),
         (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z))
    rx, ry, rz = mat_vec(r, (csx, csy, csz))
    return r, (cdx - rx, cdy - ry, cdz - rz)


def _pair_minors(r, s) -> tuple:
    """The 2x2 minors of rows r and s of a 4x4 matrix, columns (0 1, 0 2, 0 3, 1 2, 1 3, 2 3)."""
    return (r[0] * s[1] - r[1] * s[0], r[0] * s[2] - r[2] * s[0], r[0] * s[3] - r[3] * s[0],
            r[1] * s[2] - r[2] * s[1], r[1] * s[3] - r[3] * s[1], r[2] * s[3] - r[3] * s[2])


def _det4(m) -> float:
    """det of a 4x4 by Laplace's expansion on its first two rows."""
    s01, s02, s03, s12, s13, s23 = _pair_minors(m[0], m[1])
    t01, t02, t03, t12, t13, t23 = _pair_minors(m[2], m[3])
    return s01 * t23 - s02 * t13 + s03 * t12 + s12 * t03 - s13 * t02 + s23 * t01


def _adjugate_column0(m) -> tuple[float, float, float, float]:
    """`_adjugate_column(m, 0)`, from the 2x2 minors of the last two rows."""
    _, m1, _, _ = m
    t01, t02, t03, t12, t13, t23 = _pair_minors(m[2], m[3])
    return (m1[1] * t23 - m1[2] * t13 + m1[3] * t12, -(m1[0] * t23 - m1[2] * t03 + m1[3] * t02),
            m1[0] * t13 - m1[1] * t03 + m1[3] * t01, -(m1[0] * t12 - m1[1] * t02 + m1[2] * t01))


def _minor(m, i: int, j: int) -> float:
    """The determinant of the 4x4 m without row i and column j."""
    (a, b, c) = ([v for k, v in enumerate(row) if k != j] for r, row in enumerate(m) if r != i)
    return a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])


def _adjugate_column(m, j: int) -> tuple[float, float, float, float]:
    """Column j of the adjugate of the symmetric 4x4 m: parallel to its null vector when m is
    of rank 3 (the cofactors of row j, by symmetry)."""
    return tuple((-1.0) ** (i + j) * _minor(m, j, i) for i in range(4))


def _kabsch_svd(src, dst) -> tuple[Mat3, Vec3]:
    """`kabsch` by numpy's SVD of the cross-covariance, with Kabsch's reflection fix."""
    a, b = np.array(src, dtype=float), np.array(dst, dtype=float)
    cs, cd = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - cs).T @ (b - cd))
    d = 1.0 if np.linalg.det(u) * np.linalg.det(vt) >= 0.0 else -1.0  # sign of det(V U^T)
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = cd - r @ cs
    return tuple(map(tuple, r.tolist())), tuple(t.tolist())


def _rotation_between(a: Vec3, b: Vec3) -> Mat3:
    """The smallest rotation taking unit vector a to unit vector b."""
    vx, vy, vz = cross(a, b)
    c = dot(a, b)
    if math.sqrt(vx * vx + vy * vy + vz * vz) < 1e-12:
        return IDENTITY
    k = 1.0 / (1.0 + c)
    xx, yy, zz, xy, xz, yz = vx * vx, vy * vy, vz * vz, vx * vy, vx * vz, vy * vz
    # I + [v]x + [v]x^2 / (1 + c)
    return ((1.0 - (yy + zz) * k, -vz + xy * k, vy + xz * k),
            (vz + xy * k, 1.0 - (xx + zz) * k, -vx + yz * k),
            (-vy + xz * k, vx + yz * k, 1.0 - (xx + yy) * k))


class LegOdometry:
    def __init__(self):
        self.rotation: Mat3 = IDENTITY  # body -> world
        self.position: Vec3 = (0.0, 0.0, 0.0)
        self.feet_world: list[Vec3] = [(0.0, 0.0, 0.0)] * 6
        self.anchored = [False] * 6

    def reset(self, feet_body) -> None:
        """Start-up: the body frame is the world frame; every foot is on the ground."""
        self.rotation = IDENTITY
        self.position = (0.0, 0.0, 0.0)
        self.feet_world = [tuple(p) for p in _rows(feet_body)]
        self.anchored = [True] * 6

    def lift(self, leg: int) -> None:
        self.anchored[leg] = False

    def land(self, leg: int, foot_body) -> None:
        x, y, z = mat_vec(self.rotation, (float(foot_body[0]), float(foot_body[1]), float(foot_body[2])))
        px, py, pz = self.position
        self.feet_world[leg] = (x + px, y + py, z + pz)
        self.anchored[leg] = True

    def update(self, feet_body) -> None:
        """Re-fit the pose to the anchored feet (needs three, not in a line)."""
        idx = [k for k, on in enumerate(self.anchored) if on]
        if len(idx) < 3:
            return
        rows = _rows(feet_body)
        r, t = kabsch([rows[k] for k in idx], [self.feet_world[k] for k in idx])
        if math.isfinite(sum(r[0]) + sum(r[1]) + sum(r[2]) + sum(t)):
            self.rotation, self.position = r, t

    def correct_up(self, ground_normal_body, gain: float) -> None:
        """Pull the estimated vertical a fraction `gain` toward the normal of the ground under the
        feet (body frame): over many steps the ground is level on average, which bounds the drift
        of pure odometry while a single bump hardly moves the estimate (a complementary filter)."""
        u = self.up_in_body
        length = norm(ground_normal_body)
        n = tuple(float(c) / length for c in ground_normal_body)
        target = tuple(u[k] + gain * (n[k] - u[k]) for k in range(3))
        length = norm(target)
        target = (target[0] / length, target[1] / length, target[2] / length)
        c = _rotation_between(target, u)  # body-frame correction: maps target -> u
        new_rotation = mat_mul(self.rotation, c)
        # Re-express the remembered footholds so they stay consistent with the corrected pose.
        delta = mat_mul(new_rotation, transpose(self.rotation))
        px, py, pz = self.position
        moved = []
        for x, y, z in self.feet_world:
            dx, dy, dz = mat_vec(delta, (x - px, y - py, z - pz))
            moved.append((dx + px, dy + py, dz + pz))
        self.feet_world = moved
        self.rotation = new_rotation

    @property
    def up_in_body(self) -> Vec3:
        """The world's +z axis expressed in the body frame."""
        return mat_t_vec(self.rotation, (0.0, 0.0, 1.0))

    def tilt(self) -> float:
        return math.acos(max(-1.0, min(1.0, self.rotation[2][2])))

    def yaw(self) -> float:
        return math.atan2(self.rotation[1][0], self.rotation[0][0])


def _rows(points) -> list:
    return points.tolist() if isinstance(points, np.ndarray) else list(points)
