"""hal.files: a file is written whole or not at all, by the helper and by each writer of the robot
half that goes through it (scarabd.cliutil's outputs, estimator.model_store's model file, the
calibration's log and summary). A write that fails part way (the disk full, say) leaves the old
file as it was and no temporary file behind."""
from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from hal import files

OLD = "the old file, intact\n"


class DiskFull:
    """A file object that takes `budget` bytes (or characters), then fails as a full disk does."""

    def __init__(self, f, budget: int):
        self._f, self._budget = f, budget

    def write(self, data):
        if len(data) > self._budget:
            self._f.write(data[: self._budget])  # the part that made it
            self._budget = 0
            raise OSError(errno.ENOSPC, "No space left on device")
        self._budget -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()
        return False


@pytest.fixture
def disk_full(monkeypatch):
    """Every file the helper opens fails after `budget` bytes; -> set(budget)."""
    real = os.fdopen
    budget = {"n": 10}

    def fdopen(fd, *args, **kwargs):
        return DiskFull(real(fd, *args, **kwargs), budget["n"])

    monkeypatch.setattr(files.os, "fdopen", fdopen)
    return lambda n: budget.update(n=n)


def leftovers(folder: Path, name: str) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != name)


def with_umask(mask: int, fn):
    old = os.umask(mask)
    try:
        return fn()
    finally:
        os.umask(old)


# --- the helper ------------------------------------------------------------------------------------


def test_it_writes_text_and_bytes_and_replaces_the_old_file(tmp_path):
    p = tmp_path / "out.txt"
    p.write_text(OLD)
    files.write_text_atomic(p, "caf\u00e9\nline two\n")
    assert p.read_bytes() == "caf\u00e9\nline two\n".encode()  # utf-8, "\n" as written
    files.write_bytes_atomic(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01" and leftovers(tmp_path, "out.txt") == []


@pytest.mark.parametrize("budget", [0, 5, 15])
def test_a_write_failing_part_way_leaves_the_old_file_and_no_temporary_file(tmp_path, disk_full, budget):
    p = tmp_path / "out.txt"
    p.write_text(OLD)
    disk_full(budget)
    with pytest.raises(OSError, match="No space left"):
        files.write_text_atomic(p, "x" * 40)
    assert p.read_text() == OLD and leftovers(tmp_path, "out.txt") == []


def test_an_exception_in_the_block_leaves_the_old_file_and_no_temporary_file(tmp_path):
    p = tmp_path / "out.bin"
    p.write_text(OLD)
    with pytest.raises(RuntimeError):
        with files.atomic_open(p) as f:
            f.write(b"half a")
            assert leftovers(tmp_path, "out.bin") != []  # the temporary file, beside the target
            raise RuntimeError("the writer's own failure")
    assert p.read_text() == OLD and leftovers(tmp_path, "out.bin") == []


def test_a_failing_rename_leaves_no_temporary_file(tmp_path, monkeypatch):
    p = tmp_path / "out.txt"
    p.write_text(OLD)

    def no_rename(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(files.os, "replace", no_rename)
    with pytest.raises(OSError, match="cross-device"):
        files.write_text_atomic(p, "new")
    assert p.read_text() == OLD and leftovers(tmp_path, "out.txt") == []


def test_the_new_file_is_never_seen_half_written(tmp_path, monkeypatch):
    """Until the rename the target is the old file; the rename comes after the data's fsync."""
    p = tmp_path / "out.txt"
    p.write_text(OLD)
    seen = []
    real_replace = os.replace

    def replace(src, dst):
        seen.append((Path(dst).read_text(), Path(src).read_text()))
        real_replace(src, dst)

    monkeypatch.setattr(files.os, "replace", replace)
    with files.atomic_open(p, text=True) as f:
        f.write("new, ")
        assert p.read_text() == OLD
        f.write("and whole\n")
    assert seen == [(OLD, "new, and whole\n")] and p.read_text() == "new, and whole\n"


def test_the_file_and_then_its_folder_are_fsynced_before_and_after_the_rename(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append("fsync dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync file")
        real_fsync(fd)

    def replace(src, dst):
        events.append("rename")
        real_replace(src, dst)

    monkeypatch.setattr(files.os, "fsync", fsync)
    monkeypatch.setattr(files.os, "replace", replace)
    files.write_text_atomic(tmp_path / "out.txt", "data")
    assert events == ["fsync file", "rename", "fsync dir"]


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_the_permissions_are_those_open_gives_under_the_umask(tmp_path, mask):
    p = tmp_path / "out.txt"
    with_umask(mask, lambda: files.write_text_atomic(p, "data"))
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask  # not mkstemp's 0600


def test_the_temporary_file_is_created_exclusively_never_someone_elses(tmp_path, monkeypatch):
    """A name already taken (a symlink planted there, say) is never opened: another is drawn."""
    p = tmp_path / "out.txt"
    tokens = iter(["aaaaaaaa", "aaaaaaaa", "bbbbbbbb"])
    monkeypatch.setattr(files.secrets, "token_hex", lambda n: next(tokens))
    victim = tmp_path / "victim"
    victim.write_text("not yours")
    taken = files.temp_path(p)  # draws "aaaaaaaa"
    taken.symlink_to(victim)
    files.write_text_atomic(p, "data")  # draws "aaaaaaaa" (taken), then "bbbbbbbb"
    assert p.read_text() == "data" and victim.read_text() == "not yours"
    assert leftovers(tmp_path, "out.txt") == sorted([taken.name, "victim"])


def test_a_missing_folder_fails_before_anything_is_written(tmp_path):
    with pytest.raises(FileNotFoundError):
        files.write_text_atomic(tmp_path / "nowhere" / "out.txt", "data")
    assert list(tmp_path.iterdir()) == []


# --- the writers of the robot half that go through it ----------------------------------------------


def _model(path: Path) -> None:
    from estimator import model_store

    model_store.save_model(path, kind="threshold", arrays={"w": np.arange(2000.0)}, joints=("a",), history=1)


def _cli_text(path: Path) -> None:
    from scarabd.cliutil import write_json_atomic

    write_json_atomic(path, {"schema": "x/1", "values": list(range(200))})


def _air_swing_log(path: Path) -> None:
    from scarabd.calibration import LegProgram, write_air_swing_log

    n = 50
    prog = LegProgram(0, np.zeros((n, 3)), np.arange(n), np.zeros(n, bool), np.zeros(n, bool), 1,
                      np.arange(n) * 0.01, np.ones((n, 3)), np.ones((n, 3)), [(0, 10, n)])
    write_air_swing_log(path, {"period": "0.01", "source": "test"}, [prog])


def _calibration_summary(path: Path) -> None:
    from scarabd.calibration import _write_json

    _write_json(path, {"schema": "scarab-calibration/1", "levels": list(range(200))})


WRITERS = {"model_store.save_model": _model, "cliutil.write_json_atomic": _cli_text,
           "calibration.write_air_swing_log": _air_swing_log, "calibration summary": _calibration_summary}


@pytest.mark.parametrize("writer", WRITERS.values(), ids=WRITERS.keys())
def test_each_writer_writes_whole_with_the_umasks_permissions(tmp_path, writer):
    p = tmp_path / "out"
    with_umask(0o022, lambda: writer(p))
    assert p.stat().st_size > 100 and stat.S_IMODE(p.stat().st_mode) == 0o644
    assert leftovers(tmp_path, "out") == []


@pytest.mark.parametrize("writer", WRITERS.values(), ids=WRITERS.keys())
def test_each_writer_failing_part_way_leaves_the_old_file_and_no_temporary_file(tmp_path, disk_full, writer):
    p = tmp_path / "out"
    p.write_text(OLD)
    disk_full(60)
    with pytest.raises(OSError, match="No space left"):
        writer(p)
    assert p.read_text() == OLD and leftovers(tmp_path, "out") == []
