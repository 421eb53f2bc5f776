"""`scarab bench soak`: the daemon walks the robot served by the wire-level emulator with bus
faults; a short run checks the scarab-bench-soak/3 JSON (the 10-minute run is the lead's, on a
quiet machine). Bad arguments are one line and exit 2, with no JSON left behind."""
from __future__ import annotations

import json
import subprocess

import pytest

from conftest import VENV_BIN
from lab.bench.soak import SCHEMA, account


def scarab(*args, timeout=300):
    return subprocess.run([str(VENV_BIN / "scarab"), *args], capture_output=True, text=True, timeout=timeout)


def test_every_stop_must_follow_a_safety_action_but_operator_stops_need_none():
    events = [
        {"event": "lifecycle", "new": "active", "reason": "stand"},
        {"event": "servo_lost", "joints": [3]},
        {"event": "safety", "action": "safe_stop", "reason": "servo lost"},
        {"event": "lifecycle", "new": "stopping", "reason": "servo lost"},
        {"event": "lifecycle", "new": "stopping", "reason": "mystery"},
        {"event": "lifecycle", "new": "stopping", "reason": "shutdown"},
        {"event": "lifecycle", "new": "error", "reason": "hal read: boom"},
    ]
    actions, unexplained = account(events)
    assert [a["action"] for a in actions] == ["safe_stop"]
    assert [u["reason"] for u in unexplained] == ["mystery", "hal read: boom"]


@pytest.mark.parametrize("args, message", [
    (["--minutes", "0"], "--minutes"),
    (["--faults", "bogus=1"], "--faults"),
])
def test_bad_arguments_are_one_line_exit_2_and_no_json(tmp_path, args, message):
    out = tmp_path / "soak.json"
    r = scarab("bench", "soak", *args, "--json", str(out), timeout=60)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.stderr and not out.exists()


@pytest.mark.slow  # ~30 s: 20 s of walking plus starting the emulator and the daemon
def test_a_short_soak_walks_through_bus_faults_without_a_crash_and_accounts_for_every_stop(tmp_path):
    out = tmp_path / "soak.json"
    r = scarab("bench", "soak", "--minutes", "0.34", "--faults", "drop=0.01,corrupt=0.01", "--json", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["schema"] == SCHEMA and res["faults"] == "drop=0.01,corrupt=0.01"
    assert res["crashes"] == [] and res["exit"] == {"scarabd": 0, "emulate": 0}
    assert res["unexplained_stops"] == [] and res["checks"]["safety_accounted"] and res["checks"]["no_crash"]
    # ~2000 deadlines in 20 s; a loaded machine skips some (counted), the telemetry has the rest
    t = res["ticks"]
    assert t["daemon"] + res["loop"]["skipped"] > 1500 and t["received"] >= 0.9 * t["daemon"]
    assert res["ticks"]["by_lifecycle"].get("active", 0) > 50  # it stood up (and walked, load permitting)
    j = res["loop"]["jitter_us"]
    # Periods are counted between consecutive ticks only: through the pty emulator on a slow
    # host most ticks overrun (a CI run here measured 10-17 ms per bus cycle), so few remain.
    assert j["n"] > 0 and 0 <= j["p50"] <= j["p99"] <= j["p999"] <= j["max"]
    assert res["loop"]["phase_us"]["read"]["n"] == t["received"]  # where each tick's time went
    floor = res["loop"]["host_floor"]  # the bare sleeper ran before and after the soak
    assert floor["before"]["jitter_us"]["n"] > 100 and floor["after"]["jitter_us"]["n"] > 100
    assert floor["windows"] == 2 and 0.0 <= floor["missed_deadline_rate"] <= 1.0
    assert res["loop"]["jitter_over_floor_p99_us"] == pytest.approx(j["p99"] - floor["jitter_us"]["p99"])
    assert res["checks"]["no_budget_fallbacks"] == (not ({"budget", "hard_limit"} & set(res["estimator_fallbacks"])))
    est = res["estimator"]  # recommended is the oe: each leg's CPU per update, beside the host's tail of that clock
    assert est["name"] == "oe" and set(est["update_us"]) == {"LF", "LM", "LR", "RF", "RM", "RR"}
    assert all(c is None or c["p50_us"] <= c["p99_us"] <= c["max_us"] for c in est["update_us"].values())
    assert set(est["fallback_reasons"]) == {leg for legs in res["estimator_fallbacks"].values() for leg in legs}
    assert all(w["n"] > 600 and w["p50"] <= w["p99"] for w in est["host_fixed_work_cpu_us"].values())
    assert res["safety_actions"]["count"] == len(res["safety_actions"]["list"])
    assert res["events"].get("safety", 0) == res["safety_actions"]["count"]
    assert res["verdict"] in ("pass", "fail", "not judged (no SCHED_FIFO)")
    assert "loadavg_start" in res["machine"] and res["targets"]["jitter_over_floor_p99_us"] == 100.0
    assert "soak 0.34 min" in r.stdout
