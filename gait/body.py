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
    """Least-squares z = a x + b y + c through the points.

    The centred 2x2 normal equations in closed form, cheaper than lstsq's SVD in the control
    tick; degenerate (collinear) footholds fall back to lstsq's minimum-norm answer."""
    pts = np.asarray(points, dtype=float)
    m = pts.mean(axis=0)
    d = pts - m
    sxx, syy, sxy = float(d[:, 0] @ d[:, 0]), float(d[:, 1] @ d[:, 1]), float(d[:, 0] @ d[:, 1])
    sxz, syz = float(d[:, 0] @ d[:, 2]), float(d[:, 1] @ d[:, 2])
    det = sxx * syy - sxy * sxy
    if det <= 1e-12 * max(sxx * syy, 1e-30):
        a = np.column_stack([pts[:, 0], pts[:, 1], np.ones(len(pts))])
        (ca, cb, cc), *_ = np.linalg.lstsq(a, pts[:, 2], rcond=None)
        return float(ca), float(cb), float(cc)
    ca = (sxz * syy - syz * sxy) / det
    cb = (syz * sxx - sxz * sxy) / det
    return ca, cb, float(m[2] - ca * m[0] - cb * m[1])


def levelling_rotation(up: np.ndarray, max_tilt: float) -> np.ndarray:
    """Rotation vector turning the direction `up` (body frame) to +z, limited to `max_tilt`."""
    n = np.asarray(up, dtype=float) / np.linalg.norm(up)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.zeros(3)
    angle = min(math.atan2(s, n[2]), max_tilt)
    return axis / s * angle


def plane_normal(plane: tuple[float, float, float]) -> np.ndarray:
    a, b, _ = plane
    n = np.array([-a, -b, 1.0])
    return n / np.linalg.norm(n)


def body_step(
    footholds: np.ndarray | None,
    *,
    up: np.ndarray | None = None,
    stand_height: float,
    max_tilt: float,
    max_lift: float,
    displacement: np.ndarray,
    yaw: float,
) -> FootTransform:
    """The stance-feet transform of one body phase: levelling (if footholds) then motion.

    footholds: (n, 3) actual foot positions in the body frame, or None for no levelling.
    up: the world's vertical in the body frame (leg odometry); without it the body is levelled
        parallel to the plane through the footholds.
    displacement: body translation (x, y) in the levelled frame; yaw: body rotation, rad.
    """
    r_lev = np.eye(3)
    origin = np.zeros(3)
    if footholds is not None and len(footholds) >= 3:
        normal = plane_normal(fit_plane(footholds)) if up is None else up
        r_lev = rotvec_to_matrix(levelling_rotation(normal, max_tilt))
        # Height above the footholds' plane under the body centre, seen in the levelled frame;
        # the change per phase is limited.
        intercept = fit_plane(footholds @ r_lev.T)[2]
        origin[2] = float(np.clip(intercept + stand_height, -max_lift, max_lift))
    r_move = rot_z(-yaw)
    d = np.array([displacement[0], displacement[1], 0.0])
    rotation = r_move @ r_lev
    translation = -r_move @ (origin + d)
    return FootTransform(matrix_to_rotvec(rotation), translation)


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

    def feet(self) -> np.ndarray:
        return self.transform.apply(self.start, smoothstep(self.tick / self.ticks))

    @property
    def done(self) -> bool:
        return self.tick >= self.ticks
