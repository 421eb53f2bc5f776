"""3-vectors and 3x3 matrices as tuples of floats, for the control tick.

numpy's per-call overhead (about a microsecond, several when its code is not in cache, as
between 10 ms ticks) is many times the arithmetic of a 3-vector, so the per-tick geometry
(body levelling, leg odometry, swing targets) runs on plain floats; numpy stays where arrays
are large or an algorithm is (the SVD of odometry's fit). Matrices are rows: m[i][j].
"""
from __future__ import annotations

import math

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def norm(v) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def mat_vec(m: Mat3, v) -> Vec3:
    x, y, z = v
    return (m[0][0] * x + m[0][1] * y + m[0][2] * z,
            m[1][0] * x + m[1][1] * y + m[1][2] * z,
            m[2][0] * x + m[2][1] * y + m[2][2] * z)


def mat_t_vec(m: Mat3, v) -> Vec3:
    """m transposed times v."""
    x, y, z = v
    return (m[0][0] * x + m[1][0] * y + m[2][0] * z,
            m[0][1] * x + m[1][1] * y + m[2][1] * z,
            m[0][2] * x + m[1][2] * y + m[2][2] * z)


def mat_mul(a: Mat3, b: Mat3) -> Mat3:
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = b
    return tuple((r0 * b00 + r1 * b10 + r2 * b20, r0 * b01 + r1 * b11 + r2 * b21,
                  r0 * b02 + r1 * b12 + r2 * b22) for r0, r1, r2 in a)


def transpose(m: Mat3) -> Mat3:
    return ((m[0][0], m[1][0], m[2][0]), (m[0][1], m[1][1], m[2][1]), (m[0][2], m[1][2], m[2][2]))


def det(m: Mat3) -> float:
    (a, b, c), (d, e, f), (g, h, i) = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def rodrigues(k: Vec3, theta: float) -> Mat3:
    """The rotation by theta about the unit axis k: I + sin(theta) K + (1 - cos(theta)) K^2,
    K the cross-product matrix of k."""
    kx, ky, kz = k
    s, c1 = math.sin(theta), 1.0 - math.cos(theta)
    xx, yy, zz = kx * kx, ky * ky, kz * kz
    xy, xz, yz = kx * ky, kx * kz, ky * kz
    return ((1.0 - c1 * (yy + zz), -s * kz + c1 * xy, s * ky + c1 * xz),
            (s * kz + c1 * xy, 1.0 - c1 * (xx + zz), -s * kx + c1 * yz),
            (-s * ky + c1 * xz, s * kx + c1 * yz, 1.0 - c1 * (xx + yy)))
