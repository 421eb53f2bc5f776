"""Leg odometry: the body pose from the feet that stand on the ground.

SCARAB has no IMU. Feet in stance do not move in the world, so the body pose is the rigid
transform that best maps their measured positions (forward kinematics of the measured joints,
body frame) onto their remembered world positions (Kabsch). A foot that lands is added at the
world position the current pose gives it. The world frame is the body frame at start-up, taken
as level. Drift comes only from slipping feet and the 10-bit joint readout; the estimate is what
body levelling uses as "up", so the trunk stays level rather than following each local slope.
"""
from __future__ import annotations

import numpy as np


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation r and translation t minimising sum |r @ src_i + t - dst_i|^2."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


class LegOdometry:
    def __init__(self):
        self.rotation = np.eye(3)  # body -> world
        self.position = np.zeros(3)
        self.feet_world = np.zeros((6, 3))
        self.anchored = np.zeros(6, dtype=bool)

    def reset(self, feet_body: np.ndarray) -> None:
        """Start-up: the body frame is the world frame; every foot is on the ground."""
        self.rotation = np.eye(3)
        self.position = np.zeros(3)
        self.feet_world = np.asarray(feet_body, dtype=float).copy()
        self.anchored[:] = True

    def lift(self, leg: int) -> None:
        self.anchored[leg] = False

    def land(self, leg: int, foot_body: np.ndarray) -> None:
        self.feet_world[leg] = self.rotation @ foot_body + self.position
        self.anchored[leg] = True

    def update(self, feet_body: np.ndarray) -> None:
        """Re-fit the pose to the anchored feet (needs three, not in a line)."""
        idx = np.flatnonzero(self.anchored)
        if len(idx) < 3:
            return
        r, t = kabsch(feet_body[idx], self.feet_world[idx])
        if np.isfinite(r).all() and np.isfinite(t).all():
            self.rotation, self.position = r, t

    def correct_up(self, ground_normal_body: np.ndarray, gain: float) -> None:
        """Pull the estimated vertical a fraction `gain` toward the normal of the ground under the
        feet (body frame): over many steps the ground is level on average, which bounds the drift
        of pure odometry while a single bump hardly moves the estimate (a complementary filter)."""
        u = self.up_in_body
        n = np.asarray(ground_normal_body, dtype=float)
        n = n / np.linalg.norm(n)
        target = u + gain * (n - u)
        target /= np.linalg.norm(target)
        c = _rotation_between(target, u)  # body-frame correction: maps target -> u
        new_rotation = self.rotation @ c
        # Re-express the remembered footholds so they stay consistent with the corrected pose.
        delta = new_rotation @ self.rotation.T
        self.feet_world = (self.feet_world - self.position) @ delta.T + self.position
        self.rotation = new_rotation

    @property
    def up_in_body(self) -> np.ndarray:
        """The world's +z axis expressed in the body frame."""
        return self.rotation.T @ np.array([0.0, 0.0, 1.0])

    def tilt(self) -> float:
        return float(np.arccos(np.clip(self.rotation[2, 2], -1.0, 1.0)))

    def yaw(self) -> float:
        return float(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))
