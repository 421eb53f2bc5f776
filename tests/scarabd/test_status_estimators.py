"""The status tells which estimator decides each leg and, for a leg in fallback, why and since
when; injected estimator faults last until `inject clear`; the guard's budget comes from the
config or the command line. Pure parts in-process, then one daemon driven through scarabctl."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from estimator.guarded import GuardedEstimator, GuardPolicy
from gait.contact import Estimate
from scarabd.config import ConfigError, DaemonConfig, parse_config
from scarabd.ctl_format import format_status
from scarabd.estimator_slots import EstimatorSlots, fallback_cause
from scarabd.fault_injection import FaultContext, apply_fault

GOAL = np.array([0.0, -0.30, 0.40])
MEAS = GOAL - 0.01
ALL = tuple(range(6))
LF, LM, LR, RF, RM, RR = ALL


class Model:
    """A ContactEstimator answering GOAL + 0.5; `answer` may be swapped to misbehave."""

    name = "m"

    def __init__(self):
        self.answer = lambda goal: Estimate(goal + 0.5, np.full(3, 0.1), False)

    def start_swing(self, leg, measured, goal):
        pass

    def update(self, leg, goal, measured, checking):
        return self.answer(goal)


class Clock:
    def __init__(self, t: int = 0):
        self.t = t

    def __call__(self) -> int:
        return self.t


def _slots(initial=None, clock=None):
    return EstimatorSlots(initial or Model(), clock=clock or Clock())


def _ctx(slots) -> FaultContext:
    return FaultContext(None, SimpleNamespace(ctl=SimpleNamespace(estimator=slots)), SimpleNamespace(tick=7))


def _inject(slots, fault: str, target: str = "all", value: float = 0.0) -> dict:
    return apply_fault(_ctx(slots), {"fault": fault, "target": target, "value": value})


def _swing(slots, leg: int, updates: int = 1) -> Estimate:
    slots.start_swing(leg, MEAS, GOAL)
    for _ in range(updates):
        est = slots.update(leg, GOAL, MEAS, True)
    return est


# --- what decides each leg -------------------------------------------------------------------------


def test_a_leg_in_fallback_is_reported_as_threshold_with_its_cause_and_since_when():
    model, clock = Model(), Clock(5_000_000_000)
    slots = _slots(model, clock)
    assert slots.name == "m" and slots.leg_report()["LF"]["fallback"] is None

    def broken(goal):
        raise RuntimeError("diverged")

    model.answer = broken
    slots.update(LF, GOAL, MEAS, True)  # LF falls back at t = 5 s on the slots' clock
    assert slots.name == "LF=threshold; LM,LR,RF,RM,RR=m"
    t = slots.telemetry()
    assert t["active"]["LF"] == "threshold" and t["model"]["LF"] == "m" and t["active"]["LM"] == "m"
    report = slots.leg_report()["LF"]
    assert report["estimator"] == "threshold" and report["model"] == "m"
    assert report["fallback"]["cause"] == "raised" and "diverged" in report["fallback"]["reason"]
    assert report["fallback"]["since_ns"] == 5_000_000_000 and report["fallback"]["rearmed"] is False

    model.answer = Model().answer
    assert slots.rearm(ALL)["rearmed"] == ["LF"]
    assert slots.leg_report()["LF"]["fallback"]["rearmed"] is True  # until its next swing start
    _swing(slots, LF)
    assert slots.name == "m" and slots.leg_report()["LF"]["fallback"] is None


def test_each_way_the_guard_falls_back_has_its_cause():
    """The guard's own reasons, from real GuardedEstimators: a reworded reason fails here."""
    elapsed_us = {"budget": 500, "hard_limit": 3000}
    for cause, us in elapsed_us.items():
        ticks = iter(range(0, 10**9, us * 1000))
        guard = GuardedEstimator(Model(), GuardPolicy(), clock=lambda: next(ticks))
        slots = _slots(guard)
        for _ in range(3):
            slots.update(LR, GOAL, MEAS, True)
        assert slots.leg_report()["LR"]["fallback"]["cause"] == cause, slots.fallback_reasons()
    for cause, answer in (("non_finite", lambda goal: Estimate(np.full(3, np.nan), np.zeros(3), False)),
                          ("malformed", lambda goal: Estimate(np.zeros(2), np.zeros(3), False))):
        model = Model()
        model.answer = answer
        slots = _slots(model)
        slots.update(RF, GOAL, MEAS, True)
        assert slots.leg_report()["RF"]["fallback"]["cause"] == cause
    assert fallback_cause("something new") == "other"


# --- injected faults last until `inject clear` -------------------------------------------------------


def test_an_injected_fault_survives_rearm_and_ends_with_clear():
    slots = _slots()
    _inject(slots, "estimator_raise", "LF")
    assert slots.leg_report()["LF"]["injected"] == "estimator_raise"
    _swing(slots, LF)
    assert slots.leg_report()["LF"]["fallback"]["cause"] == "raised"

    # re-armed while the fault is still there: it says so, and the leg relapses at its next swing
    assert slots.rearm(ALL)["injected"] == {"LF": "estimator_raise"}
    _swing(slots, LF)
    assert slots.leg_report()["LF"]["estimator"] == "threshold"

    done = _inject(slots, "clear", "LF")
    assert done["cleared"][0] == "estimator_raise on LF (active)" and "scarabctl estimator rearm" in done["cleared"][1]
    assert slots.leg_report()["LF"]["injected"] is None
    assert slots.leg_report()["LF"]["estimator"] == "threshold"  # a clear is no re-arm
    assert slots.rearm(ALL)["injected"] == {}
    est = _swing(slots, LF)
    assert np.allclose(est.expected, GOAL + 0.5) and slots.name == "m"  # the model decides again


def test_clear_takes_the_targets_inject_takes_and_all_of_them_at_once():
    slots = _slots()
    slots.install(Model(), ALL, "shadow")
    _inject(slots, "estimator_nan", "LF,RM")
    _inject(slots, "estimator_slow", "RM", 0.0005)  # stacked on RM's nan
    _inject(slots, "estimator_raise", "shadow.LR")
    assert _inject(slots, "clear", "LF")["cleared"] == ["estimator_nan on LF (active)"]
    assert slots.leg_report()["RM"]["injected"] == "estimator_slow"  # the outermost of two
    assert _inject(slots, "clear", "LM")["cleared"] == []  # nothing there: fine, nothing to end
    cleared = _inject(slots, "clear")["cleared"]
    assert sorted(cleared) == ["estimator_nan on RM (active)", "estimator_raise on LR (shadow)",
                               "estimator_slow on RM (active)"]
    assert all(r["injected"] is None for r in slots.leg_report().values())
    slots.update(RM, GOAL, MEAS, True)
    slots.update(LR, GOAL, MEAS, True)
    assert slots.leg_report()["RM"]["fallback"] is None and slots.shadow_name == "m"
    with pytest.raises(ValueError, match="no fault takes --target 'LX'.*LF,RM"):
        _inject(slots, "clear", "LX")


# --- the text status ---------------------------------------------------------------------------------


def _leg(model="oe", fallback=None, injected=None):
    return {"estimator": "threshold" if fallback else model, "model": model, "budget_us": 300.0,
            "hard_limit_us": 2000.0, "fallback": fallback, "injected": injected}


def test_the_text_status_names_each_leg_off_its_model_why_since_when_and_the_way_back():
    healthy = {name: _leg() for name in ("LF", "LM", "LR", "RF", "RM", "RR")}
    text = format_status({"robot": {"estimator": "oe"}, "estimator": {"name": "oe", "legs": healthy}})
    assert "estimator oe" in text and "fallback" not in text and "inject clear" not in text

    legs = dict(healthy, LF=_leg(fallback={"cause": "budget", "since_t": 12.5, "for_s": 3.25, "rearmed": False,
                                           "reason": "3 of its last 20 updates exceeded the 300 us budget (last 990 us)"}),
                RM=_leg(fallback={"cause": "raised", "since_t": None, "for_s": None, "rearmed": True,
                                  "reason": "raised InjectedFault: injected by estimator_raise"},
                        injected="estimator_raise"))
    lines = format_status({"robot": {"estimator": "LF,RM=threshold; LM,LR,RF,RR=oe"},
                           "estimator": {"name": "LF,RM=threshold; LM,LR,RF,RR=oe", "legs": legs}}).splitlines()
    lf = next(line for line in lines if line.startswith("estimator LF"))
    assert "threshold" in lf and "fallback from oe since t 12.50 s (3.2 s ago)" in lf and "300 us budget" in lf
    rm = next(line for line in lines if line.startswith("estimator RM"))
    assert "injected by estimator_raise" in rm and "re-armed" in rm and "[fault estimator_raise injected]" in rm
    assert not any(line.startswith(("estimator LM", "estimator RR")) for line in lines)
    assert lines[lines.index(rm) + 1] == ("estimator end injected faults: scarabctl inject clear; "
                                          "retry the model: scarabctl estimator rearm")


def test_the_status_names_the_legs_whose_model_has_levels_simulated_in_our_world():
    """The shipped oe model's file says its levels came from swings simulated on our world's
    block (provenance `simulated-air-swings`): each leg's report says so, and the text status
    has one line with the way to the robot's own levels; a model without levels has none."""
    from estimator.model_store import PROVENANCE_SOURCES
    from scarabd.ctl_format import SIMULATED_LEVELS

    assert SIMULATED_LEVELS in PROVENANCE_SOURCES
    from estimator.registry import make_estimator
    from gait.robot import load_robot

    robot = load_robot()
    slots = EstimatorSlots(make_estimator("oe", robot))
    assert {leg["levels"] for leg in slots.leg_report().values()} == {"simulated-air-swings"}
    text = format_status({"estimator": {"name": "oe", "legs": slots.leg_report()}})
    assert ("estimator levels of every leg simulated in our world, not measured on this robot: "
            "scarabctl calibrate sets them on the robot") in text.splitlines()
    slots.install(make_estimator("threshold", robot), [0, 4])
    report = slots.leg_report()
    assert report["LF"]["levels"] is None and report["LM"]["levels"] == "simulated-air-swings"
    assert "estimator levels of LM,LR,RF,RR simulated in our world" in format_status({"estimator": {"legs": report}})
    slots.install(make_estimator("threshold", robot), range(6))
    assert "simulated" not in format_status({"estimator": {"legs": slots.leg_report()}})


# --- the budget: config and command line ----------------------------------------------------------------


def test_the_budget_and_hard_limit_come_from_the_config_or_the_command_line(tmp_path):
    from scarabd.daemon_main import config_from_args, parse_args

    assert DaemonConfig().guard_policy() == GuardPolicy()  # the defaults are the guard's
    cfg = parse_config({"estimator": {"name": "threshold", "budget_us": 450, "hard_limit_us": 1500}}, "c.toml").check()
    assert (cfg.guard_policy().budget_ns, cfg.guard_policy().hard_ns) == (450_000, 1_500_000)
    path = tmp_path / "scarabd.toml"
    path.write_text("[estimator]\nbudget_us = 450\n")
    cfg = config_from_args(parse_args(["--config", str(path), "--estimator-budget-us", "250"]))
    assert cfg.guard_policy().budget_ns == 250_000  # the command line wins over the file


@pytest.mark.parametrize("table, problem", [
    ({"budget_us": 5}, "estimator.budget_us: expected a number in [10.0, 2000.0], got 5"),
    ({"budget_us": "300"}, "estimator.budget_us"),
    ({"hard_limit_us": 20000}, "estimator.hard_limit_us"),
    ({"budget_us": 1500, "hard_limit_us": 1000}, "exceeds hard_limit_us"),
])
def test_impossible_budgets_are_one_clear_error(table, problem):
    with pytest.raises(ConfigError, match=problem.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        parse_config({"estimator": table}, "c.toml").check()


@pytest.mark.parametrize("value", ["5", "nan", "3000"])
def test_a_bad_budget_on_the_command_line_is_one_line_and_exit_2(value, error_line):
    from scarabd.daemon_main import main

    assert main(["--check-config", "--hal", "mock", "--estimator-budget-us", value]) == 2
    assert error_line().startswith("scarabd: --estimator-budget-us: expected 10-2000 us per leg update")


# --- the daemon, through scarabctl -----------------------------------------------------------------------


def _fallback(status: dict, leg: str):
    return status["estimator"]["legs"][leg]["fallback"]


def test_status_after_injected_fallbacks_shows_which_legs_run_what_and_why(start_daemon, walk_refresher):
    d = start_daemon("--fault-injection", hal="mock")
    model = d.status()["estimator"]["legs"]["LF"]["model"]
    lim = d.stand()["limits"]
    d.call("inject", fault="estimator_raise", target="LF")
    d.call("inject", fault="estimator_nan", target="RM")
    with walk_refresher(d.command, vx=lim["vx"] / 2):
        s = d.wait_for(lambda s: _fallback(s, "LF") and _fallback(s, "RM"), what="LF and RM in fallback")
    assert s["robot"]["estimator"] == s["estimator"]["name"] != model  # no longer claims the model on every leg
    legs = s["estimator"]["legs"]
    assert legs["LF"]["estimator"] == "threshold" and legs["LF"]["model"] == model
    assert (legs["LF"]["fallback"]["cause"], legs["LF"]["injected"]) == ("raised", "estimator_raise")
    assert (legs["RM"]["fallback"]["cause"], legs["RM"]["injected"]) == ("non_finite", "estimator_nan")
    assert 0 < legs["LF"]["fallback"]["since_t"] <= s["t"] and legs["LM"]["fallback"] is None
    assert legs["LM"]["estimator"] == model and legs["LM"]["budget_us"] == 300.0

    text = d.ctl("status")
    assert text.returncode == 0, text.stderr
    lf = next(line for line in text.stdout.splitlines() if line.startswith("estimator LF"))
    assert f"threshold, fallback from {model} since t" in lf and "InjectedFault" in lf
    assert "[fault estimator_nan injected]" in text.stdout and "scarabctl inject clear" in text.stdout

    # The way back: rearm alone warns that the faults are still there; clear, then rearm, works.
    r = d.ctl("estimator", "rearm")
    assert r.returncode == 0 and "still injected (LF estimator_raise, RM estimator_nan)" in r.stderr
    r = d.ctl("inject", "clear")
    assert r.returncode == 0 and "estimator_raise on LF (active)" in r.stdout, r.stderr
    assert d.ctl("estimator", "rearm").returncode == 0
    with walk_refresher(d.command, vx=lim["vx"] / 2):
        s = d.wait_for(lambda s: s["estimator"]["name"] == model, what="every leg back on its model")
    assert all(leg["fallback"] is None and leg["injected"] is None for leg in s["estimator"]["legs"].values())


def test_the_configured_budget_reaches_every_guard(start_daemon):
    d = start_daemon("--estimator-budget-us", "450", hal="mock")
    assert {leg["budget_us"] for leg in d.status()["estimator"]["legs"].values()} == {450.0}


def test_an_estimator_swapped_in_without_a_budget_gets_the_configured_one(start_daemon):
    d = start_daemon("--estimator-budget-us", "450", hal="mock")
    assert d.ctl("estimator", "threshold").returncode == 0
    assert {leg["budget_us"] for leg in d.status()["estimator"]["legs"].values()} == {450.0}
    assert d.ctl("estimator", "threshold", "--budget-us", "600", "--leg", "LF").returncode == 0
    legs = d.status()["estimator"]["legs"]
    assert legs["LF"]["budget_us"] == 600.0 and legs["RR"]["budget_us"] == 450.0
