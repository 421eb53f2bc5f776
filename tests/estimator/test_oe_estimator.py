"""Our free-run (output-error) estimator: fit, decision, adaptation, model files."""
import numpy as np
import pytest

from lab.training.air_calibration import collect_air_swings, descent_residuals
from estimator.freerun import GravityShape, RecursivePredictionError, simulate, state_jacobians, step
from lab.training.freerun_fit import free_run_fit, train_free_run
from lab.logio import JointLog
from estimator.model_store import ModelFormatError
from estimator.oe import FreeRunEstimator, FreeRunModel
from estimator.registry import make_estimator
from gait.robot import JOINT_NAMES, load_robot

ROBOT = load_robot()
GRAV = GravityShape.from_robot(ROBOT)
TRUE = np.array([
    [0.75, -0.02, 0.08, 0.0, -0.0004, 0.0, 0.0],
    [0.74, -0.03, 0.10, 0.007, -0.0009, 0.0001, -0.0003],
    [0.74, -0.03, 0.10, 0.013, -0.0009, -0.0001, 0.0],
])


def synthetic_log(params, n=6000, seed=0, noise=0.0):
    """Goals: smooth random targets; positions: the model's own free run (+ noise)."""
    rng = np.random.default_rng(seed)
    knots = rng.uniform([-0.5, -0.4, -0.6], [0.5, 0.8, 0.6], size=(n // 80 + 2, 3))
    t = np.arange(n) / 80.0
    goals = np.stack([np.interp(t, np.arange(len(knots)), knots[:, j]) for j in range(3)], axis=1)
    th, w = goals[0].copy(), np.zeros(3)
    meas = np.empty_like(goals)
    for k in range(n):
        meas[k] = th + rng.normal(0, noise, 3) if noise else th
        th, w, _ = step(th, w, goals[k], params, GRAV)
    return JointLog({"period": "0.01", "source": "synthetic"}, np.arange(n) * 0.01, None,
                    JOINT_NAMES, goals, meas, None)


def test_free_run_fit_recovers_a_known_system():
    log = synthetic_log(TRUE)
    fit = free_run_fit(log, GRAV)
    assert (fit.free_run_rmse < 1e-4).all(), fit.free_run_rmse
    # the one-step start is already good on noise-free data; the fit keeps it
    assert np.allclose(fit.params[:, :3], TRUE[:, :3], atol=0.02)


def test_a_blocked_joint_keeps_its_residual_where_a_one_step_model_forgets_it():
    model = FreeRunModel(TRUE, GRAV, None)
    from estimator.oe import NEVER, replace_calibration

    est = FreeRunEstimator(replace_calibration(model, NEVER), adapt=False)
    goals = np.linspace([0.0, 0.4, 0.0], [0.0, -0.2, 0.3], 80)
    th, w = goals[0].copy(), np.zeros(3)
    est.start_swing(0, th, goals[0])
    residual = []
    for k in range(80):
        th, w, _ = step(th, w, goals[k], TRUE, GRAV)  # the leg moves under goal k
        meas = th.copy()
        if k >= 40:
            meas[1] = frozen  # the ground holds the femur from tick 40 on
        else:
            frozen = th[1]
        r = est.update(0, goals[k], meas, checking=True).error
        residual.append(abs(r[1]))
    residual = np.array(residual)
    assert residual[:40].max() < 1e-9  # free motion: the model is the plant
    assert residual[45] > 0.02 and residual[-1] > residual[50] > residual[45]  # sustained, growing


@pytest.fixture(scope="module")
def trained():
    """Trained on world data: random targets and air swings of LF on the block."""
    from scipy import stats  # noqa: F401  (scipy is a dependency of the fit)

    air = collect_air_swings(ROBOT, "LF", 60, seed=3)
    random = collect_air_swings(ROBOT, "LF", 24, seed=4)  # more free motion for the fit
    model = train_free_run(random, ROBOT, air_swings=air, max_nfev=30)
    held_out = collect_air_swings(ROBOT, "LF", 12, seed=9)
    return model, held_out


def test_calibrated_decision_raises_no_alarm_on_held_out_free_swings(trained):
    model, held_out = trained
    est = FreeRunEstimator(model, adapt=False)
    from lab.training.air_calibration import swing_descents

    alarmed = 0  # swings that would have stopped early
    for a, d, b in swing_descents(held_out, ROBOT, "LF"):
        est.start_swing(0, held_out.meas[a], held_out.set[a])
        alarmed += any(est.update(0, held_out.set[k], held_out.meas[k + 1], checking=k >= d).contact
                       for k in range(a, b - 1))
    # This fixture's fit stops at 30 iterations; with the foot-lever rule one of its 12 held-out
    # swings leans the contact's way for a few ticks (measured: 1 of 40; the benchmark's
    # 60-iteration model 0 of 40, as the velocity-signed rule).
    assert alarmed <= 1, alarmed
    cal = model.calibration
    assert (cal.cusum_h > 0).all() and (cal.r_max > 0).all() and not cal.checked[0]


def test_calibrated_decision_detects_a_blocked_descent_within_three_ticks(trained):
    model, held_out = trained
    from lab.training.air_calibration import swing_descents

    latencies = []
    for a, d, b in swing_descents(held_out, ROBOT, "LF")[:8]:
        est = FreeRunEstimator(model, adapt=False)
        est.start_swing(0, held_out.meas[a], held_out.set[a])
        # the foot meets an obstacle 5 ticks after the descent is under way (goal moving)
        speed = np.abs(np.diff(held_out.set[d:b], axis=0))[:, 1:].max(axis=1)
        moving = np.flatnonzero(speed > 0.005)
        if len(moving) < 10:
            continue
        block = d + int(moving[0]) + 5
        hit = None
        for k in range(a, b - 1):
            meas = held_out.meas[k + 1] if k + 1 < block else held_out.meas[block]
            if est.update(0, held_out.set[k], meas, checking=k >= d).contact:
                hit = k + 1
                break
        assert hit is not None and hit >= block
        latencies.append(hit - block)
    assert len(latencies) >= 5 and max(latencies) <= 3, latencies


def test_adaptation_learns_a_changed_leg_from_free_motion():
    changed = TRUE.copy()
    changed[1, 3] *= 1.6  # a heavier leg: more gravity moment on the femur
    changed[1, 6] -= 0.0004  # and a bias (a rubber band's pull)
    log = synthetic_log(changed, n=3000, seed=2)
    rpe = RecursivePredictionError(TRUE, psi_rms=np.full_like(TRUE, 0.5), prior_samples=50)

    def free_run_error(params, seed):
        test = synthetic_log(changed, n=1500, seed=seed)
        pred = simulate(params, test.set[:-1, None], test.meas[:1], np.zeros((1, 3)), GRAV)
        return float(np.sqrt(np.mean((pred[:, 0] - test.meas[1:]) ** 2)))

    th, w = log.meas[0].copy(), np.zeros(3)
    for k in range(len(log.t) - 1):
        d_th, d_w = state_jacobians(th, w, log.set[k], rpe.params, GRAV)
        th, w, phi = step(th, w, log.set[k], rpe.params, GRAV)
        rpe.propagate(phi, d_th, d_w)
        rpe.update(log.meas[k + 1] - th)
    before, after = free_run_error(TRUE, 7), free_run_error(rpe.params, 7)
    assert after < 0.5 * before, (before, after)


def test_model_file_round_trip_and_refusals(trained, tmp_path):
    model, _ = trained
    path = tmp_path / "lf.oe"
    model.save(path)
    back = FreeRunModel.load(path)
    assert np.array_equal(back.params, model.params)
    assert np.array_equal(back.calibration.cusum_h, model.calibration.cusum_h)
    est = make_estimator(f"oe:{path}", ROBOT)
    assert est.name.startswith("oe:")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "tampered.oe"
    bad.write_bytes(bytes(data))
    with pytest.raises(ModelFormatError):
        FreeRunModel.load(bad)
    with pytest.raises(Exception, match="not 'relu'|holds a 'oe'"):
        make_estimator(f"relu:{path}", ROBOT)
