"""Fault injection: the `inject` command, for tests, soak runs and drills on a real robot.

Accepted only by a daemon started with `--fault-injection` (config `[testing] fault_injection =
true`); otherwise `inject` is rejected like any other command not allowed. A fault handler runs
on the control thread at a tick boundary (from the command inbox), so it may touch the HAL, the
controller and the world without locks; it must return quickly unless stalling is its purpose.

Handlers register themselves with `@fault(name, help)`. Modules defining more faults are listed
in FAULT_MODULES and imported by `fault_names()` / `apply_fault()`, so this file stays the one
place that knows the mechanism, and each safety layer keeps its own faults next to its code.

A fault lasts until it is ended: `inject clear --target T` (T: all, or what the faults took as
target) asks every module's `@clears` function to end its faults on T, and replies what ended.
Nothing else ends a fault: re-arming an estimator retries the still-broken model, as it would
on the robot, so a drill can show both the relapse and, after `clear`, the recovery.
"""
from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from typing import Any, Callable

# Modules whose import registers more faults (each uses the @fault decorator below).
FAULT_MODULES: tuple[str, ...] = ("scarabd.faults_estimator", "scarabd.faults_safety")

MAX_STALL_S = 5.0


@dataclass
class FaultContext:
    hal: Any  # the daemon's HAL: WorldProcessHAL (--hal emulator) or WorldRealtimeHAL, DynamixelHAL, MirrorHAL
    supervisor: Any  # scarabd.lifecycle.Supervisor (its .ctl is the controller)
    loop: Any  # scarabd.loop.ControlLoop


FaultHandler = Callable[[FaultContext, dict], dict]
# target -> what it ended (one line each, maybe none), or None: not a target of its faults
FaultClearer = Callable[[FaultContext, str], list[str] | None]
_FAULTS: dict[str, tuple[FaultHandler, str]] = {}
_CLEARERS: list[tuple[FaultClearer, str]] = []  # (clearer, the targets it takes, for errors)
_loaded = False
CLEAR = "clear"


def fault(name: str, help: str):
    def register(fn: FaultHandler) -> FaultHandler:
        _FAULTS[name] = (fn, help)
        return fn
    return register


def clears(targets: str):
    """Register how a module ends its faults (module doc); `targets` says, for the error a
    target nobody takes gets, what it takes besides `all` (which ends every one of them)."""
    def register(fn: FaultClearer) -> FaultClearer:
        _CLEARERS.append((fn, targets))
        return fn
    return register


def _load() -> None:
    global _loaded
    if not _loaded:
        for module in FAULT_MODULES:
            importlib.import_module(module)
        _loaded = True


def fault_names() -> tuple[str, ...]:
    _load()
    return tuple(sorted(_FAULTS))


def fault_help() -> dict[str, str]:
    _load()
    return {name: help for name, (_, help) in sorted(_FAULTS.items())}


def apply_fault(ctx: FaultContext, args: dict) -> dict:
    """args: {"fault": name, "target": str, "value": float} (validated by scarabd.commands).
    Raises ValueError for an unknown fault or a target/value the fault cannot take."""
    _load()
    entry = _FAULTS.get(args["fault"])
    if entry is None:
        raise ValueError(f"unknown fault {args['fault']!r}; faults: {', '.join(sorted(_FAULTS))}")
    result = entry[0](ctx, args) or {}
    return {"fault": args["fault"], **result}


@fault(CLEAR, "end the injected faults on --target (default all; a leg, shadow, LEG.JOINT, ...)")
def _clear(ctx: FaultContext, args: dict) -> dict:
    target = args["target"]
    ended, understood = [], False
    for clearer, _ in _CLEARERS:
        done = clearer(ctx, target)
        if done is not None:
            understood = True
            ended += done
    if not understood:
        takes = "; ".join(targets for _, targets in _CLEARERS)
        raise ValueError(f"clear: no fault takes --target {target!r}; targets: all; {takes}")
    return {"target": target, "cleared": ended}


@fault("stall_loop", "block the control thread for `value` seconds (at most 5): watchdog and overrun drills")
def _stall_loop(ctx: FaultContext, args: dict) -> dict:
    seconds = float(args["value"])
    if not 0.0 < seconds <= MAX_STALL_S:
        raise ValueError(f"stall_loop: value is the stall in seconds, expected (0, {MAX_STALL_S}], got {seconds:g}")
    time.sleep(seconds)
    return {"stalled_s": seconds}
