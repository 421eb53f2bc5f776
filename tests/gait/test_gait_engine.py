"""The pure controller with ideal servos (measured = goal): lifecycle and gait invariants."""
import numpy as np
import pytest

from estimator.threshold import ThresholdEstimator
from gait.controller import CommandRejected, Controller, LegState, RobotState
from gait.patterns import GAITS, parse_patterns
from gait.robot import load_robot


ROBOT = load_robot()


@pytest.mark.parametrize("gait, support", [("tripod", 3), ("wave", 4), ("pentapod", 5)])
@pytest.mark.parametrize("shape", ["triangle", "rectangle", "half-ellipse"])
def test_each_gait_keeps_its_legs_in_stance_and_goals_continuous(gait, support, shape, standing_controller):
    c, q = standing_controller(gait=gait, swing=shape)
    c.walk(1.0, 0.0, 0.2)
    swinging_seen = set()
    for _ in range(2500):
        prev = q
        q = c.step(q).copy()
        down = sum(s in (LegState.STANCE, LegState.HOLD) for s in c.leg_states)
        assert down >= support
        assert np.isfinite(q).all()
        assert np.abs(q - prev).max() < 0.06  # no joint jumps more than ~12 servo ticks per tick
        swinging_seen |= {k for k, s in enumerate(c.leg_states) if s in (LegState.SWING_UP, LegState.SWING_DOWN)}
    assert swinging_seen == set(range(6))
    assert c.swing_count >= 6


def test_gait_patterns_are_data_and_validated():
    assert {g: GAITS[g].min_support for g in GAITS} == {"tripod": 3, "wave": 4, "pentapod": 5}
    with pytest.raises(ValueError, match="exactly once"):
        parse_patterns({"bad": {"frames": [["LF", "LF"], ["RF", "LM", "RR", "LR", "RM"]]}})
    with pytest.raises(ValueError, match="unknown legs"):
        parse_patterns({"bad": {"frames": [["XX"]]}})


def test_lifecycle_and_rejected_commands(standing_controller):
    c = Controller(ROBOT, ThresholdEstimator())
    with pytest.raises(CommandRejected, match="stand up first"):
        c.walk(0.01, 0, 0)
    c, q = standing_controller()
    v = c.walk(5.0, 0.0, 0.0)
    assert 0 < v.vx < 5.0  # clamped to the longest stride
    with pytest.raises(CommandRejected, match="stop walking"):
        c.sit()
    with pytest.raises(ValueError, match="unknown gait"):
        c.set_gait("gallop")
    c.stop()
    for _ in range(1000):
        q = c.step(q).copy()
        if c.state is RobotState.STANDING:
            break
    assert c.state is RobotState.STANDING
    c.sit()
    for _ in range(300):
        q = c.step(q).copy()
    assert c.state is RobotState.SITTING
    assert np.allclose(q, c.sit_joints(), atol=1e-9)


def test_missing_ground_ends_the_swing_at_the_final_position(standing_controller):
    # Ideal servos never show an error: every swing ends at its final position.
    c, q = standing_controller()
    c.walk(1.0, 0, 0)
    for _ in range(400):
        q = c.step(q).copy()
    assert c.swings and all(r.reason == "final" for r in c.swings)


def test_regular_mode_swings_open_loop(standing_controller):
    c, q = standing_controller(mode="regular")
    c.walk(1.0, 0, 0)
    for _ in range(400):
        q = c.step(q).copy()
    assert c.swings and all(r.reason == "open_loop" for r in c.swings)


def test_blocked_leg_is_detected_and_held(standing_controller):
    # Joint measurements frozen for LF's femur while it descends -> growing error -> contact.
    c, q = standing_controller()
    c.walk(1.0, 0, 0)
    frozen = None
    for _ in range(400):
        if c.leg_states[0] is LegState.SWING_DOWN and frozen is None:
            frozen = q[1]
        meas = q.copy()
        if frozen is not None:
            meas[1] = frozen + 0.1  # the ground holds the femur up
        q = c.step(meas).copy()
        if c.swings and c.swings[-1].leg == 0:
            break
    lf = [r for r in c.swings if r.leg == 0]
    assert lf and lf[0].reason == "contact"
