"""WorldProcessHAL: the emulator world in a process of its own, as real servos are hardware of their own.

A child (`python -m hal.emulator.world_process`) runs the daemon's world (`seated_world` behind a
`WorldRealtimeHAL`), so its physics and firmware share no GIL and no thread with the control loop.
Per tick: `write()` stores the goals; `advance()` puts them into the shared block and asks for a
10 ms step (one byte on a pipe), returning at once: the world steps while the loop sleeps; the
next `read()` takes that step's result (one byte back), waiting for it at most `step_timeout` s,
else it returns a stale sample with every joint not ok, as a bus whose replies do not come.
Torque, limit_torque, kill, revive, the drills and close are requests of plain JSON data on a
channel of their own, applied between steps, their replies awaited.
`pose()` is the ground truth of the last step taken (the instant of the latest sample). A dead
child is a `WorldProcessError` naming how it ended; close() stops it and frees the block.
Layout, handshake, timeouts and numbers: docs/design/emulator.md ("The world in its own process").
"""
from __future__ import annotations

import json
import mmap
import os
import select
import signal
import subprocess
import sys
import threading
from multiprocessing.connection import Connection, Pipe
from pathlib import Path

import numpy as np

from hal.emulator.lockstep_hal import Answers
from hal.interface import HAL, N_JOINTS, POSE_GROUND_TRUTH, HealthSource, JointSample, ServoHealth, TrunkPose

STEP, DONE, FAILED = b"s", b"d", b"!"  # the per-tick bytes on the step and done pipes
STEP_TIMEOUT_S = 0.01  # how long read() waits for a step beyond its tick: one more tick
START_TIMEOUT_S = 120.0  # a fresh interpreter importing MuJoCo and building the world, on a busy host
COMMAND_TIMEOUT_S = 10.0  # a request's reply (the drills search for the ground: milliseconds)

# The shared block: (name, dtype, length). The parent writes REQUEST before each step request,
# the world writes RESULT during the step, `seq` last. Each side touches the block only while
# the other waits for its byte (module docstring), so neither ever reads half a write.
REQUEST = (("written", np.int64, 1),  # 1: goals were written this tick (else the servos keep theirs)
           ("goals", np.float64, N_JOINTS),  # rad
           ("request", np.int64, 1))  # the number of the step asked for
RESULT = (("t", np.float64, 1),  # s, simulation time
          ("position", np.float64, N_JOINTS),  # rad, as the servos report it (World.measured)
          ("temperature", np.float64, N_JOINTS), ("load", np.float64, N_JOINTS),  # health_into's,
          ("shutdown", np.bool_, N_JOINTS),  # NaN / False for a dead servo
          ("voltage", np.float64, N_JOINTS), ("error", np.int64, N_JOINTS), ("alarm", np.int64, N_JOINTS),
          ("pose", np.float64, 5),  # trunk x, y, z (m), yaw, tilt (rad)
          ("seq", np.int64, 1))  # the step whose result this is (0: the world as built)


class WorldProcessError(RuntimeError):
    """The world process is gone, failed a step or does not answer; the message says which."""


class Fields:
    """Numpy views, one per field, over `buf` from `offset`; `nbytes` is their extent."""

    def __init__(self, fields, buf, offset: int = 0):
        start = offset
        for name, dtype, n in fields:
            view = np.ndarray((n,), dtype, buffer=buf, offset=offset)
            setattr(self, name, view)
            offset += -(-view.nbytes // 8) * 8
        self.nbytes = offset - start

    @staticmethod
    def size(fields) -> int:
        return sum(-(-np.dtype(dtype).itemsize * n // 8) * 8 for _, dtype, n in fields)


BLOCK_SIZE = Fields.size(REQUEST) + Fields.size(RESULT)


class WorldProcessHAL(HAL):
    kind = "emulator"
    health_source = HealthSource.IN_TICK

    def __init__(self, robot, sit_joints, terrain: str = "flat", seed: int = 0, dt: float = 0.01,
                 step_timeout: float = STEP_TIMEOUT_S, start_timeout: float = START_TIMEOUT_S,
                 command_timeout: float = COMMAND_TIMEOUT_S):
        self._setup = (robot, np.asarray(sit_joints, dtype=float), terrain, seed, dt)
        self.step_timeout, self.start_timeout, self.command_timeout = step_timeout, start_timeout, command_timeout
        self.answers = Answers(N_JOINTS)  # dead servos read stale, as in the lockstep HAL
        self.late_steps = 0  # ticks whose step was dropped: the world was still on the last one
        self._goals = np.zeros(N_JOINTS)
        self._written = False
        self._lock = threading.Lock()  # the channel and the block: the control thread, close() and drills
        self._proc = self._conn = self._mmap = self._req = self._res = None
        self._seq = 0  # the latest step asked for
        self._pending = False  # asked for, its result not taken yet
        self._failed: str | None = None  # why the world is gone
        self._late_reads = 0  # reads in a row the world has not answered in time
        self._last = None  # the latest sample returned
        self._pose = None

    # --- lifecycle -------------------------------------------------------------------------
    def open(self) -> None:
        """Start the child, hand it the world's setup and wait until it has built the world."""
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> None:
        fd = os.memfd_create("scarab-world")  # anonymous: nothing to leak in /dev/shm
        self._conn, child = Pipe()  # requests and replies
        step_r, self._step_w = os.pipe()  # one byte per step asked for ...
        self._done_r, done_w = os.pipe()  # ... and one per step done: a tick costs two syscalls
        try:
            os.ftruncate(fd, BLOCK_SIZE)
            self._mmap = mmap.mmap(fd, BLOCK_SIZE)
            root = str(Path(__file__).resolve().parents[2])  # the child runs this checkout's code
            env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
            fds = (child.fileno(), fd, step_r, done_w)
            self._proc = subprocess.Popen([sys.executable, "-m", "hal.emulator.world_process", *map(str, fds)],
                                          pass_fds=fds, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env)
        finally:
            for own in (fd, step_r, done_w):  # the child has its own; the mapping keeps the memory
                os.close(own)
            child.close()
        os.set_blocking(self._done_r, False)
        self._poller = select.poll()
        self._poller.register(self._conn.fileno(), select.POLLIN)
        self._done_poll = select.poll()
        self._done_poll.register(self._done_r, select.POLLIN)
        self._req = Fields(REQUEST, self._mmap)
        self._res = Fields(RESULT, self._mmap, self._req.nbytes)
        self._res_bytes = np.ndarray((self._res.nbytes,), np.uint8, buffer=self._mmap, offset=self._req.nbytes)
        self._mirror = np.zeros(self._res.nbytes, np.uint8)  # the parent's copy of the latest result
        self._got = Fields(RESULT, self._mirror)
        with self._lock:
            try:
                self._conn.send(self._setup)  # our own Robot description and plain values, to our own child
            except OSError:
                self._gone()
            self._pending = True
            if not self._collect(self.start_timeout):
                self._fail(f"the world process did not start within {self.start_timeout:g} s")
                raise WorldProcessError(self._failed)

    def close(self) -> None:
        """Torque off, stop the child and free the block (also after the child died)."""
        with self._lock:
            proc, conn = self._proc, self._conn
            if proc is not None and self._failed is None:
                try:
                    if not self._pending or self._collect(1.0):
                        self._request(("close",), 2.0)
                except (WorldProcessError, ValueError):
                    pass
            self._failed = self._failed or "the world process was closed"
            if conn is not None:
                conn.close()
                os.close(self._step_w)
                os.close(self._done_r)
            if proc is not None:
                try:
                    proc.wait(2.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            self._proc = self._conn = None
            self._req = self._res = self._res_bytes = None  # no view may outlive the mapping
            if self._mmap is not None:
                self._mmap.close()
                self._mmap = None

    # --- the tick ----------------------------------------------------------------------------
    def read(self) -> JointSample:
        with self._lock:
            self._check()
            if self._pending and not self._collect(self.step_timeout):
                return self._late_sample()
            self._last = self.answers.sample(float(self._got.t[0]), self._got.position.copy())
            return self._last

    def write(self, goals: np.ndarray) -> None:
        self._goals[:] = goals
        self._written = True

    def advance(self) -> None:
        """Post the goals and ask for the next step; when the world is still on the last one,
        this tick's step is dropped (counted in `late_steps`) and the goals wait for the next.
        A world found gone raises once; after that read() says so and this does nothing (the
        loop is in ERROR and keeps ticking)."""
        with self._lock:
            if self._failed is None:
                self._advance()

    def _advance(self) -> None:
        if self._pending and not self._collect(0.0):
            self.late_steps += 1
            return
        req = self._req
        if self._written:
            if not np.isfinite(self._goals).all():
                raise ValueError("q_goal: contains non-finite values")
            req.goals[:] = self._goals
        req.written[0] = self._written
        self._seq += 1
        req.request[0] = self._seq
        try:
            os.write(self._step_w, STEP)
        except OSError:
            self._gone()
        self._pending, self._written = True, False

    def pose(self) -> TrunkPose | None:
        return self._pose  # built once per step taken, so any thread reads a whole one

    def bus_thread_ids(self) -> dict[str, int | None]:
        """The world process's (one) thread: the tick waits on it as on a bus thread, so under
        SCHED_FIFO it gets the loop's priority and never queues behind ordinary work, as real
        servos, hardware of their own, never do."""
        proc = self._proc
        return {"world": proc.pid if proc is not None and self._failed is None else None}

    def health_into(self, temperature: np.ndarray, load: np.ndarray, shutdown: np.ndarray) -> None:
        self._check()
        got = self._got
        np.copyto(temperature, got.temperature)
        np.copyto(load, got.load)
        np.copyto(shutdown, got.shutdown)

    def health(self):
        """Per servo, canonical order, from the latest step's servo model."""
        from gait.robot import joint_name
        from hal.protocol1 import decode_error

        self._check()
        got, dead = self._got, self.answers.dead
        return tuple(ServoHealth(joint_name(j), "world", j + 1, None if dead[j] else float(got.voltage[j]),
                                 None if dead[j] else int(round(got.temperature[j])),
                                 None if dead[j] else float(got.load[j]), int(got.error[j]),
                                 decode_error(int(got.error[j])), bool(got.error[j] & got.alarm[j]),
                                 bool(dead[j]), 0, 0) for j in range(N_JOINTS))

    # --- requests, applied by the world between steps ----------------------------------------
    def torque(self, enabled: bool) -> None:
        if self._failed is not None and not enabled:
            return  # a world that is gone holds no torque
        self._call("torque", bool(enabled))

    def limit_torque(self, joint: int, fraction: float) -> bool:
        if self._failed is not None:
            return False
        return bool(self._call("limit_torque", int(joint), float(fraction)))

    def kill(self, joint: int) -> None:
        """Drill: the servo of `joint` goes limp and never answers again."""
        self._call("kill", int(joint))
        self.answers.kill(int(joint), self._got.position.copy())  # the world has not stepped since

    def revive(self, joint: int) -> bool:
        self._call("revive", int(joint))
        return self.answers.revive(int(joint))

    def lift(self, height: float) -> float:
        """Drill: a hand lifts the trunk `height` m and holds it (0: sets it down); -> N carried."""
        return float(self._call("lift", float(height)))

    def flip(self) -> bool:
        """Drill: turn the robot over where it is; -> whether it is now upside down."""
        return bool(self._call("flip"))

    def set_temperature(self, joint: int, celsius: float) -> None:
        self._call("set_temperature", int(joint), float(celsius))

    # --- the channel -------------------------------------------------------------------------
    def _call(self, *msg):
        with self._lock:
            self._check()
            if self._pending and not self._collect(self.command_timeout):
                self._fail(f"the world process did not finish a step within {self.command_timeout:g} s")
                raise WorldProcessError(self._failed)
            return self._request(msg, self.command_timeout)

    def _request(self, msg: tuple, timeout: float):
        """One request and its reply (no step pending). The world's ValueError (a drill it
        cannot do) comes back as one; a reply that does not come ends the world."""
        self._send(json.dumps(msg).encode())
        if not self._poller.poll(timeout * 1e3):
            self._fail(f"{msg[0]}: no reply from the world process within {timeout:g} s")
            raise WorldProcessError(self._failed)
        status, value = json.loads(self._recv())
        if status == "value_error":
            raise ValueError(value)
        if status != "ok":
            raise WorldProcessError(f"{msg[0]}: {value}")
        return value

    def _collect(self, timeout: float) -> bool:
        """Take the pending step's result if it comes within `timeout` s; False if not yet.
        Usually it is there: one non-blocking read."""
        done = self._done_byte()
        if done is None:
            if timeout <= 0.0 or not self._done_poll.poll(timeout * 1e3):
                return False
            done = self._done_byte()
            if done is None:
                return False
        if not done:
            self._gone()
        self._pending = False
        if done != DONE:  # the world's reason came ahead of the byte, on the channel
            what = "building the world" if self._seq == 0 else f"step {self._seq}"
            raise WorldProcessError(f"the world process failed {what}: {self._recv().decode(errors='replace')}")
        np.copyto(self._mirror, self._res_bytes)
        got = self._got
        if got.seq[0] != self._seq:
            self._fail(f"the world process answered step {got.seq[0]} for step {self._seq}")
            raise WorldProcessError(self._failed)
        x, y, z, yaw, tilt = got.pose.tolist()
        self._pose = TrunkPose(POSE_GROUND_TRUTH, x, y, z, yaw, tilt)
        self._late_reads = 0
        return True

    def _late_sample(self) -> JointSample:
        """The world has not answered this tick: the last positions, every joint not ok."""
        self._late_reads += 1
        age = np.full(N_JOINTS, self._late_reads, dtype=np.int32)
        q = self._last.position.copy() if self._last is not None else self._got.position.copy()
        return JointSample(float(self._got.t[0]), q, age, np.zeros(N_JOINTS, dtype=bool), age)

    def _done_byte(self) -> bytes | None:
        """DONE, FAILED, b"" (the world is gone) or None (not yet)."""
        try:
            return os.read(self._done_r, 1)
        except BlockingIOError:
            return None
        except OSError:
            return b""

    def _send(self, data: bytes) -> None:
        try:
            self._conn.send_bytes(data)
        except OSError:
            self._gone()

    def _recv(self) -> bytes:
        try:
            return self._conn.recv_bytes()
        except (EOFError, OSError):
            self._gone()

    def _gone(self):
        self._fail(f"the emulator world process died ({_how_it_ended(self._proc)})")
        raise WorldProcessError(self._failed)

    def _fail(self, reason: str) -> None:
        if self._failed is None:
            self._failed = reason
            self._pending = False
            if self._proc is not None and self._proc.poll() is None:
                self._proc.kill()  # a world that stopped answering is not left running

    def _check(self) -> None:
        if self._failed is not None:
            raise WorldProcessError(self._failed)


def _how_it_ended(proc) -> str:
    try:
        code = proc.wait(1.0)
    except subprocess.TimeoutExpired:
        return "it closed its channel"
    if code < 0:
        return f"killed by {signal.Signals(-code).name}"
    return f"exit status {code}"


# --- the child ---------------------------------------------------------------------------------


def _publish(res: Fields, hal, seq: int) -> None:
    """The world now, into the block's result fields; `seq` last."""
    world = hal.world
    s = world.servos
    res.t[0] = world.time
    res.position[:] = world.measured()
    hal.health_into(res.temperature, res.load, res.shutdown)
    res.voltage[:] = s.voltage
    res.error[:] = s.error
    res.alarm[:] = s.alarm_shutdown
    res.pose[:] = hal.pose()[1:]
    res.seq[0] = seq


def _failed(conn: Connection, done_w: int, exc: Exception) -> None:
    conn.send_bytes(f"{type(exc).__name__}: {exc}".encode())  # the reason first, then the byte
    os.write(done_w, FAILED)


def _serve(conn: Connection, block, step_r: int, done_w: int) -> int:
    from hal.emulator.lockstep_hal import WorldLockstepHAL
    from hal.emulator.realtime_hal import WorldRealtimeHAL, seated_world

    req = Fields(REQUEST, block)
    res = Fields(RESULT, block, req.nbytes)
    robot, sit_joints, terrain, seed, dt = conn.recv()
    try:
        hal = WorldRealtimeHAL(WorldLockstepHAL(seated_world(robot, sit_joints, terrain, seed), dt=dt))
        hal.open()
        _publish(res, hal, 0)
    except Exception as exc:
        _failed(conn, done_w, exc)
        return 1
    os.write(done_w, DONE)
    requests = {"torque": hal.torque, "limit_torque": hal.limit_torque, "kill": hal.kill,
                "revive": hal.revive, "lift": hal.lift, "flip": hal.flip,
                "set_temperature": hal.set_temperature}
    poller = select.poll()
    poller.register(step_r, select.POLLIN)
    poller.register(conn.fileno(), select.POLLIN)
    try:
        while True:
            ready = [fd for fd, _ in poller.poll()]
            if step_r in ready:  # never both pending (the daemon's side waits), but steps first
                if os.read(step_r, 1) != STEP:
                    break  # EOF: the daemon is gone
                try:
                    if req.written[0]:
                        hal.write(req.goals)
                    hal.advance()
                    _publish(res, hal, int(req.request[0]))
                except Exception as exc:
                    _failed(conn, done_w, exc)
                else:
                    os.write(done_w, DONE)
                continue
            name, *args = json.loads(conn.recv_bytes())
            if name == "close":
                hal.close()
                conn.send_bytes(json.dumps(("ok", None)).encode())
                return 0
            try:
                reply = ("ok", requests[name](*args))
            except ValueError as exc:
                reply = ("value_error", str(exc))
            except Exception as exc:
                reply = ("error", f"{type(exc).__name__}: {exc}")
            conn.send_bytes(json.dumps(reply).encode())
    except (EOFError, OSError):  # the daemon is gone
        pass
    hal.close()  # torque off, as at close
    return 0


def main(argv=None) -> int:
    """The child: argv = the fds of the channel, the block, the step pipe and the done pipe
    (WorldProcessHAL.open)."""
    conn_fd, block_fd, step_r, done_w = (int(a) for a in (argv or sys.argv[1:]))
    # The world's life follows its daemon's: a Ctrl-C or SIGTERM to the process group stops the
    # daemon, which sits the robot down on this world and then closes it (EOF ends it too).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    block = mmap.mmap(block_fd, BLOCK_SIZE)
    os.close(block_fd)
    return _serve(Connection(conn_fd), block, step_r, done_w)


if __name__ == "__main__":
    sys.exit(main())
