"""Faults that drill the safety layers (scarabd.safety) on the emulator world.

    inject servo_overheat --target LF.femur --value 68   the servo's temperature jumps to 68 C
                                                         (it then cools with the thermal model)
    inject servo_dead --target RM.tibia                  the servo goes limp and stops answering
    inject lift --value 0.1                              the trunk is picked up 0.1 m and held
                                                         there (value 0: let go, it drops back)

They act on the world behind `--hal emulator` (hal.emulator.realtime_hal.WorldRealtimeHAL); on other
HALs they are refused with a clear error. Registered with scarabd.fault_injection via
FAULT_MODULES; they run on the control thread at a tick boundary.
"""
from __future__ import annotations

from scarabd.fault_injection import FaultContext, fault
from scarabd.safety import AX12_SHUTDOWN_C, parse_joint

MAX_LIFT_M = 0.5


def _world_hal(ctx: FaultContext, name: str):
    if ctx.hal.kind != "emulator":
        raise ValueError(f"{name}: needs the emulator world (scarabd --hal emulator), not --hal {ctx.hal.kind}")
    return ctx.hal


def _joint(args: dict, name: str) -> int:
    try:
        return parse_joint(args["target"])
    except ValueError as exc:
        raise ValueError(f"{name}: --target {exc}") from None


@fault("servo_overheat", "set the temperature of servo --target LEG.JOINT to --value C (20-80)")
def _servo_overheat(ctx: FaultContext, args: dict) -> dict:
    hal = _world_hal(ctx, "servo_overheat")
    j = _joint(args, "servo_overheat")
    celsius = float(args["value"])
    if not 20.0 <= celsius <= 80.0:
        raise ValueError(f"servo_overheat: --value is a temperature in C, expected 20-80, got {celsius:g}")
    hal.world.servos.temperature[j] = celsius
    return {"joint": args["target"], "temperature_c": celsius, "ax12_shutdown_c": AX12_SHUTDOWN_C}


@fault("servo_dead", "servo --target LEG.JOINT goes limp and never answers again")
def _servo_dead(ctx: FaultContext, args: dict) -> dict:
    hal = _world_hal(ctx, "servo_dead")
    j = _joint(args, "servo_dead")
    hal.kill(j)
    return {"joint": args["target"]}


@fault("lift", "pick the robot up by --value m (0-0.5) and hold it in the air; 0 lets it go")
def _lift(ctx: FaultContext, args: dict) -> dict:
    world = _world_hal(ctx, "lift").world
    height = float(args["value"])
    if not 0.0 <= height <= MAX_LIFT_M:
        raise ValueError(f"lift: --value is the lift in m, expected 0-{MAX_LIFT_M:g}, got {height:g}")
    force = world.lift(height)
    if height == 0.0:
        return {"lifted_m": 0.0}
    return {"lifted_m": height, "force_n": round(force, 3)}
