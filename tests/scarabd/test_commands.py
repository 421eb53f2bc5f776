"""The pure command protocol, the endpoint policy and the config validation (no sockets)."""
from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scarabd import commands as proto
from scarabd.commands import Code, CommandError, Limits, ReplyCache, Rules
from scarabd.config import ConfigError, DaemonConfig, load_config, parse_config
from scarabd.endpoints import EndpointError, check_endpoint, is_local


def _check_estimator(name):
    if name not in ("threshold", "dynamic"):
        raise ValueError(f"unknown estimator {name!r}")


RULES = Rules(Limits(0.02, 0.02, 0.08), ("tripod", "wave", "pentapod"), ("adaptive", "regular"), _check_estimator)


def parse(msg):
    return proto.parse_request(msgpack.packb(msg), RULES)


def req(cmd="walk", **fields):
    return {"schema": proto.SCHEMA, "client": "c1", "seq": 1, "cmd": cmd, "args": {}, **fields}


def code_of(msg) -> str:
    with pytest.raises(CommandError) as exc:
        parse(msg) if isinstance(msg, dict) else proto.parse_request(msg, RULES)
    assert exc.value.message
    return exc.value.code


def test_a_valid_walk_has_defaults_and_floats():
    r = parse(req("walk", args={"vx": 0.01, "yaw_rate": -0.05}))
    assert (r.client, r.seq, r.cmd) == ("c1", 1, "walk")
    assert r.args == {"vx": 0.01, "vy": 0.0, "yaw_rate": -0.05}
    assert isinstance(parse(req("walk", args={"vx": 0})).args["vx"], float)
    assert parse(req("stand", args=None)).args == {}
    assert parse(req("gait", args={"name": "wave"})).args == {"name": "wave"}


@pytest.mark.parametrize(
    "msg, code",
    [
        (b"\xc1", Code.BAD_FRAME),  # never-used msgpack byte
        (msgpack.packb(req()) + b"\x00", Code.BAD_FRAME),  # trailing data
        (b"\x00" * (proto.MAX_REQUEST_BYTES + 1), Code.BAD_FRAME),
        (msgpack.packb([1, 2]), Code.BAD_REQUEST),
        (msgpack.packb({1: 2}), Code.BAD_FRAME),  # non-string map key
        (req(schema="scarab-cmd/2"), Code.BAD_REQUEST),
        (req(seq=-1), Code.BAD_REQUEST),
        (req(seq=True), Code.BAD_REQUEST),
        (req(seq=1.0), Code.BAD_REQUEST),
        (req(client=""), Code.BAD_REQUEST),
        (req(client="x" * 65), Code.BAD_REQUEST),
        (req(client=b"c1"), Code.BAD_REQUEST),
        (req(cmd=3), Code.BAD_REQUEST),
        (req(cmd="fly"), Code.UNKNOWN_COMMAND),
        (req(args=[0.1]), Code.BAD_ARGS),
        (req("walk", args={"vz": 0.1}), Code.BAD_ARGS),
        (req("walk", args={"vx": "fast"}), Code.BAD_ARGS),
        (req("walk", args={"vx": True}), Code.BAD_ARGS),
        (req("walk", args={"vx": math.nan}), Code.BAD_ARGS),
        (req("walk", args={"vx": math.inf}), Code.BAD_ARGS),
        (req("walk", args={"vx": 0.03}), Code.OUT_OF_RANGE),
        (req("walk", args={"yaw_rate": -0.1}), Code.OUT_OF_RANGE),
        (req("stand", args={"now": True}), Code.BAD_ARGS),
        (req("gait"), Code.BAD_ARGS),
        (req("gait", args={"name": "gallop"}), Code.BAD_ARGS),
        (req("mode", args={"name": 1}), Code.BAD_ARGS),
        (req("estimator", args={"name": "crystal-ball"}), Code.BAD_ARGS),
    ],
)
def test_every_malformed_request_has_a_structured_error(msg, code):
    assert code_of(msg if isinstance(msg, dict) else msg) == code


def test_the_error_carries_the_seq_when_it_was_readable():
    with pytest.raises(CommandError) as exc:
        parse(req(cmd="fly", seq=42))
    assert exc.value.seq == 42
    reply = proto.error_reply(42, exc.value.code, exc.value.message)
    assert reply == {"schema": proto.SCHEMA, "seq": 42, "ok": False,
                     "error": {"code": "unknown_command", "message": exc.value.message}}


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_only_ever_raise_command_error(data):
    try:
        proto.parse_request(data, RULES)
    except CommandError as exc:
        assert exc.code in (Code.BAD_FRAME, Code.BAD_REQUEST, Code.UNKNOWN_COMMAND, Code.BAD_ARGS, Code.OUT_OF_RANGE)


_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=10),
              st.binary(max_size=10)),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=3), max_leaves=10)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["schema", "client", "seq", "cmd", "args", "extra"]), _values))
def test_arbitrary_maps_only_ever_raise_command_error(msg):
    try:
        data = msgpack.packb(msg)
    except (ValueError, UnicodeEncodeError):  # e.g. a lone surrogate: not sendable anyway
        return
    try:
        proto.parse_request(data, RULES)
    except CommandError:
        pass


def test_envelopes_of_req_and_dealer_and_bad_shapes():
    assert proto.split_envelope([b"id", b"", b"p"]) == ([b"id", b""], b"p")
    assert proto.split_envelope([b"id", b"p"]) == ([b"id"], b"p")
    for frames in ([b"id"], [b"id", b""], [b"id", b"", b""], [b"id", b"", b"a", b"b"], [b"id", b"a", b"b"]):
        with pytest.raises(CommandError) as exc:
            proto.split_envelope(frames)
        assert exc.value.code == Code.BAD_FRAME
    assert proto.error_envelope([b"id", b"", b"a", b"b"]) == [b"id", b""]
    assert proto.error_envelope([b"id", b"a", b"b"]) == [b"id"]


def test_reply_cache_answers_a_retry_and_forgets_old_clients():
    cache = ReplyCache(max_clients=2)
    cache.put("a", 1, b"r1")
    assert cache.get("a", 1) == b"r1" and cache.get("a", 2) is None
    cache.put("a", 2, b"r2")
    assert cache.get("a", 1) is None  # only the last reply per client
    cache.put("b", 1, b"x")
    cache.put("c", 1, b"y")
    assert cache.get("a", 2) is None and len(cache) == 2


# --- endpoints ----------------------------------------------------------------------------------


@pytest.mark.parametrize("addr", ["ipc:///run/scarabd/c.ipc", "ipc://@abstract", "tcp://127.0.0.1:5555",
                                  "tcp://127.0.0.2:5555", "tcp://localhost:1", "tcp://[::1]:5555", "inproc://x"])
def test_local_endpoints_are_accepted(addr):
    assert is_local(addr) and check_endpoint(addr, allow_remote=False) == addr


@pytest.mark.parametrize("addr", ["tcp://0.0.0.0:5555", "tcp://*:5555", "tcp://eth0:5555", "tcp://192.168.1.5:5555",
                                  "tcp://[::]:5555", "tcp://robot.local:5555", "pgm://eth0;239.192.1.1:5555",
                                  "udp://127.0.0.1:5555"])
def test_remote_endpoints_need_allow_remote(addr):
    with pytest.raises(EndpointError, match="--allow-remote"):
        check_endpoint(addr, allow_remote=False)
    assert check_endpoint(addr, allow_remote=True) == addr


@pytest.mark.parametrize("addr", ["", "127.0.0.1:5555", "tcp://127.0.0.1", "tcp://127.0.0.1:70000",
                                  "ipc://" + "x" * 200, "ipc://"])
def test_malformed_endpoints_are_rejected(addr):
    with pytest.raises(EndpointError):
        check_endpoint(addr, allow_remote=True)


# --- config -----------------------------------------------------------------------------------------


def test_defaults_need_no_file():
    cfg = load_config(None).check()
    assert cfg.hal == "emulator" and cfg.deadman_timeout == 0.5 and cfg.fifo is None
    assert cfg.command_endpoint.startswith("ipc://")


def test_a_full_config_parses(tmp_path):
    (tmp_path / "robot.toml").write_text("")
    cfg = parse_config({
        "robot": {"description": "robot.toml"},
        "hal": {"kind": "mock", "terrain": "rough", "seed": 3, "packet_timeout_ms": 8},
        "endpoints": {"command": "tcp://127.0.0.1:7001", "telemetry": "ipc:///tmp/t.ipc"},
        "safety": {"deadman_timeout_s": 0.3, "max_consecutive_overruns": 10},
        "gait": {"gait": "wave", "mode": "regular", "swing": "rectangle"},
        "estimator": {"name": "threshold"},
        "realtime": {"fifo": False, "priority": 40, "cpu": 1, "switch_interval_s": 0.001, "spin_us": 0},
        "telemetry": {"decimation": 5, "hwm": 50},
        "log": {"level": "debug", "format": "json"},
    }, str(tmp_path / "scarabd.toml")).check()
    assert cfg.robot_description == str(tmp_path / "robot.toml")  # relative to the config file
    assert (cfg.hal, cfg.gait, cfg.fifo, cfg.rt_cpu, cfg.deadman_timeout) == ("mock", "wave", False, 1, 0.3)
    assert cfg.packet_timeout_ms == 8.0 and cfg.spin_us == 0


@pytest.mark.parametrize("data, where", [
    ({"hal": {"kind": "serial"}}, "hal.kind"),
    ({"hal": {"sead": 1}}, "hal.sead: unknown key"),
    ({"hal": {"packet_timeout_ms": 0}}, "hal.packet_timeout_ms"),
    ({"halx": {}}, "unknown section [halx]"),
    ({"safety": {"deadman_timeout_s": "0.5"}}, "safety.deadman_timeout_s"),
    ({"safety": {"deadman_timeout_s": math.inf}}, "safety.deadman_timeout_s"),
    ({"realtime": {"priority": 99}}, "realtime.priority"),
    ({"realtime": {"fifo": "yes"}}, "realtime.fifo"),
    ({"realtime": {"spin_us": 5000}}, "realtime.spin_us"),
    ({"estimator": {"name": "crystal-ball"}}, "estimator.name"),
    ({"gait": {"mode": "fast"}}, "gait.mode"),
    ({"endpoints": "ipc:///x"}, "endpoints: expected a [endpoints] table"),
])
def test_config_errors_name_the_key(data, where):
    with pytest.raises(ConfigError, match="^cfg.toml: " + where.replace("[", r"\[").replace("]", r"\]")):
        parse_config(data, "cfg.toml")


def test_cross_field_checks_run_after_overrides():
    cfg = parse_config({"endpoints": {"command": "tcp://0.0.0.0:7000"}}, "cfg.toml")
    with pytest.raises(ConfigError, match="--allow-remote"):
        cfg.check()
    same = DaemonConfig(command_endpoint="ipc:///tmp/x.ipc", telemetry_endpoint="ipc:///tmp/x.ipc")
    with pytest.raises(ConfigError, match="both"):
        same.check()


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[hal\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
