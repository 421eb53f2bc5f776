"""`scarab emulate`: bus paths on stdout, served until SIGINT/SIGTERM; bad options -> one line, exit 2."""
import os
import queue
import signal
import subprocess
import sys
import threading

import pytest

from hal.dynamixel import Comm, DynamixelBus

SCARAB = [os.path.join(os.path.dirname(sys.executable), "scarab")]  # the installed entry point


def scarab(*args, timeout=60):
    return subprocess.run([*SCARAB, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args, message", [
    (["--world", "moon"], "scarab emulate: --world: unknown world 'moon'; choose one of flat, rough, steps, block"),
    (["--seed", "x"], "scarab emulate: --seed: expected an integer, got 'x'"),
    (["--faults", "drop=2"], "scarab emulate: --faults: fault 'drop=2': probability must be in [0, 1], got 2"),
    (["--faults", "missing=99"], "scarab emulate: --faults: fault spec names servo ID(s) [99] not on the served bus(es) left, right"),
    (["--bus", "right", "--faults", "missing=2"], "scarab emulate: --faults: fault spec names servo ID(s) [2] not on the served bus(es) right"),
    (["--bus", "middle"], "scarab emulate: --bus: unknown bus 'middle'; choose one of left, right, all"),
    (["--priority", "99"], "scarab emulate: --priority: expected 1-98, got 99"),
])
def test_bad_options_get_one_line_and_exit_2(args, message):
    r = scarab("emulate", *args)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [message] and r.stdout == ""


def _start(*args):
    proc = subprocess.Popen([*SCARAB, "emulate", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc


def _lines(proc, n, timeout=60.0):
    """The first n stdout lines (a thread reads: select() on a buffered pipe can miss lines)."""
    got: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [got.put(line) for line in iter(proc.stdout.readline, "")] + [got.put(None)],
                     daemon=True).start()
    lines = []
    while len(lines) < n:
        try:
            line = got.get(timeout=timeout)
        except queue.Empty:
            proc.kill()
            raise AssertionError(f"no bus paths after {timeout} s: {proc.stderr.read()}") from None
        if line is None:
            raise AssertionError(f"emulate exited with {proc.wait()}: {proc.stderr.read()}")
        lines.append(line.rstrip("\n"))
    return lines


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serves_both_buses_until_a_signal(sig):
    proc = _start("--world", "rough", "--seed", "3", "--faults", "missing=7")
    try:
        lines = _lines(proc, 2)
        names = [line.split(" ", 1)[0] for line in lines]
        paths = dict(line.split(" ", 1) for line in lines)
        assert names == ["left", "right"] and all(os.path.exists(p) for p in paths.values())
        with DynamixelBus(paths["left"], [2], packet_timeout_ms=200) as bus:
            assert bus.ping(2).comm is Comm.OK and bus.read(2, 0, 2).data == b"\x0c\x00"
        with DynamixelBus(paths["right"], [7, 9], packet_timeout_ms=200) as bus:
            assert bus.ping(9).comm is Comm.OK
            assert bus.ping(7).comm is Comm.TIMEOUT  # the fault spec reached the right bus
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_one_bus_alone():
    proc = _start("--bus", "right", "--world", "block")
    try:
        (line,) = _lines(proc, 1)
        name, path = line.split(" ", 1)
        assert name == "right"
        with DynamixelBus(path, [1], packet_timeout_ms=200) as bus:
            assert bus.ping(1).comm is Comm.OK
            assert bus.ping(2).comm is Comm.TIMEOUT  # a left servo: not on this bus
        proc.terminate()
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _fifo_allowed() -> bool:
    """Whether this process may take SCHED_FIFO (root or RLIMIT_RTPRIO), tried on a spare thread."""
    from scarabd.clock import make_realtime

    out = []
    t = threading.Thread(target=lambda: out.append(make_realtime(True, 1).fifo))
    t.start()
    t.join()
    return out[0]


@pytest.mark.parametrize("realtime", [True, False])
def test_the_emulated_servos_take_real_time_priority_when_allowed(realtime):
    """The emulator stands in for hardware: on a busy host its serving threads, SCHED_FIFO,
    answer before ordinary work runs; refused or declined, it serves as a normal process."""
    proc = _start("--world", "flat", *(() if realtime else ("--no-realtime",)))
    try:
        _lines(proc, 2)
        fifo = {tid for tid in os.listdir(f"/proc/{proc.pid}/task")
                if os.sched_getscheduler(int(tid)) == os.SCHED_FIFO}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        stderr = proc.stderr.read()
        if realtime and _fifo_allowed():
            assert len(fifo) >= 3  # both pty buses and the physics thread
        else:
            assert not fifo
            assert ("without real-time priority" in stderr) == realtime
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
