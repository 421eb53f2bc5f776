"""The world in its own process (hal.emulator.world_process): the same trajectory as the
in-process HAL, the drills through it, a dead or stopped child, nothing left behind."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from gait.controller import Controller, RobotState  # noqa: E402
from gait.robot import load_robot  # noqa: E402
from hal.emulator.lockstep_hal import WorldLockstepHAL  # noqa: E402
from hal.emulator.realtime_hal import WorldRealtimeHAL, seated_world  # noqa: E402
from hal.emulator.world_process import WorldProcessError, WorldProcessHAL  # noqa: E402
from hal.interface import N_JOINTS  # noqa: E402

ROBOT = load_robot()
REPO = Path(__file__).resolve().parents[3]


def _sit() -> np.ndarray:
    from estimator.registry import make_estimator

    return Controller(ROBOT, make_estimator("threshold", ROBOT)).sit_joints()


SIT = _sit()


@pytest.fixture
def world_hal():
    hals = []

    def make(**kw) -> WorldProcessHAL:
        hal = WorldProcessHAL(ROBOT, SIT, **{"step_timeout": 30.0, **kw})
        hals.append(hal)
        hal.open()
        return hal

    yield make
    for hal in hals:
        hal.close()


def _health(hal):
    arrays = np.zeros(N_JOINTS), np.zeros(N_JOINTS), np.zeros(N_JOINTS, dtype=bool)
    hal.health_into(*arrays)
    return arrays


def _same_sample(a, b, k):
    assert a.t == b.t, k
    assert np.array_equal(a.position, b.position), k
    assert np.array_equal(a.age, b.age) and np.array_equal(a.ok, b.ok), k
    assert (a.misses is None) == (b.misses is None) and (a.misses is None or np.array_equal(a.misses, b.misses)), k


def test_the_process_world_walks_the_same_trajectory_as_the_in_process_one(world_hal):
    """Same goals, same requests, same order: bit-identical samples, health and ground truth."""
    here = WorldRealtimeHAL(WorldLockstepHAL(seated_world(ROBOT, SIT)))
    here.open()
    there = world_hal()
    requests = {100: ("torque", False), 120: ("torque", True), 150: ("kill", 4), 200: ("revive", 4),
                210: ("limit_torque", 5, 0.5), 220: ("set_temperature", 2, 65.0), 240: ("lift", 0.08),
                260: ("lift", 0.0), 270: ("flip",), 290: ("flip",)}
    k_joint = np.arange(N_JOINTS)
    for k in range(330):
        a, b = here.read(), there.read()
        _same_sample(a, b, k)
        for x, y in zip(_health(here), _health(there)):
            assert np.array_equal(x, y, equal_nan=True), k
        assert tuple(here.pose()) == tuple(there.pose()), k
        if k in requests:
            name, *args = requests[k]
            assert getattr(here, name)(*args) == getattr(there, name)(*args), k
        if k % 7:  # every 7th tick writes nothing: the servos keep their goal
            goals = SIT + 0.25 * np.sin(0.05 * k + 0.4 * k_joint) * (k > 20)
            here.write(goals)
            there.write(goals)
        here.advance()
        there.advance()
    assert there.late_steps == 0


def test_the_drills_act_through_the_hal(world_hal):
    hal = world_hal()

    def ticks(n):
        for _ in range(n):
            sample = hal.read()
            hal.advance()
        return sample

    ticks(5)
    z0 = hal.pose().z
    weight = hal.lift(0.1)
    assert weight == pytest.approx(ROBOT.total_mass * 9.81, rel=0.05)
    ticks(20)
    assert hal.pose().z == pytest.approx(z0 + 0.1, abs=0.01)
    assert hal.lift(0.0) == 0.0
    ticks(30)
    assert hal.pose().z == pytest.approx(z0, abs=0.01)
    assert hal.flip() is True
    ticks(30)
    assert hal.pose().tilt > 3.0
    assert hal.flip() is False
    ticks(30)
    assert hal.pose().tilt < 0.2

    hal.kill(7)
    sample = ticks(3)
    assert not sample.ok[7] and sample.ok.sum() == N_JOINTS - 1 and sample.misses[7] == 3
    assert hal.limit_torque(7, 0.5) is False and hal.limit_torque(8, 0.5) is True
    assert np.isnan(_health(hal)[0][7])
    assert hal.revive(7) is True and hal.revive(7) is False
    assert ticks(1).ok.all()

    hal.set_temperature(9, 68.0)  # seen from the next step on, as its next read is
    ticks(1)
    hal.read()
    assert _health(hal)[0][9] == pytest.approx(68.0, abs=0.5)


def test_a_request_the_world_fails_is_an_error_and_the_world_goes_on(world_hal):
    hal = world_hal()
    with pytest.raises(WorldProcessError, match="kill: IndexError"):
        hal._call("kill", 99)  # a servo the world does not have
    hal.read()
    hal.advance()
    assert hal.read().ok.all()


def test_a_killed_world_is_a_clear_error_not_a_hang(world_hal):
    hal = world_hal()
    hal.read()
    hal.advance()
    os.kill(hal._proc.pid, signal.SIGKILL)  # it may have finished the step asked for
    t0 = time.monotonic()
    with pytest.raises(WorldProcessError, match=r"world process died \(killed by SIGKILL\)"):
        for _ in range(3):
            hal.read()
            hal.advance()
    assert time.monotonic() - t0 < 3.0
    with pytest.raises(WorldProcessError, match="died"):
        hal.read()  # no sample, every time
    hal.advance()  # said once, then quiet: the loop is in ERROR and keeps ticking
    hal.torque(False)  # a world that is gone holds no torque
    assert hal.limit_torque(0, 0.5) is False
    with pytest.raises(WorldProcessError, match="died"):
        hal.torque(True)
    with pytest.raises(WorldProcessError, match="died"):
        hal.lift(0.1)


def test_the_loop_goes_to_error_once_when_the_world_dies(world_hal):
    from estimator.registry import make_estimator
    from scarabd.lifecycle import Lifecycle, Supervisor
    from scarabd.loop import ControlLoop
    from scarabd.telemetry import EventQueue

    hal = world_hal()
    events = EventQueue(maxlen=10_000)
    sup = Supervisor(lambda: Controller(ROBOT, make_estimator("threshold", ROBOT)), hal.torque, events.post, int(0.5e9))
    sup.configure()
    loop = ControlLoop(hal, sup, events)
    now = time.monotonic_ns()

    def ticks(n):
        nonlocal now
        for _ in range(n):
            now += 10_000_000
            loop._tick(now, now, 10_000_000, time.monotonic_ns)

    sup.apply("stand", {}, now)
    ticks(300)
    assert sup.ctl.state is RobotState.STANDING
    os.kill(hal._proc.pid, signal.SIGKILL)
    ticks(50)
    assert sup.state is Lifecycle.ERROR and "world process died (killed by SIGKILL)" in sup.error
    assert sup.error.startswith("hal read: WorldProcessError")
    errors = [f for _, name, f in events.drain() if name == "lifecycle" and f.get("new") == "error"]
    assert len(errors) == 1


def test_a_stopped_world_gives_stale_samples_then_catches_up(world_hal):
    hal = world_hal(step_timeout=0.05)
    fresh = hal.read()
    hal.advance()
    os.kill(hal._proc.pid, signal.SIGSTOP)
    try:
        time.sleep(0.05)  # it may have finished the step before it stopped
        hal.read()
        hal.advance()
        stale = hal.read()
        assert not stale.ok.any() and (stale.misses >= 1).all()
        hal.advance()
        assert hal.late_steps >= 1
    finally:
        os.kill(hal._proc.pid, signal.SIGCONT)
    for _ in range(3):
        sample = hal.read()
        hal.advance()
    assert sample.ok.all() and sample.t > fresh.t


def _memfd_maps() -> list[str]:
    return [line for line in Path("/proc/self/maps").read_text().splitlines() if "scarab-world" in line]


def test_close_stops_the_world_and_leaves_no_shared_memory():
    shm_before = sorted(os.listdir("/dev/shm"))
    fds_before = len(os.listdir("/proc/self/fd"))
    hal = WorldProcessHAL(ROBOT, SIT)
    hal.open()
    pid = hal._proc.pid
    assert len(_memfd_maps()) == 1
    hal.read()
    hal.advance()
    hal.close()
    hal.close()  # twice is fine
    assert _memfd_maps() == []
    assert sorted(os.listdir("/dev/shm")) == shm_before
    assert len(os.listdir("/proc/self/fd")) == fds_before
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # exited and reaped
    with pytest.raises(WorldProcessError):
        hal.read()


def test_the_world_ends_with_its_daemon_and_the_daemon_never_imports_mujoco(tmp_path):
    """A daemon process that dies without closing takes its world along (the channel's EOF),
    and with the world in its own process the daemon's process does not load MuJoCo."""
    script = textwrap.dedent("""
        import os, signal, sys
        import numpy as np
        from gait.robot import load_robot
        from scarabd.hal_backends import open_hal
        hal = open_hal("emulator", load_robot(), np.array(%r))
        hal.read(); hal.advance(); hal.read()
        print(hal._proc.pid, "mujoco" in sys.modules, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """) % (SIT.tolist(),)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == -signal.SIGKILL, r.stderr
    pid, imported = r.stdout.split()
    assert imported == "False"
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"the world process {pid} outlived its daemon")


def test_open_hal_builds_the_world_in_its_own_process_unless_told_not_to():
    from scarabd.hal_backends import open_hal

    own = open_hal("emulator", ROBOT, SIT)
    try:
        assert isinstance(own, WorldProcessHAL) and own.kind == "emulator"
        here = open_hal("emulator", ROBOT, SIT, emulator_process=False)
        assert isinstance(here, WorldRealtimeHAL) and here.world is not None
        assert math.isclose(own.read().t, here.read().t) and np.array_equal(own.read().position, here.read().position)
    finally:
        own.close()
