"""DynamixelHAL through the unmodified dynamixel-sdk against the world-backed emulator on ptys.

The emulator shares this process (and a loaded machine) with the HAL, so the driver gets a
generous packet timeout and nothing here asserts timing; `scarab bench bus` measures it.
"""
import contextlib
import time

import numpy as np
import pytest

from gait.robot import load_robot
from hal.ax12 import RAD_PER_TICK
from hal.bus_schedule import FTDI, BusTiming
from hal.dynamixel import DynamixelBus
from hal.dynamixel_hal import (
    DynamixelHAL,
    DynamixelHALError,
    RecoveryPolicy,
    SelfCheckFailed,
    angle_limit_ticks,
    ram_settings,
)
from hal.emulator.emulate import EmulatedRobot
from hal.protocol1 import ErrorBit

ROBOT = load_robot()
FAST = BusTiming(transaction_s=0.25e-3, timeout_s=1e-3)  # plans every joint every tick
# Plans 7 reads a 20 ms tick, as FTDI does a 10 ms one, but leaves the tick's limit (17 ms) out
# of reach of the in-process emulator's reads (~1-1.5 ms here): for what the plan decides
SLOW_PLAN = dict(timing=BusTiming(transaction_s=2e-3, timeout_s=6e-3), tick_s=0.02)
LR_FEMUR = 7  # joint index of servo ID 10 (left bus)


@contextlib.contextmanager
def robot_on_ptys(world="block", faults=None, open_hal=True, **hal_kw):
    # Every joint is planned every tick (FAST), and a 50 ms tick's budget is one no loaded host
    # exceeds: the clock never puts a read off here unless a test asks for the 10 ms tick
    kw = dict(timing=FAST, packet_timeout_ms=50.0, reprobe_every=5, tick_s=0.05)
    kw.update(hal_kw)
    with EmulatedRobot(ROBOT, world=world, faults=faults) as emu:
        hal = DynamixelHAL(ROBOT, emu.paths, **kw)
        try:
            if open_hal:
                hal.open()
            yield emu, hal
        finally:
            hal.close()


def ticks(hal, n, goals=None, period=0.01):
    samples = []
    for _ in range(n):
        samples.append(hal.read())
        if goals is not None:
            hal.write(goals)
        time.sleep(period)
    return samples


def slow_every_read(hal, extra_s):
    """Every servo read on every bus takes extra_s longer (a slow adapter or host)."""
    for worker in hal._workers.values():
        read = worker.bus.read
        worker.bus.read = lambda *a, _read=read, **k: (time.sleep(extra_s), _read(*a, **k))[1]


def until(hal, predicate, timeout=20.0, goals=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = ticks(hal, 1, goals)[0]
        if predicate(s):
            return s
    raise AssertionError("condition not reached")


def test_read_positions_match_the_worlds_joint_angles_within_quantisation():
    with robot_on_ptys() as (emu, hal):
        hal.torque(True)  # hold the pose: nothing moves between the read and the look
        ticks(hal, 30)
        # Every read matches the world, and five of them read every joint afresh. A loaded host
        # can put a reply past its packet timeout (that joint is not ok until its next read) or
        # a read past the tick's limit (that joint waits a tick): such a read is not one of the
        # five, and its stale joints still match, the pose being held.
        complete, deadline = 0, time.monotonic() + 30.0
        while complete < 5:
            assert time.monotonic() < deadline, f"only {complete} reads of every joint in 30 s"
            s = hal.read()
            with emu.lock:
                q = emu.world.true_positions()
            assert s.position.shape == (18,)
            assert np.abs(s.position - q).max() <= 1.5 * RAD_PER_TICK
            complete += bool(s.ok.all() and (s.age == 0).all())
        assert hal.self_check_reports["left"].ok and hal.self_check_reports["right"].ok


def test_goals_written_move_the_worlds_joints():
    with robot_on_ptys() as (emu, hal):
        start = hal.read().position
        hal.torque(True)
        goals = start.copy()
        goals[0::3] += 0.3  # every coxa
        goals[1::3] -= 0.2  # every femur
        # Reached and settled: 10 reads in a row within 0.03 rad. The first read within it may
        # come while a joint still swings through the goal (the AX-12's 4 % overshoot), and
        # the world's joint has moved on by the time it is looked at.
        near = [0]

        def settled(s) -> bool:
            near[0] = near[0] + 1 if np.abs(s.position - goals).max() < 0.03 else 0
            return near[0] >= 10

        until(hal, settled, goals=goals)
        with emu.lock:
            q = emu.world.true_positions()
        assert np.abs(q - goals).max() < 0.04
        assert np.abs(q - start)[0::3].min() > 0.25  # they really moved


def test_dropped_and_corrupted_replies_leave_stale_flagged_samples_and_are_counted():
    def counts(emu, hal):  # (drops, corrupted) by the emulator; (timeouts, corrupt) by the HAL
        with emu.lock:
            fates = [sum(c.stats[f"reply_{k}"] for c in emu.chains.values()) for k in ("drop", "corrupt")]
        stats = hal.bus_stats().values()
        return np.array(fates + [sum(s.timeouts for s in stats), sum(s.corrupt for s in stats)])

    with robot_on_ptys(faults="drop=0.01,corrupt=0.01,seed=2") as (emu, hal):
        hal.torque(True)
        goals = hal.read().position
        before = counts(emu, hal)  # the self-check saw some too
        samples = ticks(hal, 250, goals, period=0.0)
        drops, corrupt, timeouts, corrupt_seen = counts(emu, hal) - before
        stats = hal.bus_stats()
    assert drops > 0 and corrupt > 0
    assert timeouts >= drops and corrupt_seen == corrupt  # a starved emulator may add a timeout
    assert all(s.lost == () for s in stats.values())
    stale = np.array([s.age > 0 for s in samples])
    assert stale.sum() >= 0.5 * (drops + corrupt)  # each bad reply leaves its joint a tick old
    # and nothing else does, but the reads the clock put off (a 50 ms timeout, or a host so
    # loaded that the reads themselves run past the bus budget): every stale sample is explained
    cuts = sum(s.cut for s in stats.values())
    assert stale.sum() <= timeouts + corrupt_seen + cuts
    for s in samples:
        assert np.isfinite(s.position).all()
        assert (s.age[~s.ok] > 0).all()  # a joint is only ever not-ok with a stale value


def test_a_missing_servo_is_not_ok_within_one_tick_and_the_others_are_unaffected():
    def totals():  # (replies lost, reads cut) on both buses
        stats = hal.bus_stats().values()
        return sum(st.timeouts + st.corrupt for st in stats), sum(st.cut for st in stats)

    with robot_on_ptys(lost_after=3) as (emu, hal):
        until(hal, lambda s: s.ok.all() and (s.age == 0).all())  # every joint read this tick
        failed0, cut0 = totals()
        with emu.lock:
            emu.chains["left"].servo(10).missing = True
        silences = []  # servo 10's reads from here on, each a lost reply in the left bus's count
        bus = hal._workers["left"].bus
        read = bus.read

        def watched(servo_id, *a, **k):
            if servo_id == 10:
                silences.append(servo_id)
            return read(servo_id, *a, **k)

        bus.read = watched
        cuts = hal.bus_stats()["left"].cut
        cut_before = cut0  # reads cut before the tick looked at
        s = hal.read()
        extra = 0
        while s.ok[LR_FEMUR] and extra < 3:  # its read put off by a loaded host's clock: counted as a cut
            extra += 1
            cut_before = totals()[1]
            s = hal.read()
        assert extra == 0 or hal.bus_stats()["left"].cut > cuts, "a tick without its read and no cut counted"
        # (age 1, or 2 if a loaded host's clock cut its previous read short)
        assert not s.ok[LR_FEMUR] and s.age[LR_FEMUR] >= 1
        assert s.misses[LR_FEMUR] == 1  # failed reads in a row: what "lost" is decided on
        # the others answer; a read the timeout pushed past the bus budget waits one tick. A
        # loaded host can lose a reply of theirs too: every such joint not ok, and every tick one
        # waits longer, is a lost reply of the others (the buses' count less servo 10's) or a cut
        others_lost = totals()[0] - failed0 - len(silences)
        assert (~np.delete(s.ok, LR_FEMUR)).sum() <= others_lost
        assert np.delete(s.age, LR_FEMUR).max() <= 1 + others_lost + cut_before - cut0
        # lost after 3 silences in a row: 3 ticks, more if the clock cuts its reads short
        s = until(hal, lambda s: hal.bus_stats()["left"].lost != ())
        stats = hal.bus_stats()
        assert stats["left"].lost == (10,) and stats["right"].lost == ()
        others_lost = totals()[0] - failed0 - len(silences)
        assert s.misses[LR_FEMUR] >= 3 and np.delete(s.misses, LR_FEMUR).sum() <= others_lost
        assert hal.health()[LR_FEMUR].lost
        with emu.lock:
            emu.chains["left"].servo(10).missing = False
        until(hal, lambda s: s.ok.all())  # found again by a re-probe
        assert hal.bus_stats()["left"].reprobes >= 1 and hal.bus_stats()["left"].lost == ()


def test_an_overheated_servo_is_reported_shut_down_in_health():
    with robot_on_ptys(recovery=RecoveryPolicy(cooldown_s=0.1)) as (emu, hal):
        hal.torque(True)
        goals = hal.read().position
        with emu.lock:
            emu.world.servos.temperature[LR_FEMUR] = 85.0
        until(hal, lambda s: hal.health()[LR_FEMUR].temperature is not None
              and hal.health()[LR_FEMUR].temperature > 70 and hal.health()[LR_FEMUR].shutdown, goals=goals)
        h = hal.health()[LR_FEMUR]
        assert (h.joint, h.bus, h.id) == ("LR.femur", "left", 10)
        assert "overheat" in h.errors and not h.lost
        assert hal.bus_stats()["left"].shutdowns == 1
        assert [x.joint for x in hal.health() if x.shutdown] == ["LR.femur"]
        ticks(hal, 20, goals)
        assert hal.health()[LR_FEMUR].recoveries == 0  # still hot: it stays off
        with emu.lock:
            assert emu.chains["left"].servo(10).get("torque_limit") == 0


def test_an_overload_shutdown_is_recovered_after_the_cooldown():
    with robot_on_ptys(recovery=RecoveryPolicy(cooldown_s=0.2)) as (emu, hal):
        hal.torque(True)
        goals = hal.read().position
        with emu.lock:  # the firmware latches an overload (one present at start-up fails the self-check)
            emu.chains["left"].servo(10).latched |= ErrorBit.OVERLOAD
        until(hal, lambda s: hal.health()[LR_FEMUR].shutdown, goals=goals)
        assert "overload" in hal.health()[LR_FEMUR].errors
        until(hal, lambda s: hal.health()[LR_FEMUR].recoveries == 1, goals=goals)
        until(hal, lambda s: not hal.health()[LR_FEMUR].shutdown and hal.health()[LR_FEMUR].error == 0, goals=goals)
        assert hal.bus_stats()["left"].recoveries == 1
        with emu.lock:
            assert emu.chains["left"].servo(10).get("torque_limit") == ram_settings(ROBOT).torque_limit


def test_a_brownout_is_detected_and_the_ram_settings_and_torque_are_sent_again():
    with robot_on_ptys(health_period_s=0.2) as (emu, hal):
        hal.torque(True)
        goals = hal.read().position

        def torque_everywhere():
            with emu.lock:
                return all(s.get("torque_enable") == 1 for c in emu.chains.values() for s in c.servos)

        ticks(hal, 3, goals)
        assert torque_everywhere()
        with emu.lock:  # one supply: both buses lose power (the `brownout@T` fault does this)
            for chain in emu.chains.values():
                chain.brownout()
        assert not torque_everywhere()
        until(hal, lambda s: torque_everywhere(), goals=goals)
        assert sum(s.ram_reapplied for s in hal.bus_stats().values()) >= 1


def test_the_self_check_refuses_a_servo_reset_to_id_1():
    with robot_on_ptys(faults="idreset=4", open_hal=False) as (emu, hal):
        with pytest.raises(SelfCheckFailed) as err:
            hal.open()
        text = str(err.value)
        assert text.startswith("robot not fit to start: servo self-check failed on bus left\n")
        assert "no answer from ID(s) 4" in text and "factory ID 1 (probably ID 4)" in text
        assert not err.value.reports["left"].ok and err.value.reports["right"].ok
        assert not hal.is_open
        with pytest.raises(DynamixelHALError, match="not open"):
            hal.read()


def test_the_self_check_refuses_a_missing_servo_and_a_bad_port_is_named():
    with robot_on_ptys(faults="missing=13", open_hal=False) as (emu, hal):
        with pytest.raises(SelfCheckFailed, match="bus right") as err:
            hal.open()
        assert "no answer from ID(s) 13" in str(err.value)
    hal = DynamixelHAL(ROBOT, {"left": "/nonexistent/left", "right": "/nonexistent/right"})
    with pytest.raises(DynamixelHALError, match="servo bus left: cannot open servo port /nonexistent/left"):
        hal.open()


def test_ports_must_cover_the_buses_of_the_robot():
    with pytest.raises(ValueError, match=r"no port for bus 'right' \(legs RF, RM, RR\)"):
        DynamixelHAL(ROBOT, {"left": "/dev/null"})
    with pytest.raises(ValueError, match="no legs on bus"):
        DynamixelHAL(ROBOT, {"left": "a", "right": "b", "middle": "c"})
    with pytest.raises(ValueError, match="cannot hold one read"):
        DynamixelHAL(ROBOT, {"left": "a", "right": "b"}, timing=BusTiming(transaction_s=0.009))


def test_swinging_legs_are_read_every_tick_on_a_slow_bus():
    """When only 7 reads fit a tick (FTDI at 10 ms, SLOW_PLAN here): the swinging legs get them first."""
    with robot_on_ptys(**SLOW_PLAN) as (emu, hal):
        hal.set_swinging({0, 2, 4})  # a tripod frame: LF and LR on the left bus, RM on the right
        swing = [0, 1, 2, 6, 7, 8, 12, 13, 14]
        samples = ticks(hal, 20)
        ages = np.array([s.age for s in samples[1:]])
        # every swinging joint is read every tick: fresh, unless a reply was lost (on a loaded
        # host a reply can miss even the 50 ms timeout; the driver counts each one) or a slow
        # tick reached the tick's limit before it
        lost = sum(st.timeouts + st.corrupt for st in hal.bus_stats().values())
        limit_cut = sum(st.limit_cut for st in hal.bus_stats().values())
        assert (ages[:, swing] > 0).sum() <= lost + limit_cut
        # a lost reply leaves its joint not-ok until its next read: one tick for a swinging joint
        # (one more for each of its next reads the tick's limit cut), until its turn comes round
        # again for a stance one
        not_ok = np.array([~s.ok for s in samples[1:]])
        assert not_ok[:, swing].sum() <= lost + limit_cut
        assert not_ok.sum() <= lost * (1 + int(ages.max()))
        assert ages[:, [3, 4, 5]].max() >= 1  # LM (stance) waits its turn on the busy left bus
        # a stance joint waits at most 4 ticks for its turn; a lost reply or a read the tick's
        # limit cut (a loaded host) makes a joint's wait one tick longer each
        assert ages.max() <= 4 + lost + limit_cut
        assert all(st.deferred == 0 for st in hal.bus_stats().values())
        with pytest.raises(ValueError, match="indices 0..5"):
            hal.set_swinging({6})


def test_goals_are_validated_and_clipped_and_close_turns_torque_off():
    with robot_on_ptys() as (emu, hal):
        hal.torque(True)
        with pytest.raises(ValueError, match="shape"):
            hal.write(np.zeros(17))
        with pytest.raises(ValueError, match="non-finite"):
            hal.write(np.full(18, np.nan))
        hal.write(np.full(18, 5.0))  # far beyond every joint limit
        hal.read()
        limits = angle_limit_ticks(hal.joint_map)
        with emu.lock:
            for name, chain in emu.chains.items():
                for j, servo in zip(emu.joints[name], chain.servos):
                    assert servo.get("goal_position") in limits[j]  # at a limit, not refused
        hal.close()

        def torque_off():  # the SYNC_WRITE is in the pty; the emulator takes it in its own time
            with emu.lock:
                return all(s.get("torque_enable") == 0 for c in emu.chains.values() for s in c.servos)

        deadline = time.monotonic() + 10
        while not torque_off() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert torque_off()
        hal.close()  # twice is fine


def test_bench_bus_runs_and_reports_the_schema():
    from lab.bench.bus import bench_bus, format_summary

    fractions = []
    r = bench_bus(cycles=30, ticks=30, progress=fractions.append)
    assert r["schema"] == "scarab-bench-bus/1"
    s = r["single_bus"]["wire_timing"]
    assert s["servos"] == 18 and s["wire_model_ms"] == pytest.approx(3.9, abs=0.01)
    assert s["median_ms"] > 0 and s["ratio_to_wire_model"] > 0 and s["good_reads_fraction"] > 0.5
    assert set(r["tick"]["buses"]) == {"left", "right"} and r["tick"]["cycle"]["n"] == 30
    assert r["machine"]["cpu_count"] and fractions and fractions[-1] <= 1.0
    assert "wire model 3.90 ms" in format_summary(r)


def test_a_robot_left_holding_torque_is_not_dropped_at_open():
    """A daemon killed with the robot up (watchdog, crash) leaves every servo torqued at its
    last goal; the next open() must not turn torque off under it: the robot stays up."""
    from hal.emulator.world import standing_pose

    with robot_on_ptys(world="flat", open_hal=False) as (emu, hal):
        stand = hal.joint_map.to_ticks(standing_pose(ROBOT))
        for bus in {leg.bus for leg in ROBOT.legs}:  # the previous daemon: stood up, then died
            ids = [int(hal.joint_map.ids[j]) for j in range(18) if ROBOT.legs[j // 3].bus == bus]
            with DynamixelBus(emu.paths[bus], ids, packet_timeout_ms=50.0) as raw:
                raw.write_goals({int(hal.joint_map.ids[j]): int(stand[j]) for j in range(18)
                                 if int(hal.joint_map.ids[j]) in ids})
                raw.set_torque(True)
        time.sleep(3.0)  # the robot stands up in the world
        with emu.lock:
            up = float(emu.world.trunk_position()[2])
        hal.open()
        assert hal.held_at_open and hal.torque_on
        ticks(hal, 100)  # a second of the new run
        with emu.lock:
            assert all(s.get("torque_enable") == 1 for c in emu.chains.values() for s in c.servos)
            # still up: the daemon's softer compliance may let it settle a few mm; dropped, the
            # trunk would be on the ground (~0.03 m, against ~0.09 m standing)
            assert float(emu.world.trunk_position()[2]) > up - 0.015


def test_a_robot_found_limp_stays_limp_at_open():
    with robot_on_ptys() as (emu, hal):
        assert not hal.held_at_open and not hal.torque_on
        with emu.lock:
            assert all(s.get("torque_enable") == 0 for c in emu.chains.values() for s in c.servos)


def test_a_late_bus_leaves_stance_reads_for_the_next_tick_but_never_swing_reads():
    """Timeouts (here 1 reply in 5 dropped, 6 ms each) would push the bus past its budget and
    the tick past its deadline: the stance reads left are cut and come first next tick. (No
    servo is declared lost here: that has its own rules, tested above.)"""
    with robot_on_ptys(faults="drop=0.2,seed=2", timing=FTDI, tick_s=0.01, packet_timeout_ms=6.0,
                       lost_after=1000) as (emu, hal):
        hal.set_swinging({0, 2, 4})
        samples = ticks(hal, 60)
        stats = hal.bus_stats()
        assert sum(st.cut for st in stats.values()) > 0
        # swing reads are cut only at the tick's limit: a swinging joint is stale only when its
        # own reply was lost or the timeouts before it left no time for it
        swing = [0, 1, 2, 6, 7, 8, 12, 13, 14]
        ages = np.array([s.age for s in samples[1:]])
        assert (ages[:, swing] > 0).sum() <= sum(st.timeouts + st.corrupt + st.limit_cut for st in stats.values())
        assert all(st.deferred == 0 for st in stats.values())


def test_a_bus_slower_than_planned_puts_stance_reads_off_instead_of_overrunning():
    """Every read here takes 2 ms longer than it would (a slow adapter): the bus measures that,
    and stance reads that would end past the budget wait for the next tick. Swing reads are never
    put off, and no stance joint waits longer than MAX_CUT_WAIT ticks for its turn. At 2 ms the
    9 reads of a bus take >= 18 ms, past the 15 ms budget (75 % of the 20 ms tick) on any host;
    at 1 ms a fast host's pty fitted them (1.75 ms a read, 14 ms a tick) and nothing was cut."""
    from hal.bus_worker import MAX_CUT_WAIT

    # (the tick's limit moved to its end: this is about the budget, which cuts stance reads only)
    with robot_on_ptys(**SLOW_PLAN, limit=1.0, packet_timeout_ms=50.0, lost_after=1000) as (emu, hal):
        slow_every_read(hal, 0.002)
        hal.set_swinging({0, 2, 4})
        samples = ticks(hal, 40)
        stats = hal.bus_stats()
        assert all(st.cut > 0 for st in stats.values())
        assert all(st.read_s > 0.002 for st in stats.values())  # it measured its own bus
        ages = np.array([s.age for s in samples[5:]])
        swing = [0, 1, 2, 6, 7, 8, 12, 13, 14]
        # swing reads are put off only by the tick's limit (a stance joint kept waiting goes first)
        assert (ages[:, swing] > 0).sum() <= sum(st.limit_cut for st in stats.values())
        stance = [j for j in range(18) if j not in swing]
        # ticks since a stance joint's last read: at most MAX_CUT_WAIT put-offs, plus the tick
        # it is read in (the sample's age counts ticks, so waiting 4 shows as age <= 5), plus a
        # tick for each read the tick's limit cut (a loaded host: the budget did not)
        limit_cut = sum(st.limit_cut for st in stats.values())
        assert ages[:, stance].max() <= MAX_CUT_WAIT + 1 + limit_cut


def test_no_read_outlasts_the_ticks_limit_a_silent_servo_is_still_found_lost():
    """A servo that stops answering, with a packet timeout (50 ms) far longer than the tick: its
    read waits only until the tick's limit (8.5 ms of 10), so the read phase never turns one
    silence into five missed deadlines; the silences still add up to "lost". What is checked is
    the wait each silent read was given and the one the driver armed, not the wall time, which a
    loaded host stretches at will."""
    with robot_on_ptys(timing=FTDI, tick_s=0.01, packet_timeout_ms=50.0, lost_after=3) as (emu, hal):
        worker = hal._workers["left"]
        port, read, arm = worker.bus._port, worker.bus.read, worker.bus._port.setPacketTimeout
        armed = []  # per read of the silent servo: (the cap the HAL gave, the timeouts armed)

        def arming(length):
            arm(length)
            if armed and isinstance(armed[-1][1], list):
                armed[-1][1].append(port.packet_timeout)

        def watched(servo_id, *a, **k):
            if servo_id != 10:
                return read(servo_id, *a, **k)
            armed.append((k.get("timeout_ms"), []))
            try:
                return read(servo_id, *a, **k)
            finally:
                armed[-1] = (armed[-1][0], tuple(armed[-1][1]))  # closed: later reads are others'

        port.setPacketTimeout = arming
        worker.bus.read = watched
        hal.set_swinging({2})  # LR swings: its femur (ID 10) is read first on the left bus
        ticks(hal, 5)
        armed.clear()
        with emu.lock:
            emu.chains["left"].servo(10).missing = True
        # 3 counted silences make it lost: 3 ticks on an idle host; on a loaded one a tick can
        # leave a read too little time to prove anything (not counted), so it may take more
        for _ in range(60):
            ticks(hal, 1)
            if hal.bus_stats()["left"].lost:
                break
        stats = hal.bus_stats()["left"]
        limit_ms = 1e3 * worker.schedule.limit_s
    assert stats.lost == (10,)
    assert len(armed) >= 3
    for cap_ms, timeouts_ms in armed:
        assert cap_ms is not None and 0 < cap_ms <= limit_ms
        assert timeouts_ms and max(timeouts_ms) <= cap_ms  # the driver waits no longer than given
    assert stats.shortened >= 3


def test_a_bus_too_slow_for_its_swing_reads_still_reads_every_stance_joint():
    """Every read here takes 1 ms more, so the six swing reads of the left bus alone outlast the
    tick's limit and the last ones are cut every tick. A stance joint that has waited
    MAX_CUT_WAIT ticks goes first in the next one: LM (stance) is never starved into the
    0.5 s stale-data stop (before, it was never read at all)."""
    from hal.bus_worker import MAX_CUT_WAIT

    with robot_on_ptys(timing=FTDI, tick_s=0.01, packet_timeout_ms=50.0, lost_after=1000) as (emu, hal):
        slow_every_read(hal, 0.001)
        hal.set_swinging({0, 2, 4})
        samples = ticks(hal, 60)
        stats = hal.bus_stats()
    assert stats["left"].limit_cut > 0  # the limit did cut reads
    ages = np.array([s.age for s in samples[10:]])
    assert ages[:, [3, 4, 5]].max() <= 2 * MAX_CUT_WAIT + 3


def test_the_safety_watch_reduces_a_servos_torque_limit_and_it_survives_a_brownout():
    """limit_torque (the load/temperature watch's 'reduce torque') reaches the servo, and the
    RAM re-sent after a brown-out keeps the reduced limit instead of the full one."""
    full = ram_settings(ROBOT).torque_limit

    def limit_of(emu):
        with emu.lock:
            return emu.chains["left"].servo(10).get("torque_limit")

    with robot_on_ptys(health_period_s=0.2) as (emu, hal):
        hal.torque(True)
        goals = hal.read().position
        assert hal.limit_torque(LR_FEMUR, 0.6)
        ticks(hal, 2, goals)
        assert limit_of(emu) == round(0.6 * full)
        with emu.lock:
            for chain in emu.chains.values():
                chain.brownout()
        until(hal, lambda s: sum(st.ram_reapplied for st in hal.bus_stats().values()) >= 1, goals=goals)
        ticks(hal, 2, goals)
        assert limit_of(emu) == round(0.6 * full)
        assert hal.limit_torque(LR_FEMUR, 1.0)
        ticks(hal, 2, goals)
        assert limit_of(emu) == full
        with pytest.raises(ValueError, match="fraction"):
            hal.limit_torque(LR_FEMUR, 0.0)
