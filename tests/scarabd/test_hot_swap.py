"""Hot swap of estimators: the slots logic in-process (pure, fast), then the must-show live
test: scarabd walks as a subprocess, driven only through ZeroMQ and scarabctl, while a model is
loaded in shadow, promoted, a broken file is refused and a model is made to raise."""
from __future__ import annotations

import time

import numpy as np
import pytest

from estimator.threshold import ThresholdEstimator
from gait.contact import Estimate
from scarabd.estimator_slots import EstimatorSlots, compact_name, file_spec, parse_legs

GOAL = np.array([0.0, -0.30, 0.40])
MEAS = GOAL - 0.01
ALL = tuple(range(6))


class Recorder:
    """A ContactEstimator that logs its calls and answers with a fixed contact decision."""

    def __init__(self, name: str, contact: bool = False, fail: bool = False):
        self.name, self.contact, self.fail = name, contact, fail
        self.calls: list[tuple] = []

    def start_swing(self, leg, measured, goal):
        self.calls.append(("start", leg))

    def update(self, leg, goal, measured, checking):
        self.calls.append(("update", leg))
        if self.fail:
            raise RuntimeError(f"{self.name} broke")
        return Estimate(goal + 0.5, goal + 0.5 - measured, self.contact)


def slots_with(initial):
    events = []
    slots = EstimatorSlots(initial, emit=lambda name, **fields: events.append((name, fields)))
    return slots, events


def test_the_shadow_sees_the_same_calls_and_never_decides():
    active, shadow = Recorder("a", contact=False), Recorder("s", contact=True)
    slots, events = slots_with(active)
    slots.install(shadow, ALL, "shadow")
    slots.start_swing(2, MEAS, GOAL)
    est = slots.update(2, GOAL, MEAS, True)
    assert est.contact is False  # the active one decides
    assert active.calls == shadow.calls == [("start", 2), ("update", 2)]
    t = slots.telemetry()
    assert t["name"] == "a" and t["shadow"]["name"] == "s"
    assert t["shadow"]["legs"]["LR"]["contact"] is True and t["shadow"]["legs"]["LF"]["expected"] is None
    assert np.allclose(t["shadow"]["legs"]["LR"]["expected"], GOAL + 0.5)
    assert events[0][0] == "estimator_loaded" and events[0][1]["slot"] == "shadow"


def test_loading_some_legs_replaces_only_those_and_starts_mid_swing_legs():
    old, new = Recorder("old"), Recorder("new")
    slots, _ = slots_with(old)
    slots.start_swing(0, MEAS, GOAL)
    slots.start_swing(3, MEAS, GOAL)
    result = slots.install(new, parse_legs("LF"), "active")
    assert result["legs"] == ["LF"] and result["active"] == "LF=new; LM,LR,RF,RM,RR=old"
    slots.update(0, GOAL, MEAS, True)
    slots.update(3, GOAL, MEAS, True)
    assert new.calls == [("start", 0), ("update", 0)]  # mid-swing: started from the measurement
    assert old.calls[-1] == ("update", 3)
    assert slots.telemetry()["active"] == {"LF": "new", "LM": "old", "LR": "old", "RF": "old", "RM": "old", "RR": "old"}


def test_promote_keeps_the_shadow_state_and_empties_the_shadow():
    active, shadow = Recorder("a"), Recorder("s", contact=True)
    slots, events = slots_with(active)
    slots.install(shadow, (1, 4), "shadow")
    slots.start_swing(1, MEAS, GOAL)
    slots.update(1, GOAL, MEAS, True)
    slots.promote()
    assert slots.shadow_name is None and slots.telemetry()["shadow"] is None
    assert slots.update(1, GOAL, MEAS, True).contact is True  # the promoted one decides now
    assert shadow.calls == [("start", 1), ("update", 1), ("update", 1)]  # no restart on promote
    assert slots.name == "LF,LR,RF,RR=a; LM,RM=s"
    assert events[-1][0] == "estimator_promoted"
    with pytest.raises(ValueError, match="no shadow"):
        slots.promote()


def test_a_failing_shadow_is_dropped_and_the_active_one_untouched():
    active, shadow = Recorder("a"), Recorder("s", fail=True)
    slots, events = slots_with(active)
    slots.install(shadow, ALL, "shadow")
    est = slots.update(5, GOAL, MEAS, False)
    assert np.allclose(est.expected, GOAL + 0.5)  # still the active model's answer
    assert slots.shadow_name is None
    assert events[-1][0] == "estimator_shadow_dropped" and "RR: raised RuntimeError: s broke" in events[-1][1]["reason"]
    assert slots.fallback_reasons() == [None] * 6


def test_an_active_failure_falls_back_that_leg_and_rearm_restores_it_at_the_next_swing():
    model = Recorder("m", fail=True)
    slots, events = slots_with(model)
    est = slots.update(0, GOAL, MEAS - 0.2, True)
    assert np.allclose(est.expected, GOAL) and est.contact  # the threshold, in the same call
    fallback = slots.telemetry()["fallback"]
    assert "raised RuntimeError" in fallback["LF"] and fallback["LM"] is None
    assert events[-1][0] == "estimator_fallback" and events[-1][1]["leg"] == "LF"
    model.fail = False
    assert slots.rearm(ALL)["rearmed"] == ["LF"]
    assert slots.telemetry()["fallback"]["LF"] is not None  # until the leg's next swing
    slots.start_swing(0, MEAS, GOAL)
    assert slots.telemetry()["fallback"]["LF"] is None
    assert np.allclose(slots.update(0, GOAL, MEAS, True).expected, GOAL + 0.5)


def test_names_legs_and_files():
    assert parse_legs("all") == ALL and parse_legs("rm, LF,RM") == (0, 4)
    with pytest.raises(ValueError, match="unknown leg 'XX'"):
        parse_legs("LF,XX")
    assert compact_name(["a"] * 6) == "a" and compact_name([None] * 6) is None
    assert compact_name(["a", None, None, None, None, None]) == "LF=a"
    with pytest.raises(ValueError, match="absolute path"):
        file_spec("model.npz", "auto")
    assert file_spec("/x/lf.model", "linear") == "linear:/x/lf.model"
    slots, _ = slots_with(ThresholdEstimator())
    with pytest.raises(ValueError, match="slot"):
        slots.install(ThresholdEstimator(), ALL, "spare")


# --- the live swap test: the daemon as a subprocess ----------------------------------------------

import subprocess  # noqa: E402

import msgpack  # noqa: E402

from conftest import VENV_BIN  # noqa: E402
from scarabd.ctl import CommandFailed, parse_args  # noqa: E402

SWINGING = ("swing_up", "swing_down")


@pytest.fixture(scope="session")
def linear_model(tmp_path_factory):
    """A seed-style linear model of LF from the existing tools (~5 s, once per session)."""
    d = tmp_path_factory.mktemp("hot_swap_model")
    for argv in (["collect", "--targets", "8", "--step", "1mm", "--seed", "2", "-o", d / "free.csv"],
                 ["train", d / "free.csv", "--kind", "linear", "-o", d / "lf.linear"]):
        done = subprocess.run([str(VENV_BIN / "scarab"), *map(str, argv)], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    return d / "lf.linear"


class Telemetry:
    """Every tick and event message since subscribing, by tick number."""

    def __init__(self, sock):
        self.sock, self.ticks, self.events = sock, {}, []

    def pump(self, timeout_s: float = 0.0) -> None:
        end = time.monotonic() + timeout_s
        while True:
            left = max(0.0, end - time.monotonic())
            if not self.sock.poll(int(left * 1000)):
                if time.monotonic() >= end:
                    return
                continue
            topic, data = self.sock.recv_multipart()
            m = msgpack.unpackb(data, raw=False)
            if m["type"] == "tick":
                self.ticks[m["tick"]] = m
            elif m["type"] == "event":
                self.events.append(m)

    def until(self, predicate, timeout_s: float = 10.0, what: str = "telemetry"):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.pump(0.05)
            hit = next((m for t, m in sorted(self.ticks.items(), reverse=True)[:20] if predicate(m)), None)
            if hit is not None:
                return hit
        raise AssertionError(f"timed out waiting for {what}")

    def loop_tick_of(self, ctl_tick: int) -> int:
        """The loop tick whose controller step came right after a command answered at ctl_tick."""
        self.until(lambda m: m["robot"]["ctl_tick"] > ctl_tick, what=f"controller tick {ctl_tick + 1}")
        return min(t for t, m in self.ticks.items() if m["robot"]["ctl_tick"] == ctl_tick + 1)


def _shadow_estimates(m):
    shadow = (m.get("estimator") or {}).get("shadow")
    if not shadow:
        return {}
    return {leg: s for leg, s in shadow["legs"].items() if s and s["expected"] is not None}


@pytest.mark.slow
def test_live_swap_while_walking(start_daemon, subscribe, walk_refresher, linear_model, tmp_path):
    d = start_daemon("--fault-injection")
    tel = Telemetry(subscribe(d.telemetry, ("tick", "event")))
    lim = d.stand()["limits"]
    swap_ticks = {}
    with walk_refresher(d.command, vx=lim["vx"]) as walker:
        d.wait_for(lambda s: s["robot"]["state"] == "walking", what="walking")
        tel.until(lambda m: any(leg["state"] in SWINGING for leg in m["legs"].values()), what="a swing")
        loop_before = d.status()["loop"]
        active_name = tel.until(lambda m: m["estimator"] is not None)["estimator"]["name"]

        # 1. a trained model in shadow, through scarabctl: both in telemetry, the active one decides
        done = d.ctl("estimator", "load", str(linear_model), "--shadow")
        assert done.returncode == 0, done.stderr
        assert "shadow linear:" in done.stdout
        m = tel.until(lambda m: _shadow_estimates(m), what="shadow estimates")
        leg = next(iter(_shadow_estimates(m)))
        assert m["estimator"]["name"] == active_name and m["estimator"]["shadow"]["name"].startswith("linear:")
        assert m["legs"][leg]["expected"] is not None  # the active estimate of the same leg, same tick
        assert d.status()["estimator"]["shadow"].startswith("linear:")

        # 2. promote between ticks
        r = d.call("estimator_promote")
        swap_ticks["promote"] = tel.loop_tick_of(r["ctl_tick"])
        m = tel.ticks[swap_ticks["promote"]]
        assert m["estimator"]["name"].startswith("linear:") and m["estimator"]["shadow"] is None
        assert m["robot"]["estimator"] == m["estimator"]["name"]

        # 3. a broken file is refused with one line naming it; the robot keeps walking on linear
        broken = tmp_path / "broken.linear"
        broken.write_bytes(linear_model.read_bytes()[:200])
        done = d.ctl("estimator", "load", str(broken))
        assert done.returncode == 1 and str(broken) in done.stderr and "bad_args" in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
        foreign = tmp_path / "notes.txt"
        foreign.write_text("not a model\n")
        for args, problem in (({"file": str(foreign)}, "not a scarab-model file"),
                              ({"file": str(tmp_path / "missing.model")}, "not found"),
                              ({"file": str(linear_model), "kind": "oe"}, "holds a 'linear' model, not 'oe'"),
                              ({"file": "relative.model"}, "absolute path")):
            with pytest.raises(CommandFailed) as refused:
                d.call("estimator_load", slot="shadow", **args)
            assert refused.value.code == "bad_args"
            assert args["file"] in refused.value.message and problem in refused.value.message
        last = max(tel.ticks)
        m = tel.until(lambda m: m["tick"] > last + 20, what="ticks after the refused load")
        assert m["robot"]["state"] == "walking" and m["estimator"]["name"].startswith("linear:")

        # 4. the model raises: each leg's first update after the fault is the threshold's
        tel.until(lambda m: m["robot"]["phase"] == "swing" and any(
            leg["state"] in SWINGING for leg in m["legs"].values()), what="a swing phase")
        r = d.call("inject", fault="estimator_raise", target="all")
        t_fault = swap_ticks["fault"] = r["tick"]
        tel.until(lambda m: m["tick"] > t_fault + 150, timeout_s=15, what="ticks after the fault")
        first = None  # the first tick at or after the fault in which some leg was updated
        for t in range(t_fault, t_fault + 150):
            swinging = [n for n, leg in tel.ticks[t - 1]["legs"].items() if leg["state"] in SWINGING]
            if swinging:
                first = (t, swinging)
                break
        assert first is not None
        t, legs = first
        swap_ticks["fallback"] = t  # must not overrun either
        fallback = tel.ticks[t]["estimator"]["fallback"]
        assert all(fallback[n] and "InjectedFault" in fallback[n] for n in legs), (t, t_fault, fallback)
        assert all(v is None for v in tel.ticks[t_fault - 1]["estimator"]["fallback"].values())
        assert t - t_fault <= 1 or tel.ticks[t_fault]["robot"]["phase"] == "body"
        assert tel.ticks[t + 50]["robot"]["state"] == "walking"
        tel.pump(0.3)
        assert any(e["event"] == "estimator_fallback" for e in tel.events)

        # 5. the old way still works, and re-arm answers
        assert d.ctl("estimator", "threshold").returncode == 0
        assert d.ctl("estimator", "rearm").returncode == 0
        m = tel.until(lambda m: m["estimator"]["name"] == "threshold", what="threshold active")
        swap_ticks["threshold"] = min(t for t, m in tel.ticks.items()
                                      if t > t_fault and m["estimator"]["name"] == "threshold")
        swap_ticks["shadow_load"] = min(t for t, m in tel.ticks.items() if m["estimator"]["shadow"])
        loop_after = d.status()["loop"]
        tel.pump(0.3)
    assert not walker.errors
    window = range(loop_before["ticks"], loop_after["ticks"] + 1)
    overrun_ticks = {e["tick"] for e in tel.events if e["event"] == "overrun" and e["tick"] in window}
    skipped = loop_after["skipped"] - loop_before["skipped"]
    print(f"\nskipped deadlines {skipped} over ticks {window.start}-{window.stop - 1}, "
          f"overruns at ticks {sorted(overrun_ticks)}, swap ticks {swap_ticks}")
    # A loaded shared machine can make a stray tick overrun (it shows as an overrun event with its
    # tick). A swap done on the control thread would overrun its tick every time; a stray overrun
    # lands on one of the five swap ticks by chance (7 in 500 ticks: ~7 % of runs), so one such
    # coincidence is allowed where stray overruns are seen elsewhere too. On a quiet machine
    # nothing is skipped at all.
    on_swaps = overrun_ticks & set(swap_ticks.values())
    stray = overrun_ticks - on_swaps
    assert len(on_swaps) <= (1 if len(stray) >= 3 else 0), (on_swaps, stray)
    if not overrun_ticks:
        assert skipped == 0


def test_injected_estimator_faults_reach_the_guard():
    from types import SimpleNamespace

    from scarabd.fault_injection import FaultContext, apply_fault

    slots, events = slots_with(ThresholdEstimator())
    slots.install(Recorder("s"), ALL, "shadow")
    ctx = FaultContext(None, SimpleNamespace(ctl=SimpleNamespace(estimator=slots)), SimpleNamespace(tick=41))
    r = apply_fault(ctx, {"fault": "estimator_nan", "target": "RM", "value": 0.0})
    assert r == {"fault": "estimator_nan", "slot": "active", "legs": ["RM"], "tick": 41}
    slots.update(4, GOAL, MEAS, True)
    slots.update(0, GOAL, MEAS, True)
    assert "non-finite" in slots.fallback_reasons()[4] and slots.fallback_reasons()[0] is None
    apply_fault(ctx, {"fault": "estimator_slow", "target": "LF", "value": 0.0005})
    for _ in range(3):  # 3 of the last 20 updates over 300 us of CPU
        slots.update(0, GOAL, MEAS, True)
    assert "exceeded the 300 us budget" in slots.fallback_reasons()[0]
    apply_fault(ctx, {"fault": "estimator_raise", "target": "shadow", "value": 0.0})
    slots.update(2, GOAL, MEAS, True)
    assert slots.shadow_name is None and events[-1][0] == "estimator_shadow_dropped"
    with pytest.raises(ValueError, match="no shadow estimator"):
        apply_fault(ctx, {"fault": "estimator_raise", "target": "shadow.LF", "value": 0.0})
    with pytest.raises(ValueError, match="unknown leg"):
        apply_fault(ctx, {"fault": "estimator_raise", "target": "LX", "value": 0.0})
    with pytest.raises(ValueError, match="at most|expected"):
        apply_fault(ctx, {"fault": "estimator_slow", "target": "all", "value": 1.0})


@pytest.mark.parametrize("argv", [["estimator", "load"], ["estimator", "promote", "--shadow"],
                                  ["estimator", "threshold", "--kind", "oe"], ["estimator", "drop-shadow", "--leg", "LF"]])
def test_scarabctl_estimator_usage_errors_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(argv)
    assert exc.value.code == 2 and "estimator" in capsys.readouterr().err


def test_scarabctl_estimator_forms_parse():
    a = parse_args(["estimator", "load", "m.model", "--leg", "LF", "--leg", "RM", "--shadow", "--budget-us", "200"])
    assert (a.name, a.file, a.leg, a.shadow, a.budget_us, a.kind) == ("load", "m.model", ["LF", "RM"], True, 200.0, "auto")
    assert parse_args(["estimator", "threshold"]).name == "threshold"
    assert parse_args(["estimator", "rearm", "--leg", "LF"]).leg == ["LF"]
