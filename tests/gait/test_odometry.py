"""Leg odometry in plain floats (gait.odometry) against numpy's Kabsch and the pose it must find."""
import math

import numpy as np

from gait.odometry import LegOdometry, kabsch

RNG = np.random.default_rng(3)


def np_kabsch(src, dst):
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


def random_rotation(scale=1.0):
    v = RNG.normal(size=3) * scale
    theta = np.linalg.norm(v)
    k = v / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def stance_feet(n):
    angles = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    return np.column_stack([0.2 * np.cos(angles), 0.15 * np.sin(angles), -0.09 + RNG.normal(0, 0.005, n)])


def test_kabsch_is_numpy_s_svd_solution_for_stance_feet():
    """Feet on the ground are nearly coplanar (a small third singular value), the case where the
    reflection fix of Kabsch matters; three to six feet, as the gait leaves on the ground."""
    for n in (3, 4, 5, 6):
        for _ in range(200):
            src = stance_feet(n)
            dst = src @ random_rotation(0.3).T + RNG.normal(0, 0.05, 3) + RNG.normal(0, 1e-3, (n, 3))
            r, t = kabsch(src.tolist(), dst.tolist())
            r_np, t_np = np_kabsch(src, dst)
            np.testing.assert_allclose(r, r_np, atol=1e-12)
            np.testing.assert_allclose(t, t_np, atol=1e-12)


def test_the_pose_follows_the_body_over_its_standing_feet():
    odo = LegOdometry()
    feet = stance_feet(6)
    odo.reset(feet)
    r = random_rotation(0.1)
    p = np.array([0.03, -0.01, 0.005])
    # the body moved by (r, p): the ground feet, seen from it, are r^T (f - p)
    odo.update((feet - p) @ r)
    np.testing.assert_allclose(odo.rotation, r, atol=1e-12)
    np.testing.assert_allclose(odo.position, p, atol=1e-12)
    assert math.isclose(odo.tilt(), math.acos(r[2, 2]), abs_tol=1e-12)
    assert math.isclose(odo.yaw(), math.atan2(r[1, 0], r[0, 0]), abs_tol=1e-12)


def test_a_foot_lands_where_the_pose_puts_it_and_two_feet_fit_nothing():
    odo = LegOdometry()
    odo.reset(stance_feet(6))
    before = (odo.rotation, odo.position)
    for leg in (0, 1, 2, 3):
        odo.lift(leg)
    odo.update(stance_feet(6) + 1.0)  # two anchored feet: no fit
    assert (odo.rotation, odo.position) == before
    odo.land(0, np.array([0.1, 0.2, -0.09]))
    np.testing.assert_allclose(odo.feet_world[0], [0.1, 0.2, -0.09], atol=0)


def test_the_up_correction_moves_the_vertical_a_fraction_toward_the_ground_normal():
    odo = LegOdometry()
    feet = stance_feet(6)
    odo.reset(feet)
    normal = np.array([0.2, 0.0, 1.0]) / math.hypot(0.2, 1.0)
    odo.correct_up(tuple(normal), 0.1)
    up = np.array(odo.up_in_body)
    target = np.array([0.0, 0.0, 1.0]) + 0.1 * (normal - [0.0, 0.0, 1.0])
    np.testing.assert_allclose(up, target / np.linalg.norm(target), atol=1e-12)
    r = np.array(odo.rotation)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    # the remembered footholds turned with the pose: the pose still maps the feet onto them
    np.testing.assert_allclose(feet @ r.T + odo.position, odo.feet_world, atol=1e-12)


def test_kabsch_holds_for_turns_up_to_a_half_turn():
    """The quaternion is read from the adjugate column of its largest component: near a half
    turn its first component vanishes."""
    src = stance_feet(6)
    for angle in (math.pi / 2, 0.9 * math.pi, math.pi - 1e-6, math.pi):
        for axis in ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.3, -0.2, 0.9)):
            k = np.array(axis) / np.linalg.norm(axis)
            kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
            rot = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx
            dst = src @ rot.T + 0.1
            r, t = kabsch(src.tolist(), dst.tolist())
            np.testing.assert_allclose(r, rot, atol=1e-9)
            np.testing.assert_allclose(np.array(src) @ np.array(r).T + t, dst, atol=1e-9)


def test_feet_in_a_line_fall_back_to_the_svd_solution():
    src = np.array([[0.0, 0.0, -0.09], [0.1, 0.0, -0.09], [0.2, 0.0, -0.09]])
    dst = src + np.array([0.01, 0.02, 0.0])
    r, t = kabsch(src.tolist(), dst.tolist())
    r_np, t_np = np_kabsch(src, dst)
    np.testing.assert_allclose(r, r_np, atol=1e-12)
    np.testing.assert_allclose(t, t_np, atol=1e-12)
