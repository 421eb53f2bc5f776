"""Shared fixtures. Daemon fixtures: scarabd as a subprocess on unique ipc endpoints in a tmp
dir, driven only through ZeroMQ (scarabd.ctl.Client) or the scarabctl executable, and always
killed at teardown."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

VENV_BIN = Path(sys.executable).parent

# Bytecode caching on for the run, whatever the shell says: with PYTHONDONTWRITEBYTECODE set,
# every process the suite starts (each pytest-xdist worker, every daemon and command line)
# compiles the project's modules (and pytest re-writes the asserts of every test module) from
# source again; with it, the first process to import a module writes its .pyc (__pycache__/,
# ignored by git) and the others read it. Changes nothing a test sees but its start-up time
# (measured: the README's docs test 36.6 -> 31.5 s, a worker's collection 8.6 -> 3.5 s). Set
# here, before the test modules are imported and before pytest-xdist starts its workers.
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
sys.dont_write_bytecode = False


def _world_available() -> bool:
    try:
        from hal.emulator.world import World  # noqa: F401
    except ImportError:
        return False
    return True


DAEMON_HAL = "emulator" if _world_available() else "mock"


# The longest files, longest first: seconds of one file on one worker (sum of its setup, call
# and teardown, `--durations=0`, measured on the 2-core machine under `make test`, 2026-12-21).
# Only their order is used; a file missing here runs after them, so a stale entry costs
# balance, never a test.
LONGEST_FILES = (
    "tests/lab/test_gap_withheld.py",  # 98 s (its own 2-process pool)
    "tests/lab/test_walking.py",  # 58
    "tests/scarabd/test_calibration.py",  # 56
    "tests/scarabd/test_daemon.py",  # 53
    "tests/scarabd/test_dynamixel_e2e.py",  # 48
    "tests/scarabd/test_safety.py",  # 44
    "tests/scarabd/test_recorder.py",  # 37
    "tests/test_docs_commands.py",  # 35
    "tests/lab/test_contact_benchmark.py",  # 34
    "tests/lab/test_ax12a_calibration.py",  # 34
    "tests/lab/test_soak.py",  # 33
    "tests/lab/test_experiments.py",  # 29
    "tests/lab/test_oe_walk.py",  # 29
    "tests/lab/test_bench_loop.py",  # 28
    "tests/scarabd/test_trunk_safety.py",  # 25
    "tests/hal/test_dynamixel_hal.py",  # 23
    "tests/scarabd/test_ctl.py",  # 20
    "tests/test_robot_install.py",  # 18
    "tests/hal/test_protocol_fuzz.py",  # 16
    "tests/lab/test_gap_offsets.py",  # 13 (the withheld reference: made once, by either file)
)


def pytest_collection_modifyitems(config, items):
    """The longest files first (LONGEST_FILES, in its order), then the other files with slow
    tests, then the rest. Under pytest-xdist (`--dist loadfile`, one file per worker at a time,
    handed out in this order: pyproject's `--no-loadscope-reorder` keeps xdist from re-sorting
    the files by how many tests they have) the long files start at once and the many short
    files fill in behind them, instead of one long file starting last and running alone."""
    root = config.rootpath
    rank = {name: i for i, name in enumerate(LONGEST_FILES)}
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}

    def key(item) -> tuple[int, int]:
        name = item.path.relative_to(root).as_posix() if item.path.is_relative_to(root) else ""
        if name in rank:
            return (0, rank[name])
        return (1, 0) if item.path in slow_files else (2, 0)

    items.sort(key=key)  # stable: file order kept within each group, test order within each file


class DaemonProcess:
    """A running scarabd and the ways to talk to it."""

    def __init__(self, tmp: Path, hal: str, extra: list[str]):
        self.command = f"ipc://{tmp}/command.ipc"
        self.telemetry = f"ipc://{tmp}/telemetry.ipc"
        self.hal = hal
        self.stderr_path = tmp / "scarabd.stderr"
        self._stderr = open(self.stderr_path, "wb")
        args = [str(VENV_BIN / "scarabd"), "--hal", hal, "--command-endpoint", self.command,
                "--telemetry-endpoint", self.telemetry, "--log-format", "json", *extra]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=self._stderr)
        from scarabd.ctl import Client

        self.client = Client(self.command, timeout=1.0, retries=3)

    def wait_ready(self, timeout: float = 90.0) -> None:
        from scarabd.ctl import Client, DaemonUnavailable

        probe = Client(self.command, timeout=0.2, retries=1)
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise AssertionError(f"scarabd exited with {self.proc.returncode}:\n{self.log()}")
                try:
                    probe.call("status")
                    return
                except DaemonUnavailable:
                    time.sleep(0.05)
        finally:
            probe.close()
        raise AssertionError(f"scarabd not ready after {timeout} s:\n{self.log()}")

    def call(self, cmd: str, **args) -> dict:
        return self.client.call(cmd, **args)

    def status(self) -> dict:
        return self.call("status")

    def wait_for(self, predicate, timeout: float = 60.0, what: str = "condition") -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            s = self.status()
            if predicate(s):
                return s
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}; last status: {s}")

    def stand(self) -> dict:
        self.call("stand")
        return self.wait_for(lambda s: s["robot"]["state"] == "standing", what="standing")

    def ctl(self, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
        cmd = [str(VENV_BIN / "scarabctl"), "--command-endpoint", self.command,
               "--telemetry-endpoint", self.telemetry, *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)

    def log(self) -> str:
        self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    def stop(self) -> None:
        self.client.close()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self._stderr.close()


class WalkRefresher:
    """Keeps the deadman fed from its own client (own socket, own thread) while a test
    does something else on the command socket."""

    def __init__(self, endpoint: str, vx: float = 0.0, vy: float = 0.0, yaw_rate: float = 0.0):
        from scarabd.ctl import Client

        self.client = Client(endpoint, timeout=1.0, retries=3)
        self.args = {"vx": vx, "vy": vy, "yaw_rate": yaw_rate}
        self._stop = threading.Event()
        self.errors: list[Exception] = []
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            try:
                self.client.call("walk", **self.args)
            except Exception as exc:  # reported by the test
                self.errors.append(exc)

    def __enter__(self):
        self.client.call("walk", **self.args)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)
        self.client.close()


@pytest.fixture
def start_daemon(tmp_path):
    """Factory: start_daemon(*extra_args, hal=DAEMON_HAL) -> a ready DaemonProcess."""
    started: list[DaemonProcess] = []

    def start(*extra: str, hal: str = DAEMON_HAL, ready: bool = True) -> DaemonProcess:
        d = DaemonProcess(tmp_path, hal, list(extra))
        started.append(d)
        if ready:
            d.wait_ready()
        return d

    yield start
    for d in started:
        d.stop()


@pytest.fixture
def daemon(start_daemon) -> DaemonProcess:
    return start_daemon()


@pytest.fixture
def walk_refresher():
    return WalkRefresher


def telemetry_subscriber(endpoint: str, topics=("state",)):
    import zmq

    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.linger = 0
    sub.rcvhwm = 100000
    sub.connect(endpoint)
    for t in topics:
        sub.subscribe(t.encode())
    return sub


def messages_until(sub, predicate, timeout: float = 10.0) -> list[dict]:
    """Messages from the telemetry subscriber `sub` until one satisfies `predicate` (returned
    last); AssertionError naming what came, after `timeout`."""
    import msgpack

    seen = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if sub.poll(100):
            msg = msgpack.unpackb(sub.recv_multipart()[1])
            seen.append(msg)
            if predicate(msg):
                return seen
    raise AssertionError(f"none such within {timeout} s; saw {[m.get('event', m.get('type')) for m in seen][-20:]}")


def is_safety(action: str):
    """Predicate for messages_until: the `safety` event of that action."""
    return lambda m: m.get("event") == "safety" and m.get("action") == action


@pytest.fixture
def subscribe():
    socks = []

    def make(endpoint: str, topics=("state",)):
        s = telemetry_subscriber(endpoint, topics)
        socks.append(s)
        return s

    yield make
    for s in socks:
        s.close()



def _scarab(*argv) -> int:
    """`scarab ARGV` in-process (no interpreter start-up); returns the exit status."""
    from lab.cli import toolbox

    return toolbox.main([str(a) for a in argv])


def _standing_controller(**kw):
    """A controller with the threshold estimator and ideal servos, stood up: (controller, joints)."""
    from estimator.threshold import ThresholdEstimator
    from gait.controller import Controller, RobotState
    from gait.robot import load_robot

    c = Controller(load_robot(), ThresholdEstimator(), **kw)
    q = c.sit_joints()
    c.stand()
    while c.state is not RobotState.STANDING:
        q = c.step(q).copy()
    return c, q


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


@pytest.fixture(scope="session")
def scarab():
    """scarab(*argv) -> exit status: the `scarab` tool run in-process (no interpreter start-up)."""
    return _scarab


@pytest.fixture(scope="session")
def standing_controller():
    """standing_controller(**Controller kwargs) -> (controller, joints): the threshold
    estimator on ideal servos, stood up."""
    return _standing_controller


@pytest.fixture
def error_line(capsys):
    """error_line() -> the one stderr line a user mistake got since the last call (no traceback)."""
    return lambda: _one_error_line(capsys)


@pytest.fixture(scope="session")
def withheld_reference(tmp_path_factory):
    """(reference.csv, its calibration) of the withheld gap suite (lab.gap.withheld.
    ensure_reference, calibration_for), made once per test run: both are fixed by the code alone
    (a seeded world log, a deterministic fit), so the pytest-xdist workers share them through
    the run's common temporary folder, the first one making them under a file lock and the
    others reading them. The calibration is the dict calibration_for returned, pickled."""
    import fcntl
    import os
    import pickle

    from lab.gap import withheld

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # xdist: <run>/popen-gwN
    folder = shared / "gap-withheld-reference"
    done = folder / "calibration.pickle"
    with open(shared / "gap-withheld-reference.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.is_file():
            folder.mkdir(exist_ok=True)
            withheld.ensure_reference(folder)
            part = folder / "calibration.pickle.part"
            part.write_bytes(pickle.dumps(withheld.calibration_for(folder)))
            part.replace(done)
        calibration = pickle.loads(done.read_bytes())
    return folder / "reference.csv", calibration


@pytest.fixture(scope="module")
def xl330_runs():
    """The 16 real XL-330 pendulum runs kept in tests/data/gap (torque on), as BamRuns."""
    import json

    import numpy as np

    from lab.gap.bam import BamRun

    doc = json.loads((Path(__file__).parent / "data" / "gap" / "xl330-torque-on.json").read_text())
    runs = []
    for r in doc["runs"]:
        goal = np.array(r["goal_position_1e-4rad"]) * 1e-4
        pos = np.array(r["position_1e-4rad"]) * 1e-4
        meta = {k: r[k] for k in ("kp", "trajectory", "mass", "length", "vin", "motor", "dt")}
        runs.append(BamRun(r["file"], meta, np.arange(len(pos)) * r["dt"], goal, pos, np.ones(len(pos), bool)))
    return runs


def process_report(pid: int) -> str:
    """What a process that does not stop is doing, and its children: each one's command line,
    state and signal masks (blocked / ignored / caught, hex), for a test's failure message."""
    def one(p: int, depth: int) -> list[str]:
        base = Path(f"/proc/{p}")
        try:
            status = dict(line.split(":\t", 1) for line in (base / "status").read_text().splitlines() if ":\t" in line)
            cmd = (base / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            return [f"{'  ' * depth}{p}: gone"]
        lines = [f"{'  ' * depth}{p} {status.get('State', '?').strip()} blk {status.get('SigBlk', '?').strip()} "
                 f"ign {status.get('SigIgn', '?').strip()} cgt {status.get('SigCgt', '?').strip()}: {cmd[:160]}"]
        for task in (base / "task").iterdir() if (base / "task").exists() else ():
            try:
                children = (task / "children").read_text().split()
            except OSError:
                children = []
            for c in children:
                lines += one(int(c), depth + 1)
        return lines

    return "\n".join(one(pid, 0))


def interrupt_and_wait(proc: subprocess.Popen, timeout: float = 30) -> str:
    """SIGINT to `proc`, then its stderr once it has ended; AssertionError with a process report
    (`process_report`) when it has not ended within `timeout` s."""
    import signal

    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{proc.args[:4]} did not stop on SIGINT:\n{process_report(proc.pid)}") from None
    return err


def quat_to_matrix(q):
    """The rotation matrix of a unit quaternion (x, y, z, w), written out independently of
    gait.link_frames for the tests that check it."""
    import numpy as np

    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
