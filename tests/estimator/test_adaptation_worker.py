"""Online adaptation in a worker process: the same models as in-tick adaptation, none of its
work on the caller's thread, and a dead worker costs adaptation, never the decision."""
from __future__ import annotations

import numpy as np
import pytest

from estimator.adaptation_worker import AdaptationWorker
from estimator.oe import FreeRunEstimator, FreeRunModel
from estimator.registry import DEFAULT_OE_MODEL

SWING = 100  # ticks: 80 ascending, 20 checked (descent)


def drive(est: FreeRunEstimator, swings: int, after_submit=None, leg: int = 0) -> None:
    """Swings on a moving goal with the leg 3 mrad off the model (a changed leg), the way no
    touchdown turns it: every finished swing is a free segment for the adaptation, and no
    descent is detected (a detection hands the segment to the worker at once, so the worker's
    answer could be installed a swing before the in-tick one's, as the host's timing has it)."""
    q = np.array([0.0, 0.3, -0.3])
    goals = [q + np.array([0.1 * np.sin(0.05 * i), 0.2 * np.sin(0.03 * i), 0.2 * np.sin(0.04 * i)])
             for i in range(SWING)]
    meas = q
    for _ in range(swings):
        est.start_swing(leg, meas, goals[0])
        if after_submit is not None:
            after_submit()
        for k in range(SWING):
            e = est.update(leg, goals[k], meas, k >= 80)
            meas = np.add(e.expected, -0.003)


@pytest.fixture
def worker():
    w = AdaptationWorker()
    yield w
    w.close()


@pytest.fixture(scope="module")
def model() -> FreeRunModel:
    return FreeRunModel.load(DEFAULT_OE_MODEL)


class AnsweredBetweenSwings(AdaptationWorker):
    """A worker whose child gets each segment only at `answer()`, which then waits for its answer:
    a swing start hands the previous swing over and installs the answer to the one before, as
    in-tick adaptation installs what it finished. (Sent at once, the answer could also come in
    before that start's own pick-up, as the host's timing has it: then a leg runs a swing on a
    newer model, and its next segments differ.)"""

    def __init__(self):
        super().__init__()
        self.held = []

    def submit(self, key, setup, seg) -> None:
        self.held.append((key, setup, seg))

    def answer(self) -> None:
        for msg in self.held:
            super().submit(*msg)
        self.held.clear()
        self.wait_idle()
        assert self.failed is None and not self._queue and self._outstanding == 0, \
            self.failed or "no answer within wait_idle's 30 s"


@pytest.fixture
def held_worker():
    w = AnsweredBetweenSwings()
    yield w
    w.close()


def test_offloaded_adaptation_accepts_the_models_in_tick_adaptation_accepts(model, held_worker):
    """Both finish each swing's job before the next swing starts (in-tick adaptation spreads a
    job over the ticks of a swing and may take longer): then they accept the same models."""
    inline = FreeRunEstimator(model)
    offloaded = FreeRunEstimator(model, worker=held_worker)
    drive(inline, 8, after_submit=lambda: inline.adaptation(0).finish())
    drive(offloaded, 8, after_submit=held_worker.answer)  # the answer is in before the swing ends
    assert inline.adaptation_updates(0) > 0, "the changed leg is adapted at all"
    assert offloaded.adaptation_updates(0) == inline.adaptation_updates(0)
    np.testing.assert_array_equal(offloaded.params(0), inline.params(0))
    assert offloaded.levels(0) == inline.levels(0)


def test_the_callers_thread_does_no_adaptation_work(model, worker):
    est = FreeRunEstimator(model, worker=worker)
    drive(est, 4, after_submit=worker.wait_idle)
    assert est._adapt == {}, "no SwingReplayAdaptation lives on the caller's side"
    assert est.adaptation_updates(0) > 0, "yet the leg was adapted, in the worker"


def test_a_dead_worker_leaves_the_leg_on_its_last_model_and_says_why(model, worker):
    est = FreeRunEstimator(model, worker=worker)
    drive(est, 4, after_submit=worker.wait_idle)
    worker._proc.kill()
    worker._proc.join(5)
    drive(est, 1)  # installs what the worker answered before it died
    before = est.params(0).copy()
    drive(est, 3)  # submits go nowhere; decisions go on
    np.testing.assert_array_equal(est.params(0), before)
    assert worker.failed is not None and "adaptation worker" in worker.failed


def test_a_legs_setup_crosses_the_pipe_once_and_a_started_worker_takes_the_first_swing(model, worker):
    worker.start()  # as the daemon does at start-up
    worker.wait_idle()
    sent = []
    conn = worker._conn
    assert conn is not None, "start() spawned the child before any swing"

    class Spy:
        def send(self, msg):
            sent.append(msg)
            conn.send(msg)

        def __getattr__(self, name):
            return getattr(conn, name)

    worker._conn = Spy()
    est = FreeRunEstimator(model, worker=worker)
    drive(est, 4, after_submit=worker.wait_idle)
    assert len(sent) >= 2 and sent[0][1] is not None
    assert all(setup is None for _, setup, _ in sent[1:]), "later swings send the segment alone"
    assert est.adaptation_updates(0) > 0
