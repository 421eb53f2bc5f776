"""Telemetry recording: MCAP written by the recorder, read back by `scarab log export`.

First the pure parts and synthetic files (gaps, truncation, damage), then the recorder against a
running daemon while it walks, and a recorder killed with SIGKILL mid-run."""
from __future__ import annotations

import json
import math
import signal
import subprocess
import time

import msgpack
import numpy as np
import pytest

from lab.logio import read_log
from gait.robot import LEG_NAMES
from lab.mcap_export import compact_tick, export_log, read_recording, ticks_to_rows
from scarabd.recorder import McapRecording, TickSequence
from scarabd.telemetry import json_safe

from conftest import VENV_BIN, interrupt_and_wait


def _tick(k: int, t0: float = 0.0) -> dict:
    """A tick message shaped like scarabd.telemetry.tick_message (the fields the export reads)."""
    legs = {name: {"goal": [0.01 * i, 0.5, -0.2 + 1e-4 * k], "measured": [0.01 * i, 0.49, -0.2],
                   "contact": False, "state": "stance"} for i, name in enumerate(LEG_NAMES)}
    return {"schema": "scarab-telemetry/1", "type": "tick", "t": t0 + 0.01 * k, "tick": k, "legs": legs,
            "loop": {"late_us": float("nan")}}


def _scarab(*args):
    return subprocess.run([str(VENV_BIN / "scarab"), *args], capture_output=True, text=True, timeout=60)


def _scarab_here(capsys, *args):
    """The toolbox in this process (no interpreter start-up): (status, stdout, stderr)."""
    from lab.cli.toolbox import main

    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


# --- pure parts --------------------------------------------------------------------------------


def test_tick_sequence_counts_holes_not_restarts_or_repeats():
    seq = TickSequence()
    holes = [seq.see(k) for k in (5, 6, 9, 9, 10, 14, 3, 4)]
    assert holes == [0, 0, 2, 0, 0, 3, 0, 0]
    assert seq.gaps == [(6, 2), (10, 3)] and seq.missing == 5
    assert (seq.restarts, seq.repeats, seq.first) == (1, 1, 5)


def test_rows_are_one_per_leg_per_tick_and_gaps_are_reported():
    ticks = [_tick(k) for k in (100, 101, 102, 105, 106)]
    ticks.insert(2, _tick(101))  # a duplicate is not a second row
    broken = _tick(107)
    broken["legs"]["RR"]["measured"] = [0.0, None, 0.0]  # a non-finite value, recorded as null
    tr = ticks_to_rows([compact_tick(m) for m in ticks + [broken, _tick(108)]])
    rows = list(tr.rows())
    assert len(rows) == len(tr) == 6 * 6 and [r[1] for r in rows[:6]] == list(LEG_NAMES)
    assert tr.gaps == [(102, 2), (106, 1)] and tr.missing == 3 and tr.unusable == [107]
    assert rows[0][0] == 0.0 and rows[-1][0] == pytest.approx(0.08)
    assert list(rows[-1][2]) == pytest.approx([0.05, 0.5, -0.2 + 0.0108]) and list(rows[-1][3]) == [0.05, 0.49, -0.2]


def test_non_finite_telemetry_becomes_json_null():
    assert json.loads(json.dumps(json_safe({"a": float("nan"), "b": [float("inf"), 1.5], "c": b"\x01"}))) == \
        {"a": None, "b": [None, 1.5], "c": "01"}


# --- synthetic MCAP files ---------------------------------------------------------------------------


def _write(path, ticks_per_chunk=50, chunks=4, hole_at=None, finish=True):
    rec = McapRecording(path, ("tick", "status"), flush_interval=1e9)
    rec.add("status", {"type": "status", "t": 0.0, "hal": "mock"})
    k = 1000
    for _ in range(chunks):
        for _ in range(ticks_per_chunk):
            k += 1
            if k == hole_at:
                continue
            rec.add("tick", _tick(k), k)
        rec.flush()
    if finish:
        rec.finish({"ticks": "n/a"})
    return rec


def test_the_file_is_json_with_json_schemas_and_the_recorder_notes_its_gaps(tmp_path):
    from mcap.reader import make_reader

    from scarabd.recorder import TelemetryRecorder

    rec = TelemetryRecorder(McapRecording(tmp_path / "r.mcap", ("tick", "event")))
    for k in (10, 11, 14, 15):
        rec.handle("tick", _tick(k))
    rec.handle("event", {"type": "event", "t": 0.2, "event": "exit"})
    rec.handle("status", {"type": "status"})  # not a recorded topic: ignored
    assert rec.daemon_exited
    rec.finish({"stopped_by": "test"})

    with open(tmp_path / "r.mcap", "rb") as f:  # the official reader, through the summary
        reader = make_reader(f)
        summary = reader.get_summary()
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == {"/scarab/tick", "/scarab/event", "/scarab/recorder"}
        for c in by_topic.values():  # what Foxglove and PlotJuggler need to decode the messages
            schema = summary.schemas[c.schema_id]
            assert c.message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        ticks = [(m.log_time, m.sequence, json.loads(m.data)) for _, _, m in reader.iter_messages(["/scarab/tick"])]
        assert [s for _, s, _ in ticks] == [10, 11, 14, 15] and ticks[0][0] == 100_000_000  # t = 0.1 s
        assert ticks[0][2]["loop"]["late_us"] is None  # NaN in the telemetry, null in JSON
        notes = [json.loads(m.data) for _, _, m in reader.iter_messages(["/scarab/recorder"])]
        assert [n["type"] for n in notes] == ["start", "gap", "stop"]
        assert (notes[1]["after_tick"], notes[1]["missing"]) == (11, 2)
        meta = next(reader.iter_metadata()).metadata
    assert (meta["missing_ticks"], meta["gaps"], meta["first_tick"], meta["stopped_by"]) == ("2", "1", "10", "test")


def test_a_complete_recording_exports_every_tick_with_a_header_saying_where_from(tmp_path, capsys):
    _write(tmp_path / "r.mcap")
    code, out, err = _scarab_here(capsys, "log", "export", str(tmp_path / "r.mcap"), "--csv", str(tmp_path / "r.csv"))
    assert code == 0 and err == "" and "1200 rows, 200 ticks" in out, err
    log = read_log(tmp_path / "r.csv")
    assert len(log) == 6 * 200 and log.contact is None and log.joints == ("coxa", "femur", "tibia")
    assert log.meta["mcap"] == "complete" and log.meta["missing_ticks"] == "0" and log.meta["hal"] == "mock"
    assert "recording r.mcap" in log.meta["source"] and "not ground truth" in log.meta["contact_column"]
    assert len(log.select_leg("LF").segments()) == 1  # no hole anywhere
    assert float(log.meta["t0"]) == pytest.approx(10.01) and log.t[0] == 0.0
    odd = tmp_path / "my walk=1.mcap"  # a file name the key=value header cannot hold as it is
    odd.write_bytes((tmp_path / "r.mcap").read_bytes())
    code, _, err = _scarab_here(capsys, "log", "export", str(odd), "--csv", str(tmp_path / "odd.csv"))
    assert code == 0 and "my_walk_1.mcap" in read_log(tmp_path / "odd.csv").meta["source"], err


def test_a_hole_in_the_ticks_is_a_warning_and_in_the_header(tmp_path, capsys):
    _write(tmp_path / "r.mcap", hole_at=1077)
    code, _, err = _scarab_here(capsys, "log", "export", str(tmp_path / "r.mcap"), "--csv", str(tmp_path / "r.csv"))
    assert code == 0 and "warning" in err and "1 ticks missing" in err
    log = read_log(tmp_path / "r.csv")
    assert log.meta["gap_list"] == "1076+1" and log.meta["missing_ticks"] == "1"
    assert len(log.select_leg("RM").segments()) == 2  # the reader sees the hole in t as well


@pytest.mark.parametrize("cut", [0.999, 0.7, 0.4])
def test_a_truncated_file_reads_up_to_its_last_complete_chunk(tmp_path, cut):
    path = tmp_path / "r.mcap"
    _write(path, finish=False)  # what a killed recorder leaves: no summary, no footer
    data = path.read_bytes()
    full = read_recording(path)
    assert full.chunks == 4 and len(full.ticks) == 200 and full.problem == "truncated"
    path.write_bytes(data[: int(len(data) * cut)])
    part = read_recording(path)
    assert part.problem == "truncated" and 1 <= part.chunks <= 4
    assert len(part.ticks) == 50 * part.chunks  # whole chunks only
    result = export_log(path, tmp_path / "r.csv")
    assert result.rows == 6 * 50 * part.chunks and result.tick_rows.missing == 0
    assert f"read up to chunk {part.chunks}" in result.warnings[0]


def test_a_damaged_chunk_ends_the_readable_part(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "r.mcap"
    _write(path)
    with open(path, "rb") as f:
        third = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[2]
    data = bytearray(path.read_bytes())
    mid = third.chunk_start_offset + third.chunk_length // 2
    data[mid : mid + 16] = bytes(16)  # zeros inside the third chunk's compressed messages
    path.write_bytes(bytes(data))
    rec = read_recording(path)
    assert rec.problem.startswith("damaged") and rec.chunks == 2 and len(rec.ticks) == 100
    result = export_log(path, tmp_path / "r.csv")
    assert result.rows == 6 * 100 and "read up to chunk 2" in result.warnings[0]


def test_garbage_and_empty_files_are_one_line_and_exit_2_without_output(tmp_path, capsys):
    rng = np.random.default_rng(0)
    (tmp_path / "g.mcap").write_bytes(rng.bytes(5000))
    (tmp_path / "e.mcap").write_bytes(b"")
    (tmp_path / "magic.mcap").write_bytes(b"\x89MCAP0\r\n" + rng.bytes(5000))
    rec = McapRecording(tmp_path / "s.mcap", ("status",))
    rec.add("status", {"type": "status", "t": 1.0})
    rec.finish({})
    for name, words in (("g", "not an MCAP file"), ("e", "not an MCAP file"), ("magic", "not a readable"),
                        ("s", "no /scarab/tick messages"), ("none", "cannot read")):
        out = tmp_path / f"{name}.csv"
        code, _, err = _scarab_here(capsys, "log", "export", str(tmp_path / f"{name}.mcap"), "--csv", str(out))
        assert code == 2 and err.count("\n") == 1 and words in err, (name, err)
        assert not out.exists() and not list(tmp_path.glob(f".{name}.csv.*"))
    r = _scarab("log", "export", str(tmp_path / "g.mcap"), "--csv", str(tmp_path / "g.csv"))  # the real CLI
    assert r.returncode == 2 and r.stderr == f"scarab log: {tmp_path / 'g.mcap'}: not an MCAP file\n"


# --- the Foxglove channels ---------------------------------------------------------------------------------

FOXGLOVE_SCHEMAS = {"/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate",
                    "/pose": "foxglove.PoseInFrame", "/joints": "scarab.Joints",
                    "/robot_description": "std_msgs/String"}


def _walking_tick(k: int) -> dict:
    """_tick with what a walking daemon's tick has besides: pose, estimator, estimates."""
    msg = _tick(k)
    for i, leg in enumerate(msg["legs"].values()):
        leg.update(state="stance" if i % 2 else "swing_down", contact=i == 2, expected=[0.0, 0.5, -0.2],
                   error=[0.0, -0.01, 0.0])
    msg["pose"] = {"source": "simulator_ground_truth", "position": [0.001 * k, 0.0, 0.09], "yaw": 0.1, "tilt": 0.0}
    msg["estimator"] = {"name": "oe", "active": {n: "oe" for n in LEG_NAMES}, "fallback": {n: None for n in LEG_NAMES}}
    return msg


def test_the_foxglove_channels_are_written_in_the_well_known_schemas_and_a_bad_tick_is_counted(tmp_path):
    import io

    from mcap.reader import make_reader

    from gait.link_frames import link_names
    from gait.robot import load_robot
    from scarabd.foxglove_frames import JSON_SCHEMAS
    from scarabd.recorder import FoxgloveChannels, TelemetryRecorder

    fox = FoxgloveChannels.load()
    out = io.StringIO()
    rec = TelemetryRecorder(McapRecording(tmp_path / "r.mcap", ("tick", "event"), foxglove=fox), foxglove=fox, out=out)
    for k in range(10, 20):
        rec.handle("tick", _walking_tick(k))
    rec.handle("tick", {"type": "tick", "t": 0.2, "tick": 20, "legs": "garbage"})  # recorded, not in /tf
    rec.handle("tick", {"type": "tick", "t": 0.21, "tick": 21})
    rec.handle("tick", {**_walking_tick(22), "a_key_from_the_future": [1, 2]})  # fine: unknown keys are ignored
    line = rec.finish({"stopped_by": "test"})
    assert out.getvalue().count("\n") == 1 and "tick 20 not written to the Foxglove channels" in out.getvalue()
    assert "legs: expected a map" in out.getvalue() and "2 ticks not in the Foxglove channels" in line

    names = list(link_names(load_robot()))
    with open(tmp_path / "r.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        by_topic = {c.topic: c for c in summary.channels.values()}
        for topic, name in FOXGLOVE_SCHEMAS.items():
            schema = summary.schemas[by_topic[topic].schema_id]
            assert (schema.name, schema.encoding, by_topic[topic].message_encoding) == (name, "jsonschema", "json")
            assert json.loads(schema.data) == JSON_SCHEMAS[name]
        counts = summary.statistics.channel_message_counts
        assert counts[by_topic["/scarab/tick"].id] == 13 and counts[by_topic["/tf"].id] == 11
        assert counts[by_topic["/robot_description"].id] == 1
        tf = [(m.log_time, m.sequence, json.loads(m.data)) for _, _, m in reader.iter_messages(["/tf"])]
        assert [s for _, s, _ in tf] == [*range(10, 20), 22]
        for log_time, _, msg in tf:  # the message's time is its log time, the tick's t
            assert [t["child_frame_id"] for t in msg["transforms"]] == names
            stamp = msg["transforms"][0]["timestamp"]
            assert stamp["sec"] * 10**9 + stamp["nsec"] == log_time
        assert tf[0][0] == 100_000_000
        (_, _, first), = reader.iter_messages(["/robot_description"])
        assert first.log_time == 100_000_000 and "<robot" in json.loads(first.data)["data"]
        meta = next(reader.iter_metadata()).metadata
    assert meta["foxglove_skipped"] == "2"


# --- the recorder process against the daemon ----------------------------------------------------------


def _recorder(daemon, path, *extra):
    return subprocess.Popen([str(VENV_BIN / "python"), "-m", "scarabd.recorder", "--telemetry", daemon.telemetry,
                             "--mcap", str(path), *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_recording(proc):
    """Until the recorder says it records (it has its first message and the file is open)."""
    line = proc.stderr.readline()
    assert "recording" in line, line + proc.stderr.read()


def _stop_ctl(ctl) -> None:
    """After a failed assert: stop scarabctl and, through its SIGINT, the recorder it spawned
    (killing scarabctl alone would leave the recorder running, writing to a deleted tmp dir)."""
    if ctl.poll() is None:
        ctl.send_signal(signal.SIGINT)
        try:
            ctl.wait(30)
        except subprocess.TimeoutExpired:
            ctl.kill()
            ctl.wait(10)


def _sniff(sub, until: float) -> set[int]:
    seen = set()
    while time.monotonic() < until:
        if sub.poll(50):
            seen.add(msgpack.unpackb(sub.recv_multipart()[1])["tick"])
    return seen


def test_a_recording_made_during_a_walk_exports_with_every_tick(daemon, subscribe, walk_refresher, tmp_path):
    lim = daemon.stand()["limits"]
    mcap, csv = tmp_path / "walk.mcap", tmp_path / "walk.csv"
    # Through scarabctl: it spawns the recorder, and passes our SIGINT on to it.
    ctl = subprocess.Popen([str(VENV_BIN / "scarabctl"), "--telemetry-endpoint", daemon.telemetry,
                            "record", "--mcap", str(mcap)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_recording(ctl)
        sniffer = subscribe(daemon.telemetry, ("tick",))  # an independent witness of what was published
        with walk_refresher(daemon.command, vx=lim["vx"]) as walker:
            published = _sniff(sniffer, time.monotonic() + 3.0)
            assert daemon.status()["robot"]["state"] == "walking"
        assert not walker.errors
        err = interrupt_and_wait(ctl)
    finally:
        _stop_ctl(ctl)
    assert ctl.returncode == 0, err
    assert "stopped by SIGINT" in err

    rec = read_recording(mcap)
    assert rec.complete and rec.problem is None and rec.counts["/scarab/status"] >= 2
    meta = rec.metadata["scarab-recording"]
    recorded = [m.tick for m in rec.ticks]
    first, last = recorded[0], recorded[-1]
    assert last - first > 300
    # Every tick is in the recording. The daemon publishes each one (its mailbox keeps a backlog
    # for a publisher that falls behind); only one more than 64 ticks behind would overwrite some,
    # and it counts them: the recording must then count the same holes, never hide them.
    holes = set(range(first, last + 1)) - set(recorded)
    assert {k for k in published if first <= k <= last} <= set(recorded)
    overwritten = daemon.status()["counters"]["telemetry_overwritten"]
    assert int(meta["missing_ticks"]) == len(holes)
    assert not holes or overwritten > 0, f"{len(holes)} ticks missing with none overwritten"
    print(f"recorded ticks {first}..{last}: {len(holes)} missing, {overwritten} overwritten, hal {rec.hal}")

    r = _scarab("log", "export", str(mcap), "--csv", str(csv))
    assert r.returncode == 0, r.stderr
    assert ("ticks missing" in r.stderr) == bool(holes)
    log = read_log(csv)
    assert len(log) == 6 * len(set(recorded)) and log.legs() == LEG_NAMES
    assert log.meta["first_tick"] == str(first) and log.meta["last_tick"] == str(last)
    assert log.meta["missing_ticks"] == str(len(holes)) and log.meta["mcap"] == "complete"
    lf = log.select_leg("LF")
    dt = np.diff(lf.t)
    assert np.all(dt > 0) and np.median(dt) == pytest.approx(0.01, abs=1e-3)
    assert np.all(np.abs(log.set) < math.radians(150)) and np.all(np.abs(log.meas) < math.radians(150))
    assert lf.set[:, 0].std() > 0.01  # the coxa swings: it walked
    assert np.median(np.abs(log.meas - log.set)) < 0.05  # measured follows the goals


def test_a_recorder_killed_mid_run_leaves_a_file_that_reads_to_its_last_chunk(daemon, tmp_path):
    mcap, csv = tmp_path / "killed.mcap", tmp_path / "killed.csv"
    proc = _recorder(daemon, mcap, "--flush-interval", "0.25")
    _wait_recording(proc)
    time.sleep(1.6)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    # read once the recorder is dead: the daemon ticks on between a status reply and the signal
    tick_after_kill = daemon.status()["loop"]["ticks"]
    rec = read_recording(mcap)
    assert not rec.complete and rec.problem == "truncated" and rec.chunks >= 3
    ticks = [m.tick for m in rec.ticks]
    assert len(ticks) > 100 and ticks[-1] < tick_after_kill
    # every tick up to the last complete chunk, none missing (how far the recorder trailed the
    # daemon when killed depends on the machine's load, so it is not asserted)
    assert ticks == list(range(ticks[0], ticks[-1] + 1))

    r = _scarab("log", "export", str(mcap), "--csv", str(csv))
    assert r.returncode == 0 and f"read up to chunk {rec.chunks}" in r.stderr, r.stderr
    log = read_log(csv)
    assert len(log) == 6 * len(set(ticks)) and log.meta["mcap"] == f"truncated_read_to_chunk_{rec.chunks}"


def test_recorder_refuses_to_overwrite_and_says_when_there_is_no_daemon(tmp_path):
    (tmp_path / "old.mcap").write_bytes(b"precious")
    r = subprocess.run([str(VENV_BIN / "scarabctl"), "--telemetry-endpoint", f"ipc://{tmp_path}/none.ipc",
                        "record", "--mcap", str(tmp_path / "old.mcap")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "exists" in r.stderr
    r = subprocess.run([str(VENV_BIN / "scarabctl"), "--telemetry-endpoint", f"ipc://{tmp_path}/none.ipc",
                        "record", "--mcap", str(tmp_path / "old.mcap"), "--force"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 1 and "not running" in r.stderr  # --force replaces only a file it can refill
    assert (tmp_path / "old.mcap").read_bytes() == b"precious"
    r = subprocess.run([str(VENV_BIN / "scarabctl"), "--telemetry-endpoint", f"ipc://{tmp_path}/none.ipc",
                        "record", "--mcap", str(tmp_path / "new.mcap")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "not running" in r.stderr
    assert not (tmp_path / "new.mcap").exists()


@pytest.mark.slow
def test_a_10_s_walk_recorded_holds_every_links_transform_at_100_hz(daemon, walk_refresher, tmp_path):
    """The issue's proof: scarabctl record --mcap writes Foxglove's schemas beside the telemetry,
    and /tf holds every link's transform for >= 95 % of the ticks of a 10 s walk (1000 ticks,
    however long a loaded host takes to run them), each at its tick's time. The recording ends
    with the daemon's exit, after every message before it: its end is the daemon's last tick,
    not wherever a recorder behind the telemetry is when a timer runs out. (What the recorder
    keeps up with, in wall time, is a benchmark's business.)"""
    from mcap.reader import make_reader

    from gait.link_frames import link_names
    from gait.robot import load_robot

    lim = daemon.stand()["limits"]
    mcap = tmp_path / "walk.mcap"
    rec = subprocess.Popen([str(VENV_BIN / "scarabctl"), "--telemetry-endpoint", daemon.telemetry, "record",
                            "--mcap", str(mcap)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        with walk_refresher(daemon.command, vx=lim["vx"]) as walker:
            started = rec.stderr.readline()  # written once the first message is in
            first = daemon.status()["loop"]["ticks"]
            daemon.wait_for(lambda s: s["robot"]["state"] == "walking" and s["loop"]["ticks"] >= first + 1000,
                            timeout=300, what="1000 ticks of walking")
        assert not walker.errors
        daemon.proc.send_signal(signal.SIGTERM)  # sits down, then the exit event ends the recording
        _, err = rec.communicate(timeout=120)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0 and "stopped by daemon_exit" in err, started + err
    assert "and the Foxglove channels" in started

    names = list(link_names(load_robot()))
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        by_topic = {c.topic: c for c in summary.channels.values()}
        for topic, name in FOXGLOVE_SCHEMAS.items():
            schema = summary.schemas[by_topic[topic].schema_id]
            assert (schema.name, schema.encoding, by_topic[topic].message_encoding) == (name, "jsonschema", "json")
        ticks = [m.sequence for _, _, m in reader.iter_messages(["/scarab/tick"])]
        tick_times = [round(json.loads(m.data)["t"] * 1e9) for _, _, m in reader.iter_messages(["/scarab/tick"])]
        tf = [(m.log_time, m.sequence, json.loads(m.data)) for _, _, m in reader.iter_messages(["/tf"])]
        scenes = sum(1 for _ in reader.iter_messages(["/scene"]))
    span = ticks[-1] - ticks[0] + 1
    assert span >= 1000  # the walk's 10 s, to the daemon's last tick
    assert len({s for _, s, _ in tf}) >= 0.95 * span and [s for _, s, _ in tf] == ticks
    for _, _, msg in tf:
        assert [t["child_frame_id"] for t in msg["transforms"]] == names
    # each /tf at its tick's time (the daemon's clock), not at the recorder's
    assert [t for t, _, _ in tf] == tick_times
    rate = (len(tf) - 1) / ((tf[-1][0] - tf[0][0]) / 1e9)
    size = mcap.stat().st_size
    print(f"{len(tf)} /tf messages over {span} ticks ({rate:.1f} Hz), {scenes} scene updates, "
          f"{size / 1e6:.2f} MB = {size / 1e6 * 6000 / span:.1f} MB/min")


def test_a_reader_slower_than_the_telemetry_still_gets_back_to_its_stop_flag():
    """A busy host can make the recorder (or the view) slower than the ticks: its drain of the
    queue ends after a bounded number of messages, so a SIGINT is seen, never drained past."""
    from scarabd.recorder import DRAIN_LIMIT, receive_all

    class EndlessQueue:  # a subscription that always has another message
        def recv_multipart(self, flags=0):
            return [b"tick", msgpack.packb({"schema": "scarab-telemetry/1", "type": "tick", "tick": 1})]

    handled = []
    receive_all(EndlessQueue(), lambda topic, body: handled.append(topic), lambda: None)
    assert len(handled) == DRAIN_LIMIT


def test_scarabctl_record_started_as_a_background_job_still_stops_on_sigint(daemon, tmp_path):
    """A shell starts a background job with SIGINT ignored, and children inherit that; scarabctl
    sets its own SIGINT handling, so `kill -INT` still ends the recording it runs."""
    ignore_sigint = lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)  # noqa: E731 (as `cmd &` in sh)
    ctl = subprocess.Popen([str(VENV_BIN / "scarabctl"), "--telemetry-endpoint", daemon.telemetry,
                            "record", "--mcap", str(tmp_path / "bg.mcap")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=ignore_sigint)
    try:
        _wait_recording(ctl)
        err = interrupt_and_wait(ctl)
    finally:
        _stop_ctl(ctl)
    assert ctl.returncode == 0 and "stopped by SIGINT" in err, err
