"""Body motion and levelling as rigid transforms of the stance feet in the body frame.

A body move is applied to the feet, not the body: if the body translates by d and yaws by psi,
a foot fixed on the ground appears at R_z(-psi) (p - d) in the new body frame. Levelling rotates
and lifts the body so that the plane fitted through the actual footholds becomes horizontal at
the stand height. Without an IMU (SCARAB has position feedback only), the foothold plane is the
best available estimate of the ground's attitude under the body.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues' formula."""
    theta = float(np.linalg.norm(v))
    if theta < 1e-12:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * kx @ kx


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    cos = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    theta = math.acos(cos)
    if theta < 1e-9:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w * (theta / (2.0 * math.sin(theta)))


@dataclass(frozen=True)
class FootTransform:
    """p_new = rotation @ p + translation, interpolated along s in [0, 1]."""

    rotvec: np.ndarray
    translation: np.ndarray

    @classmethod
    def identity(cls) -> "FootTransform":
        return cls(np.zeros(3), np.zeros(3))

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        return rotvec_to_matrix(self.rotvec * s), self.translation * s

    def apply(self, points: np.ndarray, s: float = 1.0) -> np.ndarray:
        r, t = self.at(s)
        return points @ r.T + t


def fit_plane(points: np.ndarray) -> tuple[float, float, float]:
    """Least-squares z = a x + b y + c through the points."""
    a = np.column_stack([points[:, 0], points[:, 1], np.ones(len(points))])
    (ca, cb, cc), *_ = np.linalg.lstsq(a, points[:, 2], rcond=None)
    return float(ca), float(cb), float(cc)


def levelling_rotation(plane: tuple[float, float, float], max_tilt: float) -> np.ndarray:
    """Rotation vector turning the plane's normal to +z, limited to `max_tilt` rad."""
    a, b, _ = plane
    n = np.array([-a, -b, 1.0])
    n /= np.linalg.norm(n)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.zeros(3)
    angle = min(math.atan2(s, n[2]), max_tilt)
    return axis / s * angle


def body_step(
    footholds: np.ndarray | None,
    *,
    stand_height: float,
    max_tilt: float,
    max_lift: float,
    displacement: np.ndarray,
    yaw: float,
) -> FootTransform:
    """The stance-feet transform of one body phase: levelling (if footholds) then motion.

    footholds: (n, 3) actual foot positions in the body frame, or None for no levelling.
    displacement: body translation (x, y) in the levelled frame; yaw: body rotation, rad.
    """
    r_lev = np.eye(3)
    origin = np.zeros(3)
    if footholds is not None and len(footholds) >= 3:
        plane = fit_plane(footholds)
        r_lev = rotvec_to_matrix(levelling_rotation(plane, max_tilt))
        # New body origin: stand_height above the plane, along its normal, from the plane
        # point under the current origin; the height change per phase is limited.
        normal = np.array([-plane[0], -plane[1], 1.0])
        normal /= np.linalg.norm(normal)
        origin = normal * stand_height
        origin[2] = float(np.clip(plane[2] + stand_height * normal[2], -max_lift, max_lift))
    r_move = rot_z(-yaw)
    d = np.array([displacement[0], displacement[1], 0.0])
    rotation = r_move @ r_lev
    translation = -r_move @ (r_lev @ origin + d)
    return FootTransform(matrix_to_rotvec(rotation), translation)
