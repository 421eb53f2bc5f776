"""`scarab bench controller`: what the controller costs per tick (`scarab-bench-controller/1`).

A walk is recorded once in lockstep with the physics world (the joint positions the HAL read
each tick), then replayed through the controller the daemon runs (its supervisor, the estimator
slots and guard around the named estimator, the adaptation worker), in-process, with no world
and no sockets: each tick is `Supervisor.step` on the recorded positions plus what the loop
posts (its dead reckoning, as on a HAL that knows no pose, and `scarabd.loop.tick_frame`). The
replay is open loop: the goals are discarded, so the controller may part from the recording by
a tick here and there (its adaptation arrives from a worker, not in the tick) and still does a
walking tick's work. Only the walking ticks are measured, on the thread's CPU clock (what the
daemon reports as control_cpu_us).

Host noise is kept small three ways: the ticks run back to back (`pace` runs them on 10 ms
deadlines as the daemon does, where the host's other work cools the caches between ticks: on a
loaded shared machine that costs a multiple); the CPU clock leaves out preemption; and the
verdict is on each tick's least time over several replays (`least_per_tick`), since what the
host adds varies between replays by a multiple and at different ticks. Each replay's own
numbers are reported beside it. Instrumented replays say where the time goes: the exclusive CPU
time of each phase (their timers cost microseconds of their own, so the verdict comes from the
clean replays). An untimed warm-up replay comes first: the first in a process spawns the
adaptation worker.
"""
from __future__ import annotations

import gc
import os
import platform
import statistics
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

SCHEMA = "scarab-bench-controller/1"
TARGETS = {"p99_us": 250.0, "max_us": 1000.0}
# The phases of a tick, each timed exclusive of the others nested in it:
#   contact   the estimator slots, guard and model: the contact decisions of the swinging legs
#   ik        inverse kinematics (the nearest reachable foot point per leg)
#   fk        forward kinematics (measured feet for levelling and odometry)
#   planning  swing trajectories (planned ahead in the body phase)
#   levelling the body phase's start: the foothold plane, levelling and the body's move
#   odometry  leg odometry (the pose fitted to the standing feet)
#   gait      the rest of the supervisor's and controller's step: state machine, body motion
#   frame     the telemetry frame: the controller's snapshot and the loop's frame
PHASES = ("contact", "ik", "fk", "planning", "levelling", "odometry", "gait", "frame")
# What a walking tick does, by the frame phase before and after its step: a swing tick, a body
# tick, the landing (the last swinging foot down: the body phase is planned, levelling) and the
# new frame (the body phase done: the next swings start).
TICK_KINDS = ("swing", "body", "landing", "new frame")
_KIND = {("swing", "swing"): 0, ("body", "body"): 1, ("swing", "body"): 2, ("body", "swing"): 3}
SLOWEST = 10  # ticks listed with their phases
SETTLE_TICKS = 50
SPIN_NS = 200_000  # the daemon's default (DaemonConfig.spin_us): paced ticks wake as the loop's do
WARM_UP_TICKS = 300  # walking ticks of the untimed warm-up replay (the first frames' hand-overs)


@dataclass(frozen=True)
class WalkRecording:
    """What the HAL read each tick of a lockstep walk, from the stand command on."""

    measured: np.ndarray  # (T, 18) rad
    walk_tick: int  # index of the first tick after the walk command
    velocity: tuple[float, float, float]  # the command (vx, vy, yaw_rate), as the gait clamped it
    terrain: str
    seed: int
    gait: str
    mode: str
    swing: str

    @property
    def walk_ticks(self) -> int:
        return len(self.measured) - self.walk_tick

    def head(self, walking_ticks: int) -> "WalkRecording":
        """The recording up to its first `walking_ticks` walking ticks."""
        return replace(self, measured=self.measured[: self.walk_tick + walking_ticks])

    def describe(self) -> dict:
        return {"source": "lockstep walk", "terrain": self.terrain, "seed": self.seed, "gait": self.gait,
                "mode": self.mode, "swing": self.swing, "ticks": len(self.measured),
                "walk_ticks": self.walk_ticks, "velocity": list(self.velocity)}


def record_walk(seconds: float, *, terrain: str = "rough", seed: int = 1, estimator: str = "recommended",
                gait: str = "tripod", mode: str = "adaptive", swing: str = "triangle", robot=None,
                progress: Callable[[float], None] | None = None) -> WalkRecording:
    """Stand up, settle, then walk `seconds` forward and turning (the command of `scarab bench
    loop`: 0.7 of the gait's fastest forward speed, 0.3 of its fastest turn), recording the
    measured joints of every tick."""
    from estimator.registry import make_estimator
    from gait.controller import Controller, RobotState, Velocity
    from gait.robot import load_robot
    from hal.emulator.lockstep_hal import WorldLockstepHAL
    from hal.emulator.terrain import parse_terrain
    from hal.emulator.world import World

    robot = robot or load_robot()
    world = World(robot, terrain=parse_terrain(terrain, seed))
    ctl = Controller(robot, make_estimator(estimator, robot), gait=gait, mode=mode, swing=swing)
    hal = WorldLockstepHAL(world)
    world.reset(ctl.sit_joints(), body_height=robot.gait.sit_height + robot.foot_radius + 0.002)
    hal.open()
    measured: list[np.ndarray] = []

    def tick() -> None:
        q = hal.read().position
        measured.append(q.copy())
        hal.write(ctl.step(q))

    ctl.stand()
    while ctl.state is not RobotState.STANDING:
        tick()
    for _ in range(SETTLE_TICKS):
        tick()
    walk_tick = len(measured)
    turn = ctl.clamp_velocity(Velocity(0.0, 0.0, 10.0)).yaw_rate
    v = ctl.walk(0.7 * ctl.max_speed(), 0.0, 0.3 * turn)
    n = max(1, round(seconds * 100))
    for i in range(n):
        tick()
        if progress and i % 500 == 0:
            progress(i / n)
    return WalkRecording(np.array(measured), walk_tick, (v.vx, v.vy, v.yaw_rate), terrain, seed, gait, mode, swing)


def daemon_supervisor(robot, estimator: str, gait: str, mode: str, swing: str):
    """The supervisor, controller and estimator slots as scarabd builds them
    (`scarabd.daemon.Daemon._build`), with a torque switch that does nothing; -> (supervisor,
    event queue)."""
    from gait.controller import Controller
    from scarabd.config import build_estimator
    from scarabd.estimator_slots import EstimatorSlots
    from scarabd.lifecycle import Supervisor
    from scarabd.telemetry import EventQueue

    events = EventQueue()

    def make_controller():
        slots = EstimatorSlots(build_estimator(estimator, robot), emit=lambda name, **f: events.post(name, **f))
        ctl = Controller(robot, slots, gait=gait, mode=mode, swing=swing)
        ctl.max_speed()
        return ctl

    sup = Supervisor(make_controller, lambda enabled: None, events.post, deadman_ns=10**18)
    sup.configure()
    return sup, events


class PhaseClock:
    """Exclusive CPU time per phase within a tick: a wrapped call's time counts for its phase,
    less the time of the wrapped calls inside it (which count for theirs). The thread's CPU
    clock, as the daemon's control_cpu_us: time the host takes the CPU away is not the phase's.
    Reading that clock is a system call of about two microseconds, which lands inside each
    timed interval once; its median cost, measured at start, is taken off every interval."""

    def __init__(self, phases=PHASES, clock: Callable[[], int] = time.thread_time_ns):
        self.index = {p: i for i, p in enumerate(phases)}
        self.acc = [0] * len(phases)  # ns this tick, per phase
        self._inner: list[int] = []  # per open call: ns spent in wrapped calls inside it
        self.clock = clock
        self.overhead = clock_cost(clock)

    def wrap(self, phase: str, fn: Callable) -> Callable:
        k, acc, inner, now, cost = self.index[phase], self.acc, self._inner, self.clock, self.overhead

        def timed(*args, **kwargs):
            inner.append(0)
            t0 = now()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = max(now() - t0 - cost, 0)
                acc[k] += max(dt - inner.pop(), 0)
                if inner:
                    inner[-1] += dt + cost
        return timed

    def take(self) -> list[int]:
        """This tick's ns per phase; starts the next tick at zero."""
        out = list(self.acc)
        self.acc[:] = [0] * len(self.acc)
        return out


def clock_cost(clock: Callable[[], int], n: int = 2000) -> int:
    """Median ns between two consecutive readings of `clock`: what one reading adds to an interval."""
    gaps = []
    for _ in range(n):
        a = clock()
        gaps.append(clock() - a)
    return int(statistics.median(gaps))


# phase -> where its calls are, on the controller (attribute paths); a path a controller version
# does not have is skipped, so the bench also times the code before a change (a baseline tree)
PHASE_CALLS = {
    "contact": ("estimator.update", "estimator.start_swing"),
    "ik": ("kin.nearest_angles_body",),
    "fk": ("kin.foot_body", "kin.fk_body"),
    "planning": ("strides.plan", "_plan_ahead"),  # a whole swing at a frame start; a piece of one
    "levelling": ("_begin_body", "_plan_body"),  # what the body phase levels on; the levelling
    "odometry": ("_update_odometry_after_landing", "odometry.update", "odometry.land",
                 "odometry.correct_up", "odometry.reset"),
}


def instrument(sup, clock: PhaseClock) -> None:
    """Wrap the calls of each phase (PHASE_CALLS) on this supervisor's controller, its instances
    only; the supervisor's step is the gait phase, the rest of it."""
    ctl = sup.ctl
    for phase, paths in PHASE_CALLS.items():
        for path in paths:
            owner_name, _, name = path.rpartition(".")
            owners = ctl.kin if owner_name == "kin" else (getattr(ctl, owner_name) if owner_name else ctl,)
            for owner in owners:
                if hasattr(owner, name):  # object.__setattr__: the kinematics are frozen dataclasses
                    object.__setattr__(owner, name, clock.wrap(phase, getattr(owner, name)))
    sup.step = clock.wrap("gait", sup.step)


@dataclass
class ReplayTimes:
    """Per walking tick of one replay: ns of the controller step and of the frame (what the
    loop posts), on the thread's CPU clock and on the wall clock."""

    control_cpu: np.ndarray
    frame_cpu: np.ndarray
    control_wall: np.ndarray
    frame_wall: np.ndarray
    phases: np.ndarray | None  # (ticks, len(PHASES)) exclusive CPU ns, instrumented passes only
    kind: np.ndarray  # index into TICK_KINDS per walking tick
    swings: int


def replay(rec: WalkRecording, *, robot=None, estimator: str = "recommended", pace: bool = False,
           instrumented: bool = False) -> ReplayTimes:
    """One pass of the recording through a fresh daemon supervisor (module doc); only the
    walking ticks are kept. The garbage collector runs as in the daemon: everything built
    before the first tick is frozen out of it."""
    from gait.robot import load_robot
    from hal.interface import JointSample
    from scarabd.clock import PERIOD_NS, DeadlineSleeper
    from scarabd.loop import Odometry, tick_frame
    from scarabd.telemetry import LoopTiming, Mailbox

    robot = robot or load_robot()
    sup, _ = daemon_supervisor(robot, estimator, rec.gait, rec.mode, rec.swing)
    odometry, mailbox = Odometry(PERIOD_NS / 1e9), Mailbox()

    def post(tick: int, now: int, sample, control_ns: int, cpu_ns: int) -> None:  # ControlLoop._post's work
        odometry.update(sup.ctl)
        timing = LoopTiming(period=PERIOD_NS, late=0, overruns=0, skipped=0, read=0, control=control_ns,
                            write=0, world=0, cpu=cpu_ns, fifo=False)
        mailbox.put(tick_frame(tick, now, sup, sample, odometry.pose(), timing))

    clock = PhaseClock() if instrumented else None
    if instrumented:
        instrument(sup, clock)
        post = clock.wrap("frame", post)
    samples = [JointSample(0.01 * i, q) for i, q in enumerate(rec.measured)]
    n, first = len(samples), rec.walk_tick
    keep = n - first
    out = ReplayTimes(*(np.zeros(keep, dtype=np.int64) for _ in range(4)),
                      np.zeros((keep, len(PHASES)), dtype=np.int64) if instrumented else None,
                      np.zeros(keep, dtype=np.int8), 0)
    cpu, wall = time.thread_time_ns, time.perf_counter_ns
    sleeper = DeadlineSleeper(SPIN_NS)
    vx, vy, yaw_rate = rec.velocity
    gc.collect()
    gc.freeze()
    deadline = time.monotonic_ns() + PERIOD_NS
    try:
        sup.apply("stand", {}, deadline)
        for i, sample in enumerate(samples):
            if pace:
                sleeper.sleep_until(deadline)
            now = deadline
            deadline += PERIOD_NS
            if i == first:  # between ticks, as the loop drains its commands
                sup.apply("walk", {"vx": vx, "vy": vy, "yaw_rate": yaw_rate}, now)
            before = sup.ctl.phase
            if instrumented:
                clock.take()  # what the commands between ticks did is no phase of a tick
            c0, w0 = cpu(), wall()
            sup.step(now, sample.position)  # the goals are discarded: the recording is the robot
            c1, w1 = cpu(), wall()
            post(i + 1, now, sample, w1 - w0, c1 - c0)
            c2, w2 = cpu(), wall()
            mailbox.drain()  # what the telemetry publisher does on its own thread, untimed
            k = i - first
            if k >= 0:
                out.control_cpu[k], out.frame_cpu[k] = c1 - c0, c2 - c1
                out.control_wall[k], out.frame_wall[k] = w1 - w0, w2 - w1
                if instrumented:
                    out.phases[k] = clock.take()
                out.kind[k] = _KIND[before._value_, sup.ctl.phase._value_]
    finally:
        gc.unfreeze()
    out.swings = sup.ctl.swing_count
    return out


def _dist(ns: np.ndarray) -> dict:
    """p50 / p99 / p99.9 / max / mean in microseconds of ns samples."""
    from scarabd.telemetry import distribution

    d = distribution(np.asarray(ns, dtype=np.float64))
    return {k: d[k] for k in ("mean", "p50", "p99", "p999", "max")}


def least_per_tick(values: list[np.ndarray], kinds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each tick's least value over the replays. On this shared host the cost of one tick varies
    between replays by a multiple, and not at the same ticks (they are uncorrelated): the least
    is the controller's own cost, the host's noise taken out. Ticks are matched by kind and
    order (the n-th landing of each replay with the others' n-th), not by index: a replay may
    land a foot a tick apart (its adaptation arrives from a worker), which shifts the ticks after.
    values: per replay, per tick (ticks, ...); kinds: per replay, TICK_KINDS index per tick.
    -> (least values, their kinds, their ticks in the first replay)."""
    least, kind, tick = [], [], []
    for i in range(len(TICK_KINDS)):
        where = [np.flatnonzero(k == i) for k in kinds]
        n = min(len(w) for w in where)
        if n == 0:
            continue
        least.append(np.stack([v[w[:n]] for v, w in zip(values, where)]).min(axis=0))
        kind.append(np.full(n, i, dtype=np.int8))
        tick.append(where[0][:n])
    order = np.argsort(np.concatenate(tick), kind="stable")
    return np.concatenate(least)[order], np.concatenate(kind)[order], np.concatenate(tick)[order]


def tick_summary(tick: np.ndarray, kind: np.ndarray) -> dict:
    """The distribution of per-tick ns and, by kind (TICK_KINDS), its share of the ticks and
    its own distribution."""
    kinds = {}
    for i, name in enumerate(TICK_KINDS):
        mask = kind == i
        kinds[name] = {"share": float(mask.mean()), **_dist(tick[mask])} if mask.any() else None
    return {"all": _dist(tick), "kinds": kinds}


def phase_summary(phases: np.ndarray) -> dict:
    """Where the time goes, from (ticks, PHASES) ns: per phase its share of all the ticks' time,
    its per-tick distribution (us, every walking tick, 0 where it did not run), the ticks it
    ran in, and its mean in the slowest 1 % of ticks."""
    total = phases.sum(axis=1)
    tail = total >= np.percentile(total, 99)
    grand = max(float(total.sum()), 1.0)
    out = {}
    for j, name in enumerate(PHASES):
        col = phases[:, j]
        out[name] = {"share": float(col.sum() / grand), "ticks": int((col > 0).sum()), **_dist(col),
                     "tail_mean": float(col[tail].mean() / 1e3)}
    return out


def slowest_ticks(phases: np.ndarray, kind: np.ndarray, tick: np.ndarray, n: int = SLOWEST) -> list[dict]:
    """The n ticks with the most phase time: their walking tick, kind and each phase's us."""
    total = phases.sum(axis=1)
    return [{"tick": int(tick[k]), "us": float(total[k] / 1e3), "kind": TICK_KINDS[kind[k]],
             "phases_us": {name: float(phases[k, j] / 1e3) for j, name in enumerate(PHASES) if phases[k, j]}}
            for k in np.argsort(total)[::-1][:n]]


def replay_summary(t: ReplayTimes) -> dict:
    """One clean replay as measured, host noise and all: the tick on the CPU and wall clocks."""
    return {"swings": t.swings, "tick_cpu_us": _dist(t.control_cpu + t.frame_cpu),
            "tick_wall_us": _dist(t.control_wall + t.frame_wall)}


def host_info() -> dict:
    cpu = None
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    except OSError:
        pass
    u = platform.uname()
    return {"hostname": u.node, "kernel": u.release, "machine": u.machine, "cpu": cpu, "cpus": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__}


def bench_controller(seconds: float = 20.0, *, estimator: str = "recommended", terrain: str = "rough",
                     seed: int = 1, replays: int = 3, pace: bool = False, recording: WalkRecording | None = None,
                     progress: Callable[[str], None] | None = None) -> dict:
    """Record (unless given `recording`), warm up, then `replays` clean and as many
    instrumented replays, interleaved. The verdict is on each tick's least CPU time over the
    clean replays (`least_per_tick`); each replay's own distribution is reported beside it."""
    from gait.robot import load_robot

    robot = load_robot()
    say = progress or (lambda line: None)
    load_before = os.getloadavg()
    if recording is None:
        say(f"recording {seconds:g} s of walking on {terrain} terrain (seed {seed})")
        recording = record_walk(seconds, terrain=terrain, seed=seed, estimator=estimator, robot=robot)
    replay(recording.head(WARM_UP_TICKS), robot=robot, estimator=estimator)
    clean, instrumented = [], []
    for i in range(replays):
        say(f"replay {i + 1}/{replays}: {recording.walk_ticks} walking ticks, {'paced' if pace else 'back to back'}")
        clean.append(replay(recording, robot=robot, estimator=estimator, pace=pace))
        instrumented.append(replay(recording, robot=robot, estimator=estimator, pace=pace, instrumented=True))
    kinds = [t.kind for t in clean]
    control, _, _ = least_per_tick([t.control_cpu for t in clean], kinds)
    frame, _, _ = least_per_tick([t.frame_cpu for t in clean], kinds)
    tick, kind, _ = least_per_tick([t.control_cpu + t.frame_cpu for t in clean], kinds)
    ticks = tick_summary(tick, kind)
    phases, phase_kind, phase_tick = least_per_tick([t.phases for t in instrumented], [t.kind for t in instrumented])
    verdict = {"p99_ok": ticks["all"]["p99"] <= TARGETS["p99_us"], "max_ok": ticks["all"]["max"] <= TARGETS["max_us"]}
    return {
        "schema": SCHEMA,
        "estimator": estimator,
        "recording": recording.describe(),
        "pace": "10 ms deadlines" if pace else "back to back",
        "replays": replays,
        "ticks": recording.walk_ticks,
        "matched_ticks": int(len(tick)),  # the ticks every replay has (least_per_tick)
        "clock": "thread CPU time (time.thread_time_ns); each tick's least over the replays",
        "tick_us": ticks["all"],
        "kinds": ticks["kinds"],
        "control_cpu_us": _dist(control),
        "frame_cpu_us": _dist(frame),
        "phases_us": phase_summary(phases),
        "slowest": slowest_ticks(phases, phase_kind, phase_tick),
        "replay_runs": [replay_summary(t) for t in clean],
        "targets": TARGETS,
        "verdict": verdict,
        "host": host_info(),
        "load": {"before": list(load_before), "after": list(os.getloadavg())},
    }


def format_summary(result: dict) -> str:
    """The verdict's numbers, the ticks by kind and the phase table, for a terminal."""
    t = result["tick_us"]
    runs = "; ".join(f"p50 {r['tick_cpu_us']['p50']:.0f} p99 {r['tick_cpu_us']['p99']:.0f} "
                     f"max {r['tick_cpu_us']['max']:.0f}" for r in result["replay_runs"])
    lines = [f"controller tick (step + frame, thread CPU, each tick's least over {result['replays']} replays "
             f"{result['pace']}) over {result['ticks']} walking ticks: p50 {t['p50']:.0f} us, p99 {t['p99']:.0f} us, "
             f"max {t['max']:.0f} us (targets p99 <= {TARGETS['p99_us']:.0f}, max <= {TARGETS['max_us']:.0f})",
             f"each replay as measured: {runs} us",
             f"{'tick kind':10s} {'share':>6s} {'p50':>7s} {'p99':>7s} {'max':>7s}  us (thread CPU)"]
    for name, k in result["kinds"].items():
        if k is not None:
            lines.append(f"{name:10s} {100 * k['share']:5.1f}% {k['p50']:7.0f} {k['p99']:7.0f} {k['max']:7.0f}")
    lines.append(f"{'phase':10s} {'share':>6s} {'mean':>7s} {'p99':>7s} {'max':>7s} {'slowest 1 %':>12s}  us "
                 "(instrumented replays)")
    for name, p in result["phases_us"].items():
        lines.append(f"{name:10s} {100 * p['share']:5.1f}% {p['mean']:7.1f} {p['p99']:7.1f} {p['max']:7.1f} "
                     f"{p['tail_mean']:12.1f}")
    return "\n".join(lines)
