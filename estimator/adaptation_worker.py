"""Online adaptation off the control thread: a child process runs the legs' adaptation jobs.

The control thread hands a finished swing's free segment over (`submit`, one pipe write per
swing) and picks up the newest accepted parameters and decision levels of a leg at that leg's
next swing start (`latest`): the per-tick decision does no adaptation work at all. The child
keeps one `SwingReplayAdaptation` per (estimator, leg), as the in-tick version does, so the
accepted models are the same ones; they only arrive when the child is done, not by a fixed tick.

One child per daemon process, started on a helper thread by `start()` (the daemon, at
start-up) or at the first submit (a throwaway estimator starts none; spawning never costs a
tick). A leg's setup goes over once, with its first segment; later swings send the segment
alone. If the child is gone, legs keep the last parameters they were given and `failed` says why. Messages are our own objects between our
own processes (pickled by multiprocessing); no user file goes through here.
"""
from __future__ import annotations

import multiprocessing
import select
import threading
import time
from dataclasses import dataclass

import numpy as np

from estimator.freerun import GravityShape, LegModel
from estimator.freerun_adapt import FreeSegment, SwingReplayAdaptation


@dataclass(frozen=True)
class AdaptationSetup:
    """What the child needs to build a leg's adaptation: the trained model and its levels."""

    params: np.ndarray  # (3, N_FEATURES)
    gravity: tuple[float, float]
    psi_rms: np.ndarray
    drift: np.ndarray
    cusum_h: np.ndarray
    r_max: np.ndarray
    checked: np.ndarray
    lever: tuple[float, float]  # femur, tibia lengths, m


@dataclass(frozen=True)
class LegAdaptationState:
    """A leg's adaptation as the child last reported it."""

    rows: list  # accepted parameters, (3, N_FEATURES) as lists
    own_levels: tuple | None  # (drift, h, r_max, push levels), once the leg has its own
    stats: dict


def _build(setup: AdaptationSetup) -> SwingReplayAdaptation:
    from estimator.oe_decision import Calibration, FootLever, own_levels_job

    trained = Calibration(setup.drift, setup.cusum_h, setup.r_max, setup.checked)
    lever = FootLever(*setup.lever)
    return SwingReplayAdaptation(LegModel(setup.params, GravityShape(*setup.gravity)), setup.psi_rms,
                                 levels_job=lambda descents: own_levels_job(descents, trained, lever))


def _child(conn) -> None:
    """The child's loop: the newest segment per key first (older waiting ones are dropped, as
    SwingReplayAdaptation.submit does), each worked to the end, its state sent back."""
    legs: dict = {}
    dropped: dict = {}  # segments that a newer one of the same leg replaced before their turn
    while True:
        pending: dict = {}
        try:
            msg = conn.recv()
            while True:
                if msg is None:
                    return
                key, setup, seg = msg  # setup: with a key's first segment only, else None
                if key in pending:
                    dropped[key] = dropped.get(key, 0) + 1
                    setup = setup if setup is not None else pending[key][0]
                consumed = pending[key][2] + 1 if key in pending else 1
                pending[key] = (setup, seg, consumed)
                if not conn.poll():
                    break
                msg = conn.recv()
        except (EOFError, OSError):
            return
        for key, (setup, seg, consumed) in pending.items():
            if key not in legs:
                legs[key] = _build(setup)
            ad = legs[key]
            ad.submit(seg)
            ad.finish()
            stats = dict(ad.stats, dropped=ad.stats["dropped"] + dropped.get(key, 0))
            state = LegAdaptationState([list(r) for r in ad.accepted.rows], ad.own_levels, stats)
            try:
                conn.send((key, state, consumed))
            except (BrokenPipeError, OSError):
                return


class AdaptationWorker:
    """The control thread's side: submit segments, read the latest state per key."""

    def __init__(self):
        self._lock = threading.Lock()
        self._conn = None
        self._proc = None
        self._starting = False
        self._queue: list = []  # submitted before the child was up
        self._setup_sent: set = set()  # keys whose setup the child has (or is queued to get)
        self._poller = None  # select.poll on the pipe: a cheap "is a reply waiting?"
        self._latest: dict = {}
        self._outstanding = 0  # segments sent that the child has not answered yet
        self.failed: str | None = None

    def start(self) -> None:
        """Spawn the child now, off this thread (the daemon at start-up, so the spawn and the
        child's imports do not fall into the first walk); idempotent."""
        with self._lock:
            self._start_locked()

    def submit(self, key, setup: AdaptationSetup, seg: FreeSegment) -> None:
        with self._lock:
            if self.failed is not None:
                return
            first = key not in self._setup_sent
            self._setup_sent.add(key)
            if self._conn is None:
                queued = next((m for m in self._queue if m[0] == key), None)
                setup_kept = setup if first or queued is None else queued[1]
                self._queue = [m for m in self._queue if m[0] != key] + [(key, setup_kept, seg)]
                self._start_locked()
                return
            conn = self._conn
            self._outstanding += 1
        try:
            conn.send((key, setup if first else None, seg))
        except (BrokenPipeError, OSError) as exc:
            self.failed = f"adaptation worker gone: {exc}"

    def _start_locked(self) -> None:
        if self._conn is None and not self._starting and self.failed is None:
            self._starting = True
            threading.Thread(target=self._start, name="scarabd-adapt-start", daemon=True).start()

    def latest(self, key) -> LegAdaptationState | None:
        """The newest state the child reported for `key`."""
        self._drain()
        return self._latest.get(key)

    def wait_idle(self, timeout: float = 30.0) -> None:
        """Tests and offline use: wait until every submitted segment has an answer."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.failed is None:
            with self._lock:
                idle = not self._queue and not self._starting and self._outstanding == 0
            if idle:
                return
            conn = self._conn
            if conn is None:
                time.sleep(0.02)
            elif conn.poll(0.05):
                self._drain()

    def _drain(self) -> None:
        """Read every reply waiting (never blocks)."""
        conn, poller = self._conn, self._poller
        if conn is None:
            return
        try:
            while poller.poll(0):  # conn.poll() builds a selector per call: 14 us here
                key, state, consumed = conn.recv()
                self._latest[key] = state
                with self._lock:
                    self._outstanding -= consumed
        except (EOFError, OSError) as exc:
            self.failed = f"adaptation worker gone: {exc}"
            self._conn = None

    def _start(self) -> None:
        try:
            ctx = multiprocessing.get_context("spawn")  # never fork a threaded daemon
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_child, args=(child,), name="scarabd-adapt", daemon=True)
            proc.start()
            child.close()
            poller = select.poll()
            poller.register(parent.fileno(), select.POLLIN)
        except Exception as exc:  # no process can be started: legs keep the trained model
            with self._lock:
                self.failed = f"adaptation worker not started: {type(exc).__name__}: {exc}"
                self._starting = False
            return
        with self._lock:
            for msg in self._queue:
                parent.send(msg)
            self._outstanding += len(self._queue)
            self._queue = []
            self._proc, self._poller, self._conn, self._starting = proc, poller, parent, False

    def close(self) -> None:
        conn, proc = self._conn, self._proc
        self._conn = None
        if conn is not None:
            try:
                conn.send(None)
            except OSError:
                pass
        if proc is not None:
            proc.join(2.0)
            if proc.is_alive():
                proc.terminate()


_shared: AdaptationWorker | None = None
_shared_lock = threading.Lock()


def shared_worker() -> AdaptationWorker:
    """The process's one adaptation worker (its child starts at `start()` or the first submit)."""
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = AdaptationWorker()
        return _shared


def start_shared_worker() -> None:
    """Spawn the shared worker's child now if an estimator of this process uses it."""
    with _shared_lock:
        worker = _shared
    if worker is not None:
        worker.start()
