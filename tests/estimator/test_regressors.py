"""The seed's one-step regressors on a known linear plant; their estimator, registry, metrics."""
import numpy as np
import pytest

from lab.logio import JointLog
from lab.metrics import crmse, one_step_vs_free_run, prediction_score, rmse
from estimator.registry import EstimatorSpecError, PerLegEstimator, make_estimator, parse_spec
from estimator.regressors import MIN_MARGIN, OneStepRegressor, RegressorEstimator, window_features
from lab.training.regressor_fit import train_regressor, training_pairs
from estimator.threshold import ThresholdEstimator
from gait.robot import JOINT_NAMES, LEG_NAMES, load_robot

ROBOT = load_robot()
# A stable, coupled second-order plant: q+ = q + K1 (u - q) + K2 (q - q-)
K1 = np.array([[0.30, 0.02, 0.00], [0.00, 0.25, 0.03], [0.01, 0.00, 0.35]])
K2 = np.diag([0.30, 0.20, 0.25])
LOW, HIGH = np.array([-0.6, -0.8, -0.4]), np.array([0.6, 0.6, 1.0])


def plant(u):
    q = np.empty_like(u)
    q[0] = q[1] = u[0]
    for k in range(1, len(u) - 1):
        q[k + 1] = q[k] + K1 @ (u[k] - q[k]) + K2 @ (q[k] - q[k - 1])
    return q


def random_goals(rng, n_targets, speed=0.02):
    """Straight runs between random targets, resting at some of them (as a swing starts)."""
    pts = rng.uniform(LOW, HIGH, (n_targets, 3))
    runs = []
    for a, b in zip(pts[:-1], pts[1:]):
        runs.append(np.tile(a, (int(rng.integers(0, 3)) * 8, 1)))
        runs.append(np.linspace(a, b, int(np.ceil(np.abs(b - a).max() / speed)) + 1, endpoint=False))
    return np.concatenate(runs)


def make_log(u, q, leg=None):
    t = np.arange(len(u)) * 0.01
    legs = None if leg is None else np.full(len(u), leg, dtype="<U2")
    return JointLog({"period": "0.01", "source": "known linear plant"}, t, legs, JOINT_NAMES, u, q)


U_TRAIN = random_goals(np.random.default_rng(0), 120)
LOG = make_log(U_TRAIN, plant(U_TRAIN), leg="LF")
TRAINING = {"linear": {}, "poly": {}, "relu": {"max_iter": 400}}


class _TrainedOnFirstUse(dict):
    """The models the tests share, trained when a test first asks (not when pytest collects the
    file: every xdist worker collects every file, and the MLP alone takes seconds)."""

    def __missing__(self, kind):
        self[kind] = train_regressor(LOG, kind, history=2, **TRAINING[kind])
        return self[kind]


MODELS = _TrainedOnFirstUse()


def test_features_respect_segments():
    n = 3
    t = np.arange(40) * 0.01
    t[25:] += 1.0  # a pause: two segments of 25 and 15 ticks
    u = np.repeat(t[:, None], 3, axis=1)  # goals carry their own time stamps
    log = JointLog({"period": "0.01", "source": "x"}, t, None, JOINT_NAMES, u, u + 100.0)
    x, y = training_pairs(log, n)
    assert len(x) == (25 - n) + (15 - n)
    times = x[:, : 3 * n : 3]  # the coxa goal of each pair in the window = its time
    assert np.allclose(np.diff(times, axis=1), 0.01)  # every window is n consecutive ticks
    assert np.allclose(y[:, 0] - 100.0 - times[:, -1], 0.01)  # the target is the next tick
    assert window_features(u[:2], u[:2], n).shape == (0, 6 * n)


def test_ols_recovers_the_plant_coefficients():
    m = MODELS["linear"]
    # features [u(t-1), u(t), q(t-1), q(t)]
    expected = np.hstack([np.zeros((3, 3)), K1, -K2, np.eye(3) - K1 + K2])
    assert np.allclose(m.predictor.w, expected, atol=1e-9)
    assert np.allclose(m.predictor.b, 0.0, atol=1e-9)
    assert m.leg == "LF" and m.data_sha256 == LOG.sha256()


@pytest.mark.parametrize("kind, tolerance", [("linear", 1e-9), ("poly", 1e-6), ("relu", 6e-3)])
def test_each_regressor_predicts_held_out_motion(kind, tolerance):
    u = random_goals(np.random.default_rng(7), 15)
    test = make_log(u, plant(u))
    score = prediction_score(MODELS[kind], test, "one_step")
    assert max(score.rmse) < tolerance, score
    step = np.abs(np.diff(test.meas, axis=0)).mean()
    assert score.crmse < step  # far better than "it stays where it was"


@pytest.mark.parametrize("kind", ["linear", "poly", "relu"])
def test_save_load_round_trips_predictions_exactly(tmp_path, kind):
    m = MODELS[kind]
    m.save(tmp_path / f"{kind}.model")
    back = OneStepRegressor.load(tmp_path / f"{kind}.model", kind)
    x, _ = training_pairs(LOG, 2)
    assert np.array_equal(back.predict(x), m.predict(x))
    assert np.array_equal(back.margins, m.margins)
    assert (back.kind, back.history, back.joints, back.leg) == (m.kind, m.history, m.joints, m.leg)
    assert back.training == m.training
    # the one-step path of the controller agrees with the batch path
    for i in (0, 100, 1000):
        w = x[i]
        assert np.allclose(back.predict_next(w[:6].reshape(2, 3), w[6:].reshape(2, 3)), m.predict(x[i : i + 1])[0],
                           rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["linear", "poly"])
def test_the_estimator_predicts_what_the_batch_path_predicts(kind):
    """After n ticks of a swing the estimator's window is all real data: same numbers."""
    m = train_regressor(LOG, kind, history=5)
    u = random_goals(np.random.default_rng(5), 6)
    q = plant(u)
    batch = m.predict_segment(u, q, "one_step")
    est = RegressorEstimator(m)
    start = 3
    est.start_swing(0, q[start], u[start])
    for k in range(start + 1, len(u)):
        e = est.update(0, u[k - 1], q[k], False)
        if k >= start + 5:
            assert np.allclose(e.expected, batch[k], rtol=0, atol=1e-12)
            assert np.array_equal(e.error, e.expected - q[k]) and not e.contact


def _run(estimator, u, q, start=0):
    """Swing through goals u with measurements q; first contact tick or None, and all errors."""
    estimator.start_swing(0, q[start], u[start])
    hits, errors = [], []
    for k in range(start + 1, len(u)):
        e = estimator.update(0, u[k - 1], q[k], True)
        errors.append(e.error)
        if e.contact:
            hits.append(k)
    return hits, np.array(errors)


def _ramp(direction=(0.5, -0.6, 0.6)):
    """10 ticks at rest, then 40 ticks of steady motion (0.6-1.2 rad/s) inside the training range."""
    rest = np.tile([0.0, -0.2, 0.4], (10, 1))
    ramp = rest[-1] + np.outer(np.arange(1, 41) * 0.02, direction)
    return np.vstack([rest, ramp])


@pytest.mark.parametrize("kind", ["linear", "poly", "relu"])
@pytest.mark.parametrize("joint", [0, 1, 2])
def test_a_blocked_joint_is_flagged_within_a_few_ticks(kind, joint):
    est = RegressorEstimator(MODELS[kind])
    u = _ramp()
    q = plant(u)
    free_hits, _ = _run(est, u, q, start=5)
    assert free_hits == []
    block = 30
    q[block:, joint] = q[block, joint]  # the joint stops; its goal keeps moving
    hits, _ = _run(est, u, q, start=5)
    assert hits and block < hits[0] <= block + 3, hits


@pytest.mark.parametrize("kind", ["linear", "poly", "relu"])
def test_no_contact_on_free_motion_of_the_plant(kind):
    est = RegressorEstimator(MODELS[kind])
    u = random_goals(np.random.default_rng(11), 12)
    hits, errors = _run(est, u, plant(u))
    assert hits == [], (hits, np.abs(errors).max(axis=0), est.margins)


def test_margins_come_from_training_residuals_with_a_floor():
    assert np.all(MODELS["linear"].margins == MIN_MARGIN)  # exact fit: the quantisation floor
    relu = MODELS["relu"]
    r = np.abs(relu.predict(training_pairs(LOG, 2)[0]) - training_pairs(LOG, 2)[1])
    assert np.allclose(relu.margins, np.maximum(1.5 * np.quantile(r, 0.999, axis=0), MIN_MARGIN))
    est = RegressorEstimator(relu, margins=[1.0, 1.0, 1.0], checked=[False, True, True])
    assert est.margins.tolist() == [1.0, 1.0, 1.0] and est.checked.tolist() == [False, True, True]


def test_metrics_one_step_and_free_run():
    assert rmse(np.array([1.0, 2.0]), np.array([1.0, 4.0])) == pytest.approx(np.sqrt(2.0))
    x, y = np.array([[0.0, 1.0], [0.0, 3.0]]), np.array([[1.0, 1.0], [1.0, 1.0]])
    assert np.allclose(rmse(x, y), [1.0, np.sqrt(2.0)])
    assert crmse(x, y) == pytest.approx(1.0 + np.sqrt(2.0))
    u = random_goals(np.random.default_rng(3), 10)
    test = make_log(u, plant(u))
    exact = one_step_vs_free_run(MODELS["linear"], test)
    assert exact["free_run"].crmse < 1e-8 and exact["one_step"].samples == len(u) - 2
    # a first-order fit of this second-order plant: passable one step, worse when run free
    short = train_regressor(LOG, "linear", history=1)
    s = one_step_vs_free_run(short, test, horizon=50)
    assert s["one_step"].crmse < s["free_run"].crmse


def test_training_refuses_bad_input():
    with pytest.raises(ValueError, match="unknown regressor kind"):
        train_regressor(LOG, "cubic")
    both = JointLog(LOG.meta, np.repeat(LOG.t[:50], 2), np.array(["LF", "RF"] * 50), JOINT_NAMES,
                    np.repeat(LOG.set[:50], 2, axis=0), np.repeat(LOG.meas[:50], 2, axis=0))
    with pytest.raises(ValueError, match="say which one"):
        train_regressor(both, "linear")
    assert train_regressor(both, "linear", leg="RF").leg == "RF"
    with pytest.raises(ValueError, match="training windows"):
        train_regressor(LOG.take(slice(0, 10)), "linear")


# --- the registry --------------------------------------------------------------------------------


def test_registry_names(tmp_path):
    assert isinstance(make_estimator("threshold", ROBOT), ThresholdEstimator)
    dyn = make_estimator("dynamic", ROBOT)
    assert isinstance(dyn, PerLegEstimator) and dyn.name == "dynamic"
    rec = make_estimator("recommended", ROBOT)  # our free-run estimator, adapting (registry.ALIASES)
    assert rec.name == "oe" and all(e.adapt for e in rec.estimators)
    MODELS["linear"].save(tmp_path / "lf.model")
    ols = make_estimator(f"ols:{tmp_path / 'lf.model'}", ROBOT)
    assert isinstance(ols, PerLegEstimator) and ols.name.startswith("linear:")
    assert all(e.model.kind == "linear" for e in ols.estimators)
    assert parse_spec("poly:a.model").kind == "poly"


@pytest.mark.parametrize("spec, message", [
    ("cubic", "unknown estimator kind 'cubic'"),
    ("linear", "needs a model file"),
    ("threshold:x.model", "takes no model file"),
    ("linear:", "empty model file name"),
    ("linear:a,b", "one model file for all legs or 6"),
])
def test_registry_rejects_bad_names(spec, message):
    with pytest.raises(EstimatorSpecError, match=message):
        make_estimator(spec, ROBOT)


def test_registry_rejects_bad_files(tmp_path):
    with pytest.raises(EstimatorSpecError, match="model file not found"):
        make_estimator(f"linear:{tmp_path / 'none.model'}", ROBOT)
    MODELS["linear"].save(tmp_path / "lin.model")
    with pytest.raises(EstimatorSpecError, match="holds a 'linear' model, not 'poly'"):
        make_estimator(f"poly:{tmp_path / 'lin.model'}", ROBOT)
    with pytest.raises(EstimatorSpecError, match="holds a 'linear' model, not 'oe'"):
        make_estimator(f"recommended:{tmp_path / 'lin.model'}", ROBOT)
    (tmp_path / "junk.model").write_bytes(b"junk")
    with pytest.raises(EstimatorSpecError, match="junk.model: not a scarab-model"):
        make_estimator(f"linear:{tmp_path / 'junk.model'}", ROBOT)
    bench = make_log(U_TRAIN, plant(U_TRAIN))
    bench = JointLog(bench.meta, bench.t, None, ("a", "b", "c"), bench.set, bench.meas)
    train_regressor(bench, "linear", history=2).save(tmp_path / "bench.model")
    with pytest.raises(EstimatorSpecError, match="needs joints"):
        make_estimator(f"linear:{tmp_path / 'bench.model'}", ROBOT)


def test_per_leg_models_route_by_their_leg(tmp_path):
    paths = []
    for leg in reversed(LEG_NAMES):  # order of the files does not matter, their legs do
        m = train_regressor(make_log(U_TRAIN, plant(U_TRAIN), leg=leg), "linear", history=2)
        paths.append(tmp_path / f"{leg}.model")
        m.save(paths[-1])
    est = make_estimator("linear:" + ",".join(map(str, paths)), ROBOT)
    assert [e.model.leg for e in est.estimators] == list(LEG_NAMES)
    u = _ramp()
    q = plant(u)
    est.start_swing(4, q[0], u[0])
    assert not est.update(4, u[0], q[1], True).contact
    dup = ",".join(map(str, [paths[0]] * 6))
    with pytest.raises(EstimatorSpecError, match="a second model for leg"):
        make_estimator("linear:" + dup, ROBOT)
    train_regressor(make_log(U_TRAIN, plant(U_TRAIN)), "linear", history=2).save(tmp_path / "noleg.model")
    with pytest.raises(EstimatorSpecError, match="names no leg"):
        make_estimator("linear:" + ",".join(map(str, paths[:5] + [tmp_path / "noleg.model"])), ROBOT)
