"""What the oe estimator's control-thread path hands to the adaptation worker: the fused velocity
step, the swing record and its compact pickles, and when each swing is handed over."""
import pickle

import numpy as np
import pytest

from estimator.adaptation_worker import AdaptationSetup
from estimator.freerun import GravityShape, LegModel
from estimator.oe import FreeRunEstimator, FreeRunModel, _Prepickled
from estimator.registry import DEFAULT_OE_MODEL
from gait.robot import load_robot

GRAV = GravityShape.from_robot(load_robot())


@pytest.fixture(scope="module")
def model() -> FreeRunModel:
    return FreeRunModel.load(DEFAULT_OE_MODEL)


class RecordingWorker:
    """An adaptation worker that keeps what it is handed and never answers."""

    def __init__(self):
        self.submitted = []  # (key, setup, segment payload)

    def submit(self, key, setup, seg):
        self.submitted.append((key, setup, seg))

    def latest(self, key):
        return None


def swing(est, leg=0, stuck_from=None, ticks=100, descent=80):
    """One swing on a moving goal; from `stuck_from` on the measured joints stop (a touchdown).
    -> the tick of the first detection, or None."""
    q = np.array([0.0, 0.3, -0.3])
    goals = [q + np.array([0.1 * np.sin(0.05 * i), 0.2 * np.sin(0.03 * i), -0.3 * np.sin(0.02 * i)])
             for i in range(ticks)]
    est.start_swing(leg, q, goals[0])
    meas, held = q, None
    for k in range(ticks):
        e = est.update(leg, goals[k], meas, k >= descent)
        if e.contact:
            return k
        if stuck_from is not None and k >= stuck_from:
            held = meas if held is None else held
            meas = held
        else:
            meas = np.add(e.expected, 0.001)
    return None


def test_the_fused_velocity_step_is_the_regressor_step_to_the_bit(model):
    leg = LegModel(model.params, model.grav)
    rng = np.random.default_rng(2)
    for _ in range(2000):
        th, w, u = (rng.normal(0, 0.5, 3).tolist(), rng.normal(0, 0.01, 3).tolist(), rng.normal(0, 0.5, 3).tolist())
        assert leg.free_velocities(th, w, u) == leg.velocities(leg.regressors(th, w, u))


def test_the_hand_over_unpickles_to_the_swing_s_free_segment(model):
    est = FreeRunEstimator(model, adapt=True)
    swing(est, stuck_from=90)
    st = est._legs[0]
    seg, payload = st.free_segment(), st.free_payload()
    assert seg is not None and len(seg) > 20
    back = pickle.loads(pickle.dumps(payload))
    assert back == seg  # goals, measurements, anchor and descent, to the bit
    assert all(len(row) == 3 and all(isinstance(v, float) for v in row) for row in seg.goals + seg.meas)
    goals, meas = payload.__reduce__()[1][:2]  # two float buffers, not a tuple per tick
    assert isinstance(goals, bytes) and isinstance(meas, bytes) and len(goals) == 24 * len(seg)


def test_the_worker_setup_is_pickled_once_and_arrives_whole(model):
    cal = model.calibration
    setup = AdaptationSetup(model.params, (GRAV.femur_near, GRAV.tibia_far), model.psi_rms, cal.drift,
                            cal.cusum_h, cal.r_max, cal.checked, (0.066, 0.132))
    wrapped = _Prepickled(setup)
    back = pickle.loads(pickle.dumps(wrapped))
    assert isinstance(back, AdaptationSetup)
    for name in ("params", "psi_rms", "drift", "cusum_h", "r_max", "checked"):
        assert np.array_equal(getattr(back, name), getattr(setup, name))
    assert back.gravity == setup.gravity and back.lever == setup.lever


def test_a_detected_swing_is_handed_over_at_its_detection_once(model):
    worker = RecordingWorker()
    est = FreeRunEstimator(model, adapt=True, worker=worker)
    detected = swing(est, stuck_from=85)
    assert detected is not None
    assert len(worker.submitted) == 1  # in the detection's tick, not at the next swing start
    key, _, payload = worker.submitted[0]
    assert key[1] == 0
    assert pickle.loads(pickle.dumps(payload)) == est._legs[0].free_segment()
    swing(est, stuck_from=85)  # the next swing start hands over nothing more for the first
    assert len(worker.submitted) == 2


def test_an_undetected_swing_is_handed_over_at_the_next_swing_start(model):
    worker = RecordingWorker()
    est = FreeRunEstimator(model, adapt=True, worker=worker)
    assert swing(est) is None
    assert worker.submitted == []
    est.start_swing(0, np.array([0.0, 0.3, -0.3]), np.array([0.0, 0.3, -0.3]))
    assert len(worker.submitted) == 1
