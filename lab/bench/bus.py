"""How fast the servo bus runs: `bench_bus()` -> a `scarab-bench-bus/1` result dict.

Two measurements, the emulator always in its own process (as `scarab emulate` runs beside the
daemon; sharing an interpreter would make the host and the emulator fight over one GIL):

* `single_bus`: one bus of all 18 servos, one cycle = READ of every servo + one SYNC_WRITE of
  the goals, straight through `DynamixelBus`, the median and p99 over many cycles beside the
  wire-time model at 1 Mbps, Return Delay 0 (`hal.protocol1.wire_time_model`, ~3.9 ms), with
  the emulator's wire timing on (replies as late as on a real wire) and off (as fast as the
  pty goes);
* `tick`: the robot's two buses in parallel through `DynamixelHAL` and its tick schedule, a
  tripod swing pattern, ticks paced at 100 Hz: read() + write() per tick and each bus's own
  cycle, which must fit the 10 ms tick with margin; beside it the schedule's estimate for a
  real FTDI adapter (~1 ms per READ) for every gait.
"""
from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import platform
import statistics
import sys
import time
from importlib import metadata
from typing import Callable

from gait.patterns import GAIT_NAMES, gait_pattern
from gait.robot import Robot, load_robot
from hal.bus_schedule import FTDI, PTY, BusSchedule
from hal.protocol1 import wire_time_model

SCHEMA = "scarab-bench-bus/1"
TICK_S = 0.01
SWING_TICKS = 30  # ticks per tripod frame in the tick benchmark (~a swing)


def one_bus(robot: Robot) -> Robot:
    """The robot with every leg on its first bus: 18 servos on one chain."""
    first = robot.buses[0]
    legs = tuple(dataclasses.replace(leg, bus=first.name) for leg in robot.legs)
    return dataclasses.replace(robot, buses=(first,), legs=legs)


def _serve_emulator(conn, single_bus: bool, wire_timing: bool) -> None:
    """Child process: serve the emulated robot until the parent says stop."""
    from hal.emulator.emulate import EmulatedRobot

    robot = load_robot()
    with EmulatedRobot(one_bus(robot) if single_bus else robot, world="block", wire_timing=wire_timing) as emu:
        conn.send((emu.paths, emu.ids))
        conn.recv()


@contextlib.contextmanager
def emulator_process(single_bus: bool = False, wire_timing: bool = True, start_timeout: float = 120.0):
    """(paths, ids) of an emulated robot served by a child process for the `with` block."""
    ctx = multiprocessing.get_context("spawn")  # no fork of a threaded parent
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_serve_emulator, args=(child, single_bus, wire_timing), daemon=True)
    proc.start()
    try:
        if not parent.poll(start_timeout):
            raise RuntimeError(f"the emulator process did not start within {start_timeout:g} s")
        yield parent.recv()
    finally:
        with contextlib.suppress(OSError, BrokenPipeError):
            parent.send("stop")
        proc.join(10)
        if proc.is_alive():
            proc.terminate()
            proc.join(5)


def _stats_ms(values: list[float]) -> dict:
    ordered = sorted(values)
    p99 = ordered[min(len(ordered) - 1, int(round(0.99 * (len(ordered) - 1))))]
    return {"median_ms": 1e3 * statistics.median(ordered), "p99_ms": 1e3 * p99, "max_ms": 1e3 * ordered[-1],
            "mean_ms": 1e3 * statistics.fmean(ordered), "n": len(ordered)}


def _single_bus(cycles: int, read_bytes: int, wire_timing: bool, progress: Callable[[], None]) -> dict:
    from hal.dynamixel import DynamixelBus

    with emulator_process(single_bus=True, wire_timing=wire_timing) as (paths, ids):
        (name,) = paths
        servo_ids = ids[name]
        with DynamixelBus(paths[name], servo_ids) as bus:  # production timeouts: 3 ms per packet
            read = bus.read_positions if read_bytes == 2 else bus.read_states
            hold = {i: s.position for i, s in bus.read_positions().items() if s.position is not None}
            for _ in range(20):  # warm-up
                read()
                bus.write_goals(hold)
            times, good = [], 0
            for k in range(cycles):
                t0 = time.perf_counter()
                samples = read()
                bus.write_goals(hold)
                times.append(time.perf_counter() - t0)
                good += sum(s.ok for s in samples.values())
                if k % 100 == 0:
                    progress()
    model = wire_time_model(len(servo_ids), read_bytes)
    out = _stats_ms(times)
    out.update({"servos": len(servo_ids), "read_bytes": read_bytes, "emulated_wire_timing": wire_timing,
                "wire_model_ms": 1e3 * model, "ratio_to_wire_model": statistics.median(times) / model,
                "good_reads_fraction": good / (cycles * len(servo_ids))})
    return out


def _tick(ticks: int, progress: Callable[[], None]) -> dict:
    from hal.dynamixel_hal import DynamixelHAL

    tripod = gait_pattern("tripod")
    with emulator_process() as (paths, _):
        hal = DynamixelHAL(load_robot(), paths, timing=PTY)  # the robot the emulator serves
        hal.open()
        try:
            hal.torque(True)
            goals = hal.read().position
            reads, writes, per_bus = [], [], {name: [] for name in paths}
            deadline = time.perf_counter()
            for k in range(ticks):
                deadline += TICK_S
                hal.set_swinging(tripod.swinging(k // SWING_TICKS))
                t0 = time.perf_counter()
                hal.read()
                t1 = time.perf_counter()
                hal.write(goals)
                t2 = time.perf_counter()
                reads.append(t1 - t0)
                writes.append(t2 - t1)
                if k:  # the previous tick's reads + goal write, timed on each bus thread (FIFO)
                    for name, st in hal.bus_stats().items():
                        per_bus[name].append(st.last_cycle_s)
                if k % 100 == 0:
                    progress()
                time.sleep(max(0.0, deadline - time.perf_counter()))
            stats = hal.bus_stats()
        finally:
            hal.close()
    cycle = _stats_ms([r + w for r, w in zip(reads, writes)])
    budget_ms = 1e3 * BusSchedule({0: [0]}, PTY, tick_s=TICK_S).budget_s  # what the schedule plans with
    return {
        "ticks": ticks, "tick_ms": 1e3 * TICK_S, "timing_model": dataclasses.asdict(PTY), "swing": "tripod",
        "read": _stats_ms(reads), "write": _stats_ms(writes), "cycle": cycle,
        "buses": {name: {**_stats_ms(v), "timeouts": stats[name].timeouts, "corrupt": stats[name].corrupt,
                         "over_budget": stats[name].over_budget, "deferred": stats[name].deferred}
                  for name, v in per_bus.items()},
        "budget_ms": budget_ms,
        "margin_ms": 1e3 * TICK_S - cycle["p99_ms"],
        "fits_tick": cycle["p99_ms"] <= budget_ms,  # p99 of read + write within the planned budget
    }


def schedule_model(robot: Robot, timing=FTDI, ticks: int = 600) -> dict:
    """The schedule's estimated tick cycle (max over the buses, run in parallel) per gait."""
    legs_by_bus: dict[str, dict[int, list[int]]] = {}
    for leg in robot.legs:
        legs_by_bus.setdefault(leg.bus, {})[leg.index] = [leg.index * 3 + j for j in range(3)]
    out = {}
    for gait in GAIT_NAMES:
        pattern = gait_pattern(gait)
        schedules = [BusSchedule(legs, timing) for legs in legs_by_bus.values()]
        cycles = [max(s.plan(k, pattern.swinging(k // SWING_TICKS)).estimated_s for s in schedules)
                  for k in range(1, ticks + 1)]
        out[gait] = {"max_ms": 1e3 * max(cycles), "mean_ms": 1e3 * statistics.fmean(cycles),
                     "fits_tick": max(cycles) <= schedules[0].budget_s + 1e-12}
    n = max(len(legs) * 3 for legs in legs_by_bus.values())
    full = n * timing.transaction_s + timing.sync_write_s(n)  # the busiest bus, no schedule
    return {"timing": dataclasses.asdict(timing), "budget_ms": 1e3 * schedules[0].budget_s, "buses": len(legs_by_bus),
            "gaits": out, "every_servo_every_tick_ms": 1e3 * full}


def machine() -> dict:
    def version(dist):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "python": sys.version.split()[0], "load_average": list(os.getloadavg()),
            "dynamixel_sdk": version("dynamixel-sdk"), "pyserial": version("pyserial")}


def bench_bus(cycles: int = 1000, ticks: int = 600, progress: Callable[[float], None] | None = None) -> dict:
    """Run both benchmarks on the default robot (see the module doc); ~40 s on an idle machine.
    progress(fraction) is called now and then."""
    if cycles < 10 or ticks < 10:
        raise ValueError("bench_bus: cycles and ticks must be >= 10")
    steps = 3 * (cycles // 100 + 1) + ticks // 100 + 1
    done = 0

    def step() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(min(1.0, done / steps))

    before = machine()
    single = {
        "wire_timing": _single_bus(cycles, 2, True, step),
        "no_wire_timing": _single_bus(cycles, 2, False, step),
        "wire_timing_8_byte_reads": _single_bus(cycles, 8, True, step),
    }
    tick = _tick(ticks, step)
    after = machine()
    return {
        "schema": SCHEMA,
        "single_bus": single,
        "tick": tick,
        "ftdi_schedule_model": schedule_model(load_robot()),
        "machine": {**before, "load_average_after": after["load_average"]},
    }


def format_summary(result: dict) -> str:
    """A few lines for the terminal."""
    s = result["single_bus"]["wire_timing"]
    n = result["single_bus"]["no_wire_timing"]
    t = result["tick"]
    m = result["ftdi_schedule_model"]
    worst = max(g["max_ms"] for g in m["gaits"].values())
    return "\n".join([
        f"18 servos, one bus, read + sync write: median {s['median_ms']:.2f} ms, p99 {s['p99_ms']:.2f} ms "
        f"(wire model {s['wire_model_ms']:.2f} ms, x{s['ratio_to_wire_model']:.2f}); without emulated wire timing "
        f"{n['median_ms']:.2f} / {n['p99_ms']:.2f} ms",
        f"tick, 2 buses in parallel (HAL read + write): median {t['cycle']['median_ms']:.2f} ms, "
        f"p99 {t['cycle']['p99_ms']:.2f} ms of {t['tick_ms']:.0f} ms",
        f"FTDI model (1 ms per READ): worst tick {worst:.2f} ms over {', '.join(m['gaits'])} "
        f"(budget {m['budget_ms']:.1f} ms; every servo every tick would be {m['every_servo_every_tick_ms']:.1f} ms)",
    ])
