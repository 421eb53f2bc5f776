"""Body levelling and motion in plain floats (gait.body) against the numpy formulas they replace."""
import math

import numpy as np
import pytest

from gait.body import (
    BodyPhase, FootTransform, body_step, fit_plane, levelling_rotation, matrix_to_rotvec, plane_normal,
    rotvec_to_matrix,
)

RNG = np.random.default_rng(7)


# --- the numpy formulas (the controller's before docs/design/controller-cost.md) -------------------
def np_rotvec_to_matrix(v):
    theta = float(np.linalg.norm(v))
    if theta < 1e-12:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * kx @ kx


def np_matrix_to_rotvec(r):
    theta = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
    if theta < 1e-9:
        return np.zeros(3)
    return np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) * (theta / (2.0 * math.sin(theta)))


def np_fit_plane(pts):
    a = np.column_stack([pts[:, 0], pts[:, 1], np.ones(len(pts))])
    return np.linalg.lstsq(a, pts[:, 2], rcond=None)[0]


def np_levelling_rotation(up, max_tilt):
    n = up / np.linalg.norm(up)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.zeros(3)
    return axis / s * min(math.atan2(s, n[2]), max_tilt)


def np_body_step(footholds, stand_height, max_tilt, max_lift, displacement, yaw):
    a, b, _ = np_fit_plane(footholds)
    normal = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
    r_lev = np_rotvec_to_matrix(np_levelling_rotation(normal, max_tilt))
    intercept = np_fit_plane(footholds @ r_lev.T)[2]
    origin = np.array([0.0, 0.0, float(np.clip(intercept + stand_height, -max_lift, max_lift))])
    c, s = math.cos(-yaw), math.sin(-yaw)
    r_move = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    d = np.array([displacement[0], displacement[1], 0.0])
    return r_move @ r_lev, -r_move @ (origin + d)


def footholds(n=6):
    """Feet around a hexapod's stance on a tilted, bumpy ground."""
    angles = np.linspace(0.0, 2 * math.pi, n, endpoint=False) + RNG.uniform(-0.2, 0.2, n)
    xy = 0.2 * np.column_stack([np.cos(angles), np.sin(angles)])
    tilt = RNG.uniform(-0.25, 0.25, 2)
    z = -0.09 + xy @ tilt + RNG.normal(0.0, 0.004, n)
    return np.column_stack([xy, z])


def test_rotations_and_rotation_vectors_match_the_numpy_formulas():
    for _ in range(500):
        v = RNG.normal(size=3) * RNG.uniform(0.0, 3.0)
        r = rotvec_to_matrix(tuple(v))
        np.testing.assert_allclose(r, np_rotvec_to_matrix(v), atol=1e-12)
        np.testing.assert_allclose(matrix_to_rotvec(r), np_matrix_to_rotvec(np.array(r)), atol=1e-9)
    assert rotvec_to_matrix((0.0, 0.0, 0.0)) == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def test_the_foothold_plane_is_the_least_squares_plane():
    for n in (3, 4, 5, 6):
        for _ in range(100):
            pts = footholds(n)
            np.testing.assert_allclose(fit_plane(pts), np_fit_plane(pts), atol=1e-12)
            np.testing.assert_allclose(fit_plane(pts.tolist()), fit_plane(pts), rtol=0, atol=0)
    collinear = np.array([[0.0, 0.0, 0.1], [1.0, 1.0, 0.2], [2.0, 2.0, 0.3]])
    np.testing.assert_allclose(fit_plane(collinear), np_fit_plane(collinear), atol=1e-12)


def test_levelling_turns_up_to_z_within_the_tilt_limit():
    for _ in range(300):
        up = RNG.normal(size=3) + np.array([0.0, 0.0, 3.0])
        limit = RNG.uniform(0.05, 0.5)
        np.testing.assert_allclose(levelling_rotation(tuple(up), limit), np_levelling_rotation(up, limit), atol=1e-12)
    assert levelling_rotation((0.0, 0.0, 2.0), 0.3) == (0.0, 0.0, 0.0)
    n = plane_normal((0.1, -0.2, 0.5))
    assert math.isclose(math.sqrt(sum(c * c for c in n)), 1.0)


def test_a_body_step_is_the_numpy_levelling_and_move():
    for _ in range(300):
        feet = footholds()
        kw = dict(stand_height=0.09, max_tilt=0.3, max_lift=0.04)
        d, yaw = RNG.normal(0.0, 0.02, 2), RNG.normal(0.0, 0.05)
        t = body_step(feet, displacement=d, yaw=yaw, **kw)
        rotation, translation = np_body_step(feet, displacement=d, yaw=yaw, **kw)
        np.testing.assert_allclose(rotvec_to_matrix(t.rotvec), rotation, atol=1e-12)
        np.testing.assert_allclose(t.translation, translation, atol=1e-12)
        np.testing.assert_allclose(t.apply(feet), feet @ rotation.T + translation, atol=1e-12)


def test_without_footholds_the_body_only_moves():
    t = body_step(None, stand_height=0.09, max_tilt=0.3, max_lift=0.04, displacement=(0.01, 0.0), yaw=0.0)
    np.testing.assert_allclose(t.apply(np.array([[0.1, 0.2, -0.09]])), [[0.09, 0.2, -0.09]], atol=1e-15)
    assert FootTransform.identity().apply_rows([(1.0, 2.0, 3.0)], 0.5) == [(1.0, 2.0, 3.0)]


def test_a_body_phase_ends_where_its_final_feet_are_to_the_bit():
    """The swings planned ahead start from `final_foot`, the next frame's from the last tick's
    feet: the two must be the same floats, or the plan ahead is thrown away."""
    feet = footholds()
    t = body_step(feet, stand_height=0.09, max_tilt=0.3, max_lift=0.04, displacement=(0.012, 0.003), yaw=0.02)
    phase = BodyPhase(t, feet, 30)
    while not phase.done:
        phase.tick += 1
    last = phase.feet()
    for leg in range(6):
        assert phase.final_foot(leg).tolist() == last[leg].tolist()
    phase.tick = 15
    np.testing.assert_allclose(phase.feet(), t.apply(feet, 0.5), atol=0)


@pytest.mark.parametrize("s", [0.0, 0.3, 1.0])
def test_a_transform_at_s_is_the_fraction_s_of_its_rotation_and_translation(s):
    v, tr = RNG.normal(size=3) * 0.1, RNG.normal(size=3) * 0.01
    t = FootTransform(tuple(v), tuple(tr))
    pts = footholds()
    np.testing.assert_allclose(t.apply(pts, s), pts @ np_rotvec_to_matrix(v * s).T + tr * s, atol=1e-12)
