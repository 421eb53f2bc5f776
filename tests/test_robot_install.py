"""The robot's install: `pip install .` without the lab extra, as on the robot's own computer.

The daemon then starts on the mirror mock, stands and sits through scarabctl with MuJoCo,
matplotlib, scikit-learn and scipy absent; the lab's `scarab` says in one line what it lacks.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAB_ONLY = ("mujoco", "matplotlib", "sklearn", "scipy")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def robot_venv(tmp_path_factory) -> Path:
    venv = tmp_path_factory.mktemp("robot") / "venv"
    # A bare venv (no site packages of ours), without a pip of its own: the test venv's pip
    # installs into it (`pip --python`), which saves seeding a pip (ensurepip) per run.
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    # The pinned set, as `make` installs it; a non-editable install from a copy of the source,
    # so nothing of the checkout's lab extra can leak in. --no-compile: only the modules the
    # tests import are compiled (when imported), not every installed file (most of numpy).
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--quiet",
                        "--no-compile", str(REPO), "-c", str(REPO / "constraints.txt")],
                       capture_output=True, text=True, timeout=600, cwd=venv.parent)
    assert r.returncode == 0, r.stderr[-3000:]
    return venv


def _run(venv: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([str(venv / "bin" / args[0]), *args[1:]], capture_output=True, text=True,
                          timeout=timeout, cwd=venv.parent)


def test_the_robot_install_has_no_lab_libraries(robot_venv):
    probe = "import importlib.util as u; print(' '.join(m for m in %r if u.find_spec(m)))" % (LAB_ONLY,)
    r = _run(robot_venv, "python", "-c", probe)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == []


def test_the_lab_tool_names_the_missing_extra_in_one_line(robot_venv):
    r = _run(robot_venv, "scarab", "walk", "--distance", "0.1")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "lab extra" in lines[0] and "[sim]" in lines[0], r.stderr


def test_the_view_names_its_extra_in_one_line_and_recordings_need_no_foxglove(robot_venv, tmp_path):
    r = _run(robot_venv, "scarabctl", "--telemetry-endpoint", f"ipc://{tmp_path}/none.ipc", "view")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "view extra" in lines[0] and "[view]" in lines[0], r.stderr
    probe = ("import importlib.util as u, scarabd.recorder, scarabd.foxglove_frames, gait.urdf\n"
             "from scarabd.layouts import LAYOUT_PATH\n"
             "print(u.find_spec('foxglove') is None, LAYOUT_PATH.is_file())")
    r = _run(robot_venv, "python", "-c", probe)
    assert r.returncode == 0 and r.stdout.split() == ["True", "True"], r.stderr


def test_the_daemon_stands_and_sits_on_the_mock_without_mujoco(robot_venv, tmp_path):
    command, telemetry = f"ipc://{tmp_path}/c.ipc", f"ipc://{tmp_path}/t.ipc"
    ends = ["--command-endpoint", command, "--telemetry-endpoint", telemetry]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    daemon = subprocess.Popen([str(robot_venv / "bin" / "scarabd"), "--hal", "mock", *ends],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path, env=env)
    try:
        deadline = time.monotonic() + 60
        while _run(robot_venv, "scarabctl", *ends, "--timeout", "0.3", "--retries", "1", "status").returncode != 0:
            assert daemon.poll() is None, daemon.stderr.read().decode(errors="replace")
            assert time.monotonic() < deadline, "scarabd on the mock never answered"
            time.sleep(0.2)

        def state() -> str:
            r = _run(robot_venv, "scarabctl", *ends, "status", "--json")
            assert r.returncode == 0, r.stderr
            return json.loads(r.stdout)["robot"]["state"]

        def wait_state(want: str) -> None:
            deadline = time.monotonic() + 30
            while (s := state()) != want:
                assert time.monotonic() < deadline, f"never {want}: {s}"
                time.sleep(0.1)

        assert _run(robot_venv, "scarabctl", *ends, "stand").returncode == 0
        wait_state("standing")
        assert _run(robot_venv, "scarabctl", *ends, "sit").returncode == 0
        wait_state("sitting")
        assert _run(robot_venv, "scarabctl", *ends, "shutdown").returncode == 0
        assert daemon.wait(30) == 0
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait(10)
