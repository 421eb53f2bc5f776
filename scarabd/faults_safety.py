"""Faults that drill the safety layers (scarabd.safety) on the emulator world.

    inject servo_overheat --target LF.femur --value 68   the servo's temperature jumps to 68 C
                                                         (it then cools with the thermal model)
    inject servo_dead --target RM.tibia                  the servo goes limp and stops answering
                                                         (until `inject clear --target RM.tibia`)
    inject lift --value 0.1                              a hand picks the trunk up 0.1 m and
                                                         holds it there (value 0: sets it down)
    inject flip                                          the robot is turned over where it is:
                                                         onto its back, or back onto its feet

They act on the world behind `--hal emulator` through its HAL's drill methods (kill, revive,
lift, flip, set_temperature: hal.emulator.world_process.WorldProcessHAL, or in-process
hal.emulator.realtime_hal.WorldRealtimeHAL); on other HALs they are refused with a clear error.
Registered with scarabd.fault_injection via FAULT_MODULES; they run on the control thread at a
tick boundary.
"""
from __future__ import annotations

from scarabd.fault_injection import FaultContext, clears, fault
from gait.robot import N_JOINTS, joint_name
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
    hal.set_temperature(j, celsius)
    return {"joint": args["target"], "temperature_c": celsius, "ax12_shutdown_c": AX12_SHUTDOWN_C}


@fault("servo_dead", "servo --target LEG.JOINT goes limp and never answers again")
def _servo_dead(ctx: FaultContext, args: dict) -> dict:
    hal = _world_hal(ctx, "servo_dead")
    j = _joint(args, "servo_dead")
    hal.kill(j)
    return {"joint": args["target"]}


@clears("servos: LEG.JOINT (servo_dead)")
def _clear_dead_servos(ctx: FaultContext, target: str) -> list[str] | None:
    """A dead servo answers again; the daemon finds it (`servo_found`) and `stand` is accepted."""
    if target == "all":
        if ctx.hal is None or ctx.hal.kind != "emulator":
            return []
        joints = range(N_JOINTS)  # revive() is False for a servo that was not dead
    else:
        try:
            joints = [parse_joint(target)]
        except ValueError:
            return None  # not a servo: another module's target
        _world_hal(ctx, "clear")
    return [f"servo_dead on {joint_name(j)} (answers again; stand once servo_found is announced)"
            for j in joints if ctx.hal.revive(j)]


@fault("lift", "pick the robot up by --value m (0-0.5) and hold it in the air; 0 sets it down")
def _lift(ctx: FaultContext, args: dict) -> dict:
    hal = _world_hal(ctx, "lift")
    height = float(args["value"])
    if not 0.0 <= height <= MAX_LIFT_M:
        raise ValueError(f"lift: --value is the lift in m, expected 0-{MAX_LIFT_M:g}, got {height:g}")
    force = hal.lift(height)
    if height == 0.0:
        return {"lifted_m": 0.0, "ctl_tick": ctx.supervisor.ctl.tick}
    return {"lifted_m": height, "force_n": round(force, 3), "ctl_tick": ctx.supervisor.ctl.tick}


@fault("flip", "turn the robot over where it is: onto its back, or (flipped) back onto its feet")
def _flip(ctx: FaultContext, args: dict) -> dict:
    upside_down = _world_hal(ctx, "flip").flip()
    return {"upside_down": upside_down, "ctl_tick": ctx.supervisor.ctl.tick}
