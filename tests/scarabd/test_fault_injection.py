"""The `inject` command: refused unless the daemon was started for drills, and then it reaches
the control thread (stall_loop is the one fault defined next to the mechanism)."""
from __future__ import annotations

import time

import msgpack
import pytest

from scarabd import commands as proto
from scarabd.commands import Code, CommandError, Limits, Rules
from scarabd.ctl import CommandFailed
from scarabd.fault_injection import FaultContext, apply_fault, fault_names


def _rules(enabled: bool) -> Rules:
    return Rules(Limits(0.02, 0.02, 0.08), ("tripod",), ("adaptive",), lambda name: None,
                 fault_injection=enabled, faults=fault_names())


def _inject(rules: Rules, **args):
    msg = {"schema": proto.SCHEMA, "client": "c", "seq": 1, "cmd": "inject", "args": args}
    return proto.parse_request(msgpack.packb(msg), rules)


def test_inject_is_rejected_unless_fault_injection_is_on():
    with pytest.raises(CommandError) as exc:
        _inject(_rules(False), fault="stall_loop", value=0.1)
    assert exc.value.code == Code.REJECTED and "--fault-injection" in exc.value.message
    req = _inject(_rules(True), fault="stall_loop", value=0.1)
    assert req.args == {"fault": "stall_loop", "target": "all", "value": 0.1}


def test_an_unknown_fault_or_a_bad_value_is_a_clear_error():
    with pytest.raises(CommandError) as exc:
        _inject(_rules(True), fault="meteor")
    assert exc.value.code == Code.BAD_ARGS and "stall_loop" in exc.value.message
    with pytest.raises(ValueError, match="stall_loop"):
        apply_fault(FaultContext(None, None, None), {"fault": "stall_loop", "target": "all", "value": 60.0})


def test_a_daemon_without_the_option_refuses_inject(daemon):
    with pytest.raises(CommandFailed) as exc:
        daemon.call("inject", fault="stall_loop", value=0.05)
    assert exc.value.code == Code.REJECTED
    assert daemon.status()["faults"] == []


def test_a_stalled_loop_is_seen_as_skipped_deadlines(start_daemon):
    d = start_daemon("--fault-injection")
    assert "stall_loop" in d.status()["faults"]
    before = d.status()["loop"]["skipped"]
    assert d.call("inject", fault="stall_loop", value=0.2)["stalled_s"] == 0.2
    # the skip is counted when the stalled tick ends, which may be after the reply was sent
    deadline = time.monotonic() + 10.0
    while (skipped := d.status()["loop"]["skipped"]) == before and time.monotonic() < deadline:
        time.sleep(0.05)
    assert skipped - before >= 15  # ~20 deadlines passed while the thread slept
