"""The dynamixel-sdk driver against the AX-12 chain emulator on a real pty."""
import contextlib
import statistics
import time

import numpy as np
import pytest
from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS

from hal import protocol1 as p
from hal.dynamixel import Comm, DriverError, DynamixelBus, RamSettings, SampleFlag, classify_reply
from hal.emulator.bus import AX12Chain, FollowerBackend
from hal.emulator.pty_bus import PtyBus
from hal.protocol1 import ErrorBit as E

ALL = tuple(range(1, 19))


@contextlib.contextmanager
def emulated(ids=ALL, *, faults=None, eeprom=None, wire_timing=False, backend=None, timeout_ms=50.0, **driver_kw):
    """Chain on a pty plus an open driver. The emulator shares this process and the machine
    with other work, so a test that needs an answer allows 50 ms for it (a loaded CI box can
    starve a thread that long); the 3 ms production default is checked on its own."""
    chain = AX12Chain(ids, backend, faults, eeprom=eeprom, wire_timing=wire_timing)
    with PtyBus(chain) as server, DynamixelBus(server.path, ids, packet_timeout_ms=timeout_ms, **driver_kw) as bus:
        yield chain, server, bus


# ---- port and transactions ------------------------------------------------------------------

def test_open_errors_are_clear():
    with pytest.raises(DriverError, match="cannot open servo port /nonexistent"):
        DynamixelBus("/nonexistent", [1]).open()
    with PtyBus(AX12Chain([1])) as server:
        with pytest.raises(DriverError, match="baud 12345"):
            DynamixelBus(server.path, [1], baud=12345).open()
    with pytest.raises(DriverError, match="not open"):
        DynamixelBus("/dev/null", [1]).ping(1)
    with pytest.raises(ValueError, match="listed twice"):
        DynamixelBus("/dev/null", [1, 1])


def test_low_latency_is_best_effort_on_a_pty():
    with emulated([1]) as (_, _, bus):
        assert bus.low_latency is False and "ioctl" in bus.low_latency_error


def test_default_packet_timeout_is_sized_for_a_10ms_tick():
    with PtyBus(AX12Chain([1])) as server, DynamixelBus(server.path, [1, 2]) as bus:
        assert bus.packet_timeout_ms == 3.0
        bus._port.setPacketTimeout(6)  # what the SDK asks for before a status of 6 bytes
        assert bus._port.packet_timeout == pytest.approx(3.06)  # the SDK's own: 34.06 ms
        waits = []
        for _ in range(3):  # the median: one host stall must not read as the SDK's 34 ms
            t0 = time.perf_counter()
            assert bus.ping(2).comm is Comm.TIMEOUT
            waits.append(time.perf_counter() - t0)
        assert statistics.median(waits) < 0.030
    with PtyBus(AX12Chain([1])) as server, DynamixelBus(server.path, [1], latency_timer_ms=16) as bus:
        assert bus.packet_timeout_ms == 33.0


def test_ping_read_write_round_trip():
    with emulated([1, 2]) as (chain, server, bus):
        assert bus.ping(2).comm is Comm.OK
        r = bus.read(2, 0, 2)
        assert r.comm is Comm.OK and r.data == b"\x0c\x00"
        assert bus.write(2, 25, [1]).ok
        r = bus.write(2, 30, p.u16(5000))
        assert r.comm is Comm.OK and r.errors == ("range",) and not r.ok
        r = bus.read(2, 49, 2)  # past the table: a short refusal, not an IndexError as in the SDK
        assert r.comm is Comm.OK and r.error == E.RANGE and r.data == b""
        with server.lock:
            assert chain.servo(2).get("led") == 1
        with pytest.raises(ValueError, match="READ"):
            bus.read(1, 0, 0)


def test_writes_are_sent_without_waiting_at_status_return_level_1():
    with emulated([1], timeout_ms=300) as (chain, server, bus):
        with server.lock:
            chain.servo(1).set("status_return_level", 1)
        report = bus.self_check()
        assert report.servos[1].status_return_level == 1
        t0 = time.perf_counter()
        assert bus.write(1, 25, [1]).comm is Comm.SENT
        assert time.perf_counter() - t0 < 0.150  # did not wait out the 300 ms timeout
        time.sleep(0.01)
        with server.lock:
            assert chain.servo(1).get("led") == 1


# ---- the tick: reads, sync write, torque ----------------------------------------------------

def test_read_states_and_positions():
    backend = FollowerBackend(18, position=[100 + 10 * i for i in range(18)], voltage=115, temperature=33)
    with emulated(backend=backend) as (_, _, bus):
        states = bus.read_states()
        assert list(states) == list(ALL)
        s = states[4]
        assert s.flags == SampleFlag.OK and s.age == 0
        assert (s.position, s.speed, s.load, s.voltage, s.temperature) == (130, 0, 0, 115, 33)
        pos = bus.read_positions()
        assert [pos[i].position for i in ALL] == [100 + 10 * i for i in range(18)]
        assert bus.tick == 2


def test_sync_write_goals_and_torque_move_the_servos():
    with emulated(backend=FollowerBackend(18, tau=0.01)) as (chain, server, bus):
        assert bus.set_torque(True, verify=True) == []
        assert bus.write_goals({i: 300 + i for i in ALL}).comm is Comm.SENT
        time.sleep(0.4)  # the pty loop steps the follower physics
        pos = bus.read_positions()
        assert all(abs(pos[i].position - (300 + i)) <= 1 for i in ALL)
        assert bus.set_torque(False, verify=True) == []
        with pytest.raises(ValueError, match="0..1023"):
            bus.write_goals({1: 1024})
        with pytest.raises(ValueError, match="integer ticks"):
            bus.write_goals({1: 512.0})
        assert bus.write_goals({1: np.int64(512)}).comm is Comm.SENT  # IK output is numpy


def test_error_bits_are_decoded_fully_in_samples():
    with emulated([1, 2, 3]) as (chain, server, bus):
        with server.lock:
            chain.backend.set_temperature(1, 80)
            chain.backend.set_errors(1, E.OVERLOAD)
            chain.backend.set_voltage(2, 40)
        s = bus.read_states()
        assert s[1].flags == SampleFlag.OK
        assert s[2].flags == SampleFlag.OK | SampleFlag.SERVO_ERROR and s[2].errors == ("overheat", "overload")
        assert s[3].errors == ("voltage",) and s[3].ok


# ---- faults: missing, lost and re-probe; corrupt, truncated, late, echo --------------------------

def test_missing_servo_is_marked_lost_skipped_and_reprobed():
    with emulated([1, 2, 3], faults="missing=2", lost_after=3, reprobe_every=5) as (chain, server, bus):
        flags = [bus.read_positions()[2].flags for _ in range(3)]
        assert flags == [SampleFlag.TIMEOUT, SampleFlag.TIMEOUT, SampleFlag.TIMEOUT | SampleFlag.LOST]
        assert bus.lost_ids == (2,)
        with server.lock:
            before = chain.stats["rx_packets"]
        s = bus.read_positions()  # lost: skipped, costs no timeout
        assert s[2].flags == SampleFlag.LOST and s[2].age is None and s[1].ok
        with server.lock:
            assert chain.stats["rx_packets"] - before == 2  # only servos 1 and 3 were asked
        with server.lock:
            chain.servo(2).missing = False
        seen = [bus.read_positions()[2] for _ in range(5)]
        assert [x.flags for x in seen[:3]] == [SampleFlag.LOST] * 3
        assert seen[-1].ok and bus.lost_ids == ()  # re-probe found it again


def test_stale_samples_keep_the_last_good_value_and_age():
    with emulated([1], lost_after=10) as (chain, server, bus):
        assert bus.read_positions()[1].position == 512
        with server.lock:
            chain.servo(1).missing = True
        for age in (1, 2, 3):
            s = bus.read_positions()[1]
            assert (s.flags, s.age, s.position) == (SampleFlag.TIMEOUT, age, 512)


@pytest.mark.parametrize("faults, flag", [("corrupt=1", SampleFlag.CORRUPT), ("truncate=1", SampleFlag.CORRUPT),
                                          ("drop=1", SampleFlag.TIMEOUT)])
def test_bad_replies_become_flagged_samples(faults, flag):
    with emulated([1, 2], faults=faults, lost_after=100) as (_, _, bus):
        for _ in range(3):
            s = bus.read_states()
            assert s[1].flags == flag and s[1].position is None
        assert bus.lost_ids == ()


def test_late_replies_never_pass_for_another_servos_answer():
    with emulated(faults="late=0.3,late_by=0.004,seed=3", timeout_ms=3.0, lost_after=100) as (chain, server, bus):
        with server.lock:
            for k, s in enumerate(chain.servos):
                chain.backend.set_position(k, 100 + 10 * k)
        timeouts = 0
        for _ in range(10):
            for i, s in bus.read_positions().items():
                if s.ok:
                    assert s.position == 100 + 10 * (i - 1)
                else:
                    timeouts += 1
        assert timeouts > 20


def test_echoing_adapter_is_tolerated():
    backend = FollowerBackend(3, position=[111, 222, 333])
    with emulated([1, 2, 3], faults="echo", backend=backend) as (_, _, bus):
        assert [s.position for s in bus.read_positions().values()] == [111, 222, 333]
        assert [s.position for s in bus.read_states().values()] == [111, 222, 333]
        assert bus.ping(2).comm is Comm.OK and bus.write(2, 25, [1]).ok
        assert bus.echoes_seen >= 8


def test_ping_status_with_voltage_error_is_not_mistaken_for_an_echo():
    with emulated([1]) as (chain, server, bus):
        with server.lock:
            chain.backend.set_voltage(0, 40)
        r = bus.ping(1)  # status FF FF 01 02 01 FB == the PING's own bytes
        assert r.comm is Comm.OK and r.errors == ("voltage",)


# ---- self-check -------------------------------------------------------------------------------

def test_self_check_of_a_healthy_chain():
    with emulated() as (_, _, bus):
        report = bus.self_check()
        assert report.ok, report.format()
        assert report.missing == () and report.duplicates == () and report.unexpected == ()
        s = report.servos[7]
        assert (s.model_number, s.return_delay_us, s.cw_angle_limit, s.ccw_angle_limit, s.voltage) == (12, 0, 0, 1023, 12.0)
        text = report.format()
        assert text.startswith("servo bus self-check: OK (18/18") and "ID   7: model 12" in text


def test_self_check_finds_a_servo_reset_to_id_1():
    with emulated(faults="idreset=3") as (_, _, bus):
        report = bus.self_check()
        assert not report.ok
        assert report.missing == (3,) and report.duplicates == (1,)
        text = report.format()
        assert "no answer from ID(s) 3" in text and "factory ID 1 (probably ID 3)" in text


def test_self_check_finds_a_reset_servo_when_1_is_not_expected():
    with emulated((11, 12, 13), faults="idreset=12") as (_, _, bus):
        report = bus.self_check()
        assert report.missing == (12,) and report.unexpected == (1,)
        assert report.servos[1].return_delay_us == 500
        assert "factory ID 1 (probably ID 12)" in report.format()


def test_self_check_catches_two_servos_garbling_each_other():
    backend = FollowerBackend(3, position=[100, 500, 900])
    with emulated((1, 2, 3), backend=backend) as (chain, server, bus):
        with server.lock:
            chain.servo(3).set("id", 2)  # same ID, same return delay: collisions
        report = bus.self_check()
        assert report.missing == (3,)
        s = report.servos[2]
        assert s.corrupt_replies > 0 and not report.ok


def test_self_check_offers_and_applies_return_delay_0():
    with emulated((1, 2), eeprom={}, wire_timing=True) as (chain, server, bus):
        report = bus.self_check()
        assert report.ok and "return delay 500 us: set it to 0" in report.format()
        report = bus.self_check(fix_return_delay=True)
        assert report.servos[1].fixed == ["return delay 500 us -> 0"]
        with server.lock:
            assert [chain.servo(i).get("return_delay_time") for i in (1, 2)] == [0, 0]


def test_self_check_flags_configuration_problems():
    with emulated((1, 2, 3, 4, 5, 6)) as (chain, server, bus):
        with server.lock:
            chain.servo(1).set("status_return_level", 0)
            chain.servo(2).set("ccw_angle_limit", 0)  # wheel mode
            chain.backend.set_voltage(2, 55)  # below the 6.0 V limit: voltage error
            chain.backend.set_voltage(3, 95 - 10)  # 8.5 V: low but no error
            chain.servo(5).set("torque_limit", 0)
            chain.servo(6).set("torque_enable", 1)
        report = bus.self_check(angle_limits={5: (200, 800)})
        assert not report.ok
        assert "answers PING but not READ" in report.servos[1].problems[0]
        assert any("wheel mode" in x for x in report.servos[2].problems)
        assert any("supply 5.5 V" in x for x in report.servos[3].problems)
        assert any("supply 8.5 V" in x for x in report.servos[4].warnings)
        assert any("torque limit 0" in x for x in report.servos[5].problems)
        assert any("angle limits 0..1023, configured 200..800" in x for x in report.servos[5].warnings)
        assert "torque already enabled" in report.servos[6].warnings


# ---- recovery ---------------------------------------------------------------------------------

def test_recover_from_overload_shutdown():
    with emulated((4, 5, 6), faults="overload=5") as (chain, server, bus):
        s = bus.read_states()
        assert s[5].errors == ("overload",)
        done = bus.recover_shutdown()
        assert list(done) == [5] and done[5].comm is Comm.OK
        assert bus.read_states()[5].error == 0
        with server.lock:
            assert chain.servo(5).get("torque_limit") == 1023


def test_brownout_is_detected_and_ram_reapplied():
    ram = RamSettings(cw_compliance_slope=64, ccw_compliance_slope=64, torque_limit=800, punch=40)
    with emulated((1, 2, 3), ram=ram) as (chain, server, bus):
        assert bus.configure_ram() == []
        bus.set_torque(True)
        assert bus.check_ram() == []
        with server.lock:
            chain.brownout()
        assert bus.check_ram() == [1, 2, 3]
        assert bus.reapply_ram() == []
        with server.lock:
            s = chain.servo(2)
            assert (s.get("torque_enable"), s.get("torque_limit"), s.get("cw_compliance_slope")) == (1, 800, 64)


def test_timed_brownout_from_the_fault_spec():
    with emulated((1, 2), faults="brownout@0.3") as (chain, server, bus):
        bus.set_torque(True)
        assert bus.check_ram() == []
        time.sleep(0.35)
        assert bus.check_ram() == [1, 2]


# ---- pure reply classification ------------------------------------------------------------------

def test_classify_reply_cases():
    tx = list(p.read(3, 36, 2))
    ok = list(p.encode_status(3, 0, b"\x10\x02"))
    assert classify_reply(tx, ok, COMM_SUCCESS, 2).data == b"\x10\x02"
    assert classify_reply(tx, None, COMM_RX_TIMEOUT, 2).comm is Comm.TIMEOUT
    assert classify_reply(tx, None, COMM_RX_CORRUPT, 2).comm is Comm.CORRUPT
    assert classify_reply(tx, None, -1000, 2).comm is Comm.FAILED
    assert "ID 4" in classify_reply(tx, list(p.encode_status(4, 0, b"\x10\x02")), COMM_SUCCESS, 2).detail
    assert "expected 2" in classify_reply(tx, list(p.encode_status(3, 0, b"\x10")), COMM_SUCCESS, 2).detail
    assert classify_reply(tx, [0xFF, 0xFF, 3, 0, 0, 0], COMM_SUCCESS, 2).comm is Comm.CORRUPT
    assert classify_reply([], ok, COMM_SUCCESS, 2).comm is Comm.CORRUPT


# ---- timing -----------------------------------------------------------------------------------

def _cycle_times(bus, n=100, read=DynamixelBus.read_positions):
    times, good = [], 0
    for _ in range(n):
        t0 = time.perf_counter()
        samples = read(bus)
        bus.write_goals({i: 512 for i in ALL})
        times.append(time.perf_counter() - t0)
        good += sum(s.ok for s in samples.values())
    assert good >= 0.95 * n * len(ALL)  # a starved emulator thread may miss the odd reply
    return statistics.median(times)


def test_cycle_time_through_the_pty_emulator(capsys):
    """One 18-servo read + sync write cycle, against the wire-time model (reference §4.2)."""
    results = {}
    for wire_timing in (False, True):
        with emulated(wire_timing=wire_timing) as (_, _, bus):
            results[wire_timing] = (_cycle_times(bus), _cycle_times(bus, read=DynamixelBus.read_states))
    with capsys.disabled():
        for wt, (two, eight) in results.items():
            print(f"\n  pty cycle, wire timing {'on ' if wt else 'off'}: 2 B reads {two * 1e3:.2f} ms, "
                  f"8 B reads {eight * 1e3:.2f} ms (wire model {p.wire_time_model(18, 2) * 1e3:.2f} / "
                  f"{p.wire_time_model(18, 8) * 1e3:.2f} ms)")
    assert results[True][0] > p.wire_time_model(18, 2)  # the emulated wire is never faster than the model
