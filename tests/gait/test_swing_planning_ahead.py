"""Swings are planned during the body phase, a piece at a time, so no tick plans a whole swing;
the paths walked are exactly the ones planning at the frame start would give."""
import numpy as np
import pytest

import gait.strides as strides_module
from gait.controller import FramePhase
from gait.robot import load_robot


ROBOT = load_robot()


def _count_planning(monkeypatch):
    """-> (whole plans, pieces of plans): the calls of plan_swing and the resumptions of the
    plan_swing_steps generators."""
    whole, pieces = [], []
    real_plan, real_steps = strides_module.plan_swing, strides_module.plan_swing_steps

    def counting(*a, **k):
        whole.append(1)
        return real_plan(*a, **k)

    def counting_steps(*a, **k):
        inner = real_steps(*a, **k)
        while True:
            pieces.append(1)
            try:
                next(inner)
            except StopIteration as done:
                return done.value
            yield

    monkeypatch.setattr(strides_module, "plan_swing", counting)
    monkeypatch.setattr(strides_module, "plan_swing_steps", counting_steps)
    return whole, pieces


@pytest.mark.parametrize("gait", ["tripod", "wave", "pentapod"])
def test_no_tick_plans_more_than_a_piece_of_a_swing_once_walking(monkeypatch, gait, standing_controller):
    c, q = standing_controller(gait=gait)
    c.walk(1.0, 0.0, 0.1)
    for _ in range(200):  # the first frame plans at its start: nothing was ahead of it
        q = c.step(q).copy()
    whole, pieces = _count_planning(monkeypatch)
    frames = c.frame
    for _ in range(1500):
        before = len(pieces)
        q = c.step(q).copy()
        assert len(pieces) - before <= 1
    assert not whole  # every frame found its swings planned ahead
    assert len(pieces) > 0 and c.frame - frames >= 5


def test_planned_ahead_swings_equal_swings_planned_at_the_frame_start(standing_controller):
    c, q = standing_controller(gait="tripod")
    c.walk(1.0, 0.0, 0.1)
    checked = 0
    for _ in range(1500):
        was_body = c.phase is FramePhase.BODY
        q = c.step(q).copy()
        if was_body and c.phase is FramePhase.SWING:  # this tick began a frame
            for leg, sw in _swings(c):
                fresh = c._plan(c.feet[leg], _target(c, leg), True)
                np.testing.assert_array_equal(sw.path.points, fresh.points)
                np.testing.assert_array_equal(sw.path.descending, fresh.descending)
                checked += 1
    assert checked >= 9


def _swings(c):
    return [(st.index, st.swing) for st in c._swinging]


def _target(c, leg):
    t = c.stand_feet()[leg].copy()
    t[:2] += c.cycle_strides(c.velocity)[leg] / 2.0
    return t


def test_a_new_velocity_during_the_body_phase_is_planned_for_not_the_stale_plan(standing_controller):
    c, q = standing_controller(gait="tripod")
    c.walk(1.0, 0.0, 0.0)
    while not (c.phase is FramePhase.BODY and c._body is not None and c._body.tick > 10):
        q = c.step(q).copy()
    c.walk(-1.0, 0.0, 0.0)  # after the next frame's swings were planned ahead
    while c.phase is FramePhase.BODY:
        q = c.step(q).copy()
    for leg, sw in _swings(c):
        fresh = c._plan(c.feet[leg], _target(c, leg), True)
        np.testing.assert_array_equal(sw.path.points, fresh.points)
        foothold = sw.path.points[sw.path.touchdown_index]
        assert foothold[0] < c.stand_feet()[leg][0]  # backwards: the foot lands behind neutral
