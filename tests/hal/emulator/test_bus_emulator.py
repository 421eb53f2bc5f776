"""The AX-12 chain emulator: firmware behaviour byte by byte, faults, and the pty server with
the unmodified dynamixel-sdk talking to it."""
import os
import signal
import statistics
import subprocess
import sys
import time

import pytest
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from hal import protocol1 as p
from hal.emulator.bus import AX12Chain, FollowerBackend, parse_ids
from hal.emulator.faults import FaultSpecError, parse_faults
from hal.emulator.pty_bus import PtyBus
from hal.protocol1 import Direction, ErrorBit, Instruction

E = ErrorBit


def replies(chain, packet, now=None, baud=None):
    return p.parse_packets(chain.feed(packet, now, baud), Direction.STATUS)


def one(chain, packet, now=None, baud=None):
    got = replies(chain, packet, now, baud)
    assert len(got) == 1, got
    return got[0]


def reg(chain, servo_id, name):
    return chain.servo(servo_id).get(name)


# ---- instructions ----------------------------------------------------------------------------

def test_ping_every_servo_and_nobody_else():
    chain = AX12Chain()
    for i in range(1, 19):
        assert one(chain, p.ping(i)) == p.Packet(i, 0, b"")
    assert chain.feed(p.ping(19)) == b""
    assert chain.feed(p.ping(p.BROADCAST_ID)) == b""  # broadcast: nobody answers


def test_ids_from_a_list_and_bad_ids_rejected():
    chain = AX12Chain([11, 12, 13])
    assert chain.ids == [11, 12, 13]
    assert one(chain, p.ping(12)).id == 12 and chain.feed(p.ping(1)) == b""
    with pytest.raises(ValueError, match="servo ID"):
        AX12Chain([1, 254])
    with pytest.raises(ValueError, match="at least one"):
        AX12Chain([])
    with pytest.raises(ValueError, match="eeprom override"):
        AX12Chain(eeprom={"status_return_level": 3})
    assert parse_ids("1-3,7") == [1, 2, 3, 7]
    with pytest.raises(ValueError, match="bad servo ID"):
        parse_ids("1-x")


def test_read_control_table_defaults():
    chain = AX12Chain([3], eeprom={})
    t = one(chain, p.read(3, 0, 50)).params
    assert len(t) == 50
    assert t[0] | t[1] << 8 == 12  # model number
    assert t[3] == 3 and t[4] == 1 and t[5] == 250  # ID, 1 Mbps, factory return delay
    assert t[16] == 2 and t[17] == 0x24 and t[18] == 0x24
    assert t[24] == 0  # torque off at power-up
    assert t[30] | t[31] << 8 == 512  # goal = present position
    assert t[34] | t[35] << 8 == 1023  # torque limit = max torque
    assert AX12Chain([3]).servo(3).get("return_delay_time") == 0  # commissioned default


def test_read_present_values_come_from_the_backend():
    backend = FollowerBackend(2, position=[100, 900], voltage=111, temperature=42)
    chain = AX12Chain([1, 2], backend)
    d = one(chain, p.read(2, 36, 8)).params
    assert (d[0] | d[1] << 8, d[6], d[7]) == (900, 111, 42)


@pytest.mark.parametrize("address, length", [(0, 0), (49, 2), (50, 1), (10, 50)])
def test_read_out_of_table_is_a_range_error_without_data(address, length):
    r = one(AX12Chain([1]), p.read(1, address, length))
    assert r.code & E.RANGE and r.params == b""


def test_write_one_and_two_byte_registers():
    chain = AX12Chain([1])
    assert one(chain, p.write(1, 25, [1])).code == 0
    assert one(chain, p.write(1, 30, p.u16(700))).code == 0
    assert reg(chain, 1, "led") == 1 and reg(chain, 1, "goal_position") == 700
    assert one(chain, p.write(1, 26, [3, 4, 64, 64])).code == 0  # a block write
    assert reg(chain, 1, "ccw_compliance_slope") == 64


@pytest.mark.parametrize("address, data, why", [
    (30, [0x00], "half of a 16-bit register"),
    (31, [0x02, 0x00], "straddles two 16-bit registers"),
    (36, p.u16(100), "read-only present position"),
    (0, p.u16(12), "read-only model number"),
    (10, [0], "reserved address"),
    (16, [3], "status return level above 2"),
    (28, [0], "compliance slope below 1"),
    (30, p.u16(1024), "goal above 1023"),
    (32, p.u16(1024), "joint-mode speed above 1023"),
    (24, [2], "torque enable 2"),
    (3, [254], "ID 254 (broadcast)"),
    (12, [49], "voltage limit below 5.0 V"),
    (49, [0, 0], "past the end of the table"),
])
def test_write_outside_the_ranges_is_a_range_error_and_writes_nothing(address, data, why):
    chain = AX12Chain([1])
    before = bytes(chain.servo(1).table)
    r = one(chain, p.write(1, address, data))
    assert r.code == E.RANGE, why
    assert bytes(chain.servo(1).table[:36]) == before[:36]


def test_wheel_mode_allows_speed_with_direction_bit():
    chain = AX12Chain([1])
    assert one(chain, p.write(1, 6, p.u16(0) + p.u16(0))).code == 0
    assert one(chain, p.write(1, 32, p.u16(1024 + 300))).code == 0


def test_goal_outside_angle_limits_is_an_angle_limit_error():
    chain = AX12Chain([1])
    one(chain, p.write(1, 6, p.u16(200) + p.u16(800)))
    assert one(chain, p.write(1, 30, p.u16(900))).code == E.ANGLE_LIMIT
    assert reg(chain, 1, "goal_position") == 512
    assert one(chain, p.write(1, 30, p.u16(700))).code == 0


def test_reg_write_then_action():
    chain = AX12Chain([1, 2])
    assert one(chain, p.reg_write(1, 30, p.u16(300))).code == 0
    assert one(chain, p.reg_write(2, 30, p.u16(301))).code == 0
    assert reg(chain, 1, "goal_position") == 512
    assert one(chain, p.read(1, 44, 1)).params == b"\x01"  # Registered
    assert chain.feed(p.action()) == b""  # broadcast ACTION: no reply
    assert (reg(chain, 1, "goal_position"), reg(chain, 2, "goal_position")) == (300, 301)
    assert one(chain, p.read(1, 44, 1)).params == b"\x00"


def test_action_without_reg_write_is_an_instruction_error():
    assert one(AX12Chain([1]), p.action(1)).code == E.INSTRUCTION


def test_reg_write_out_of_range_is_refused_at_once():
    chain = AX12Chain([1])
    assert one(chain, p.reg_write(1, 30, p.u16(2000))).code == E.RANGE
    assert one(chain, p.action(1)).code == E.INSTRUCTION


def test_factory_reset_sends_id_back_to_1():
    chain = AX12Chain([7])
    one(chain, p.write(7, 24, [1]))
    r = one(chain, p.reset(7))
    assert r.id == 7 and r.code == 0  # the status still carries the old ID
    assert chain.ids == [1]
    assert chain.feed(p.ping(7)) == b""
    t = one(chain, p.read(1, 0, 50)).params
    assert t[5] == 250 and t[24] == 0  # factory return delay, torque off


def test_broadcast_reset_resets_everyone():
    chain = AX12Chain([4, 5])
    assert chain.feed(p.reset(p.BROADCAST_ID)) == b""
    assert chain.ids == [1, 1]


def test_sync_write_of_18_goals_and_no_reply():
    chain = AX12Chain()
    pkt = p.sync_write(30, 2, {i: p.u16(400 + i) for i in range(1, 19)})
    assert chain.feed(pkt) == b""
    assert [reg(chain, i, "goal_position") for i in range(1, 19)] == [400 + i for i in range(1, 19)]


def test_sync_write_edge_cases():
    chain = AX12Chain([1, 2])
    # only the broadcast ID counts; a ragged body is ignored; the first entry of an ID wins
    chain.feed(p.encode_instruction(1, Instruction.SYNC_WRITE, bytes((25, 1, 1, 1))))
    assert reg(chain, 1, "led") == 0
    chain.feed(p.encode_instruction(0xFE, Instruction.SYNC_WRITE, bytes((25, 1, 1, 1, 2))))
    assert reg(chain, 1, "led") == 0 and chain.stats["bad_sync_write"] == 1
    chain.feed(p.encode_instruction(0xFE, Instruction.SYNC_WRITE, bytes((30, 2, 1, 10, 0, 1, 20, 0))))
    assert reg(chain, 1, "goal_position") == 10
    # out-of-range values are skipped per servo (no status to report them)
    chain.feed(p.sync_write(30, 2, {1: p.u16(5000), 2: p.u16(600)}))
    assert (reg(chain, 1, "goal_position"), reg(chain, 2, "goal_position")) == (10, 600)


def test_broadcast_write_reaches_all_and_nobody_replies():
    chain = AX12Chain()
    assert chain.feed(p.write(p.BROADCAST_ID, 24, [1])) == b""
    assert all(reg(chain, i, "torque_enable") == 1 for i in range(1, 19))


def test_id_change_replies_with_the_old_id():
    chain = AX12Chain([1])
    assert one(chain, p.write(1, 3, [9])).id == 1
    assert one(chain, p.ping(9)).id == 9


@pytest.mark.parametrize("srl, ping, read, write", [(0, 1, 0, 0), (1, 1, 1, 0), (2, 1, 1, 1)])
def test_status_return_levels(srl, ping, read, write):
    chain = AX12Chain([1])
    chain.servo(1).set("status_return_level", srl)
    assert len(replies(chain, p.ping(1))) == ping
    assert len(replies(chain, p.read(1, 36, 2))) == read
    assert len(replies(chain, p.write(1, 25, [1]))) == write
    assert reg(chain, 1, "led") == 1  # executed either way
    assert len(replies(chain, p.reg_write(1, 25, [0]))) == write
    assert len(replies(chain, p.action(1))) == write


def test_unknown_and_malformed_instructions():
    chain = AX12Chain([1])
    assert one(chain, p.encode_instruction(1, 0x20)).code == E.INSTRUCTION
    assert one(chain, p.encode_instruction(1, Instruction.READ, b"\x24")).code == E.INSTRUCTION
    assert one(chain, p.encode_instruction(1, Instruction.WRITE, b"\x19")).code == E.INSTRUCTION
    # BULK_READ is MX/X only and always broadcast: an AX-12 stays silent
    assert chain.feed(p.encode_instruction(0xFE, Instruction.BULK_READ, b"\x00\x02\x01\x24")) == b""


def test_bad_checksum_gets_a_checksum_error_from_the_addressed_servo():
    chain = AX12Chain([1, 2])
    bad = bytearray(p.read(2, 36, 2))
    bad[-1] ^= 0xFF
    r = one(chain, bytes(bad))
    assert r.id == 2 and r.code == E.CHECKSUM
    bad = bytearray(p.write(p.BROADCAST_ID, 25, [1]))
    bad[-1] ^= 1
    assert chain.feed(bytes(bad)) == b""  # broadcast: still nobody answers
    chain.servo(2).set("status_return_level", 1)
    bad = bytearray(p.write(2, 25, [1]))
    bad[-1] ^= 1
    assert chain.feed(bytes(bad)) == b""  # a WRITE would not be answered at SRL 1


def test_lock_blocks_eeprom_until_power_cycle():
    chain = AX12Chain([1])
    assert one(chain, p.write(1, 47, [1])).code == 0
    assert one(chain, p.write(1, 5, [10])).code == E.RANGE  # EEPROM refused
    assert one(chain, p.write(1, 3, [2])).code == E.RANGE
    assert one(chain, p.write(1, 25, [1])).code == 0  # RAM still fine
    assert one(chain, p.write(1, 47, [0])).code == E.RANGE  # cannot unlock
    chain.brownout()
    assert reg(chain, 1, "lock") == 0
    assert one(chain, p.write(1, 5, [10])).code == 0


# ---- state error bits, alarm shutdown ----------------------------------------------------------

def test_voltage_error_from_the_supply():
    backend = FollowerBackend(1)
    chain = AX12Chain([1], backend)
    backend.set_voltage(0, 55)
    assert one(chain, p.ping(1)).code == E.VOLTAGE
    assert one(chain, p.read(1, 36, 2)).code == E.VOLTAGE  # in every status, data still there
    backend.set_voltage(0, 120)
    assert one(chain, p.ping(1)).code == 0


def test_overheat_shuts_down_and_needs_a_torque_limit_rewrite():
    backend = FollowerBackend(1)
    chain = AX12Chain([1], backend)
    backend.set_temperature(0, 75)
    assert one(chain, p.ping(1)).code == E.OVERHEAT
    assert reg(chain, 1, "torque_limit") == 0  # overheat is in the default Shutdown mask
    backend.set_temperature(0, 40)
    assert one(chain, p.ping(1)).code == 0
    assert reg(chain, 1, "torque_limit") == 0  # stays limp until the host acts
    one(chain, p.write(1, 34, p.u16(1023)))
    assert reg(chain, 1, "torque_limit") == 1023


def test_overload_from_the_backend_and_shutdown_mask():
    backend = FollowerBackend(2)
    chain = AX12Chain([1, 2], backend)
    chain.servo(2).set("shutdown", 0)  # servo 2 reports but does not shut down
    backend.set_errors(0, E.OVERLOAD)
    backend.set_errors(1, E.OVERLOAD)
    assert one(chain, p.ping(1)).code == E.OVERLOAD and one(chain, p.ping(2)).code == E.OVERLOAD
    assert reg(chain, 1, "torque_limit") == 0 and reg(chain, 2, "torque_limit") == 1023


def test_follower_backend_moves_only_with_torque():
    backend = FollowerBackend(1, position=500, tau=0.01)
    chain = AX12Chain([1], backend)
    chain.feed(p.write(1, 30, p.u16(600)))
    backend.advance(0.5)
    assert backend.state(0).position == 500  # torque off
    chain.feed(p.write(1, 24, [1]))
    for _ in range(100):
        backend.advance(0.005)
    assert backend.state(0).position == 600
    chain.feed(p.write(1, 32, p.u16(10)))  # 10 units = 1.1 rpm: ~23 ticks/s
    chain.feed(p.write(1, 30, p.u16(500)))
    backend.advance(0.1)
    st = backend.state(0)
    assert 595 <= st.position < 600 and st.speed & 0x400 and st.moving  # slow, CW


# ---- timing -----------------------------------------------------------------------------------

def test_reply_timing_follows_return_delay_and_wire_time():
    chain = AX12Chain([1, 2], eeprom={"return_delay_time": 0})
    chain.servo(2).set("return_delay_time", 250)
    assert chain.feed(p.read(1, 36, 2), now=10.0) == b""  # not on the wire yet
    due = chain.next_due() - 10.0
    assert due == pytest.approx(22e-6 + 8 * 10e-6)
    assert p.parse_packets(chain.poll(10.0 + due))[0].id == 1
    chain.feed(p.read(2, 36, 2), now=11.0)
    assert chain.next_due() - 11.0 == pytest.approx(22e-6 + 500e-6 + 80e-6)
    untimed = AX12Chain([1], wire_timing=False)
    assert one(untimed, p.ping(1), now=1.0).id == 1  # immediate even with a clock


def test_eeprom_write_makes_the_servo_deaf_for_a_while():
    chain = AX12Chain([1], wire_timing=False)
    assert one(chain, p.write(1, 5, [0]), now=1.0).code == 0
    assert chain.feed(p.ping(1), now=1.003) == b""
    assert one(chain, p.ping(1), now=1.007).id == 1


def test_servo_at_another_baud_hears_only_noise():
    chain = AX12Chain([1, 2])
    chain.servo(2).set("baud_rate", 3)  # 500 kbps
    assert chain.feed(p.ping(2), baud=1_000_000) == b""
    assert one(chain, p.ping(1), baud=1_000_000).id == 1
    assert one(chain, p.ping(2), baud=500_000).id == 2


def test_duplicate_ids_collide_or_answer_twice():
    backend = FollowerBackend(2, position=[100, 900])
    chain = AX12Chain([1, 1], backend)
    out = chain.feed(p.read(1, 36, 2))  # same return delay: garbled
    assert out and p.parse_packets(out) == [] and chain.stats["collisions"] == 1
    chain.servos[1].set("return_delay_time", 250)
    got = replies(chain, p.read(1, 36, 2))  # 500 us apart: two clean replies
    assert [r.params for r in got] == [p.u16(100), p.u16(900)]


# ---- faults -----------------------------------------------------------------------------------

def test_fault_spec_parses_the_example():
    spec = parse_faults("drop=0.01,corrupt=0.01,missing=7,late=0.005,truncate=0.01,echo,overload=5,"
                        "overheat=9,brownout@2.0,idreset=3@1.5")
    assert (spec.drop, spec.corrupt, spec.late, spec.truncate, spec.echo) == (0.01, 0.01, 0.005, 0.01, 1.0)
    kinds = {(e.kind, e.servo_id, e.at) for e in spec.events}
    assert kinds == {("missing", 7, 0.0), ("overload", 5, 0.0), ("overheat", 9, 0.0),
                     ("brownout", None, 2.0), ("idreset", 3, 1.5)}
    assert parse_faults("missing=7+8,seed=5,late_by=0.1").seed == 5
    assert len(parse_faults("brownout@1,brownout@1").events) == 2
    assert parse_faults("") == parse_faults(" , ")


@pytest.mark.parametrize("spec, message", [
    ("dorp=0.1", "unknown fault 'dorp'"),
    ("drop", "needs a probability"),
    ("drop=1.5", "in \\[0, 1\\]"),
    ("drop=abc", "must be a number"),
    ("drop=nan", "finite"),
    ("missing", "needs a servo ID"),
    ("missing=x", "servo ID must be an integer"),
    ("missing=300", "servo ID must be an integer"),
    ("brownout", "needs a time"),
    ("brownout=1", "takes a time"),
    ("brownout@-1", "time must be >= 0"),
    ("brownout@soon", "must be a number"),
    ("drop=0.1@2", "only servo events"),
    ("echo=2", "probability"),
    ("late_by=0", "late_by must be > 0"),
    ("seed=x", "seed must be an integer"),
    ("drop=0.6,corrupt=0.6", "exceeds 1"),
])
def test_fault_spec_errors_are_clear(spec, message):
    with pytest.raises(FaultSpecError, match=message):
        parse_faults(spec)


def test_fault_naming_a_servo_not_on_the_bus_is_refused():
    with pytest.raises(FaultSpecError, match="not on the bus"):
        AX12Chain([1, 2], faults="missing=7")


def test_drop_corrupt_truncate():
    assert AX12Chain([1], faults="drop=1").feed(p.ping(1)) == b""
    out = AX12Chain([1], faults="corrupt=1").feed(p.read(1, 36, 2))
    assert len(out) == 8 and p.parse_packets(out) == [] and out[:7] == p.encode_status(1, 0, p.u16(512))[:7]
    out = AX12Chain([1], faults="truncate=1").feed(p.read(1, 36, 2))
    assert 1 <= len(out) < 8


def test_fault_rates_are_seeded_and_reproducible():
    def run(seed):
        chain = AX12Chain([1], faults=f"drop=0.3,corrupt=0.2,seed={seed}")
        return [chain.feed(p.ping(1)) for _ in range(200)]
    assert run(1) == run(1) and run(1) != run(2)
    outs = run(1)
    assert 40 < sum(o == b"" for o in outs) < 80  # ~30 % dropped


def test_late_reply_untimed_comes_with_the_next_transaction():
    chain = AX12Chain([1, 2], faults="late=1")
    assert chain.feed(p.ping(1)) == b""
    out = p.parse_packets(chain.feed(p.ping(2)))  # (itself late again)
    assert [r.id for r in out] == [1]
    assert [r.id for r in p.parse_packets(chain.poll())] == [2]


def test_late_reply_timed_arrives_after_late_by():
    chain = AX12Chain([1], faults="late=1,late_by=0.05")
    assert chain.feed(p.ping(1), now=1.0) == b""
    assert chain.poll(1.04) == b""
    assert p.parse_packets(chain.poll(1.06))[0].id == 1


def test_echo_returns_the_instruction_bytes_first():
    chain = AX12Chain([1], faults="echo")
    out = chain.feed(p.read(1, 36, 2))
    assert out.startswith(p.read(1, 36, 2)) and len(out) == 16


def test_missing_servo_neither_answers_nor_executes():
    chain = AX12Chain([1, 7], faults="missing=7")
    assert chain.feed(p.ping(7)) == b""
    chain.feed(p.write(p.BROADCAST_ID, 25, [1]))
    assert reg(chain, 7, "led") == 0 and reg(chain, 1, "led") == 1
    chain.servo(7).missing = False  # plugged back in
    assert one(chain, p.ping(7)).id == 7


def test_injected_overload_overheat_undervolt_latch_until_torque_limit_rewrite():
    chain = AX12Chain([5, 9, 2], faults="overload=5,overheat=9,undervolt=2")
    assert one(chain, p.ping(5)).code == E.OVERLOAD
    assert one(chain, p.ping(9)).code == E.OVERHEAT
    assert one(chain, p.ping(2)).code == E.VOLTAGE
    assert reg(chain, 5, "torque_limit") == 0 and reg(chain, 2, "torque_limit") == 1023
    assert one(chain, p.write(5, 34, p.u16(800))).code == E.OVERLOAD  # status before the fix
    assert one(chain, p.ping(5)).code == 0 and reg(chain, 5, "torque_limit") == 800


def test_timed_brownout_resets_ram_and_torque():
    chain = AX12Chain([1, 2], faults="brownout@2.0", wire_timing=False)
    chain.feed(p.write(p.BROADCAST_ID, 24, [1]), now=1.0)
    chain.feed(p.write(1, 47, [1]), now=1.0)
    chain.feed(p.write(1, 26, [5, 5, 64, 64]), now=1.0)
    assert reg(chain, 1, "torque_enable") == 1
    chain.poll(2.0)
    assert [reg(chain, i, "torque_enable") for i in (1, 2)] == [0, 0]
    assert reg(chain, 1, "lock") == 0 and reg(chain, 1, "cw_compliance_margin") == 1
    assert reg(chain, 1, "return_delay_time") == 0  # EEPROM kept
    assert chain.log == ["brownout"]


def test_timed_idreset_sends_the_servo_to_id_1():
    chain = AX12Chain([1, 2, 3], faults="idreset=3@1.5", wire_timing=False)
    chain.poll(1.0)
    assert chain.ids == [1, 2, 3]
    chain.poll(1.5)
    assert chain.ids == [1, 2, 1]
    assert chain.servos[2].get("return_delay_time") == 250  # all EEPROM back to factory
    assert "idreset=3@1.5" in chain.log


# ---- the pty server and the unmodified dynamixel-sdk --------------------------------------------

def answered(call, tries=5):
    """Repeat an idempotent SDK call while it times out: with the emulator in this process and
    the SDK busy-polling, a loaded machine can starve the emulator past the SDK's 34 ms."""
    for _ in range(tries):
        out = call()
        result = out if isinstance(out, int) else out[1] if len(out) == 3 else out[0]
        if result != COMM_RX_TIMEOUT:
            return out
    return out


@pytest.fixture
def pty_chain():
    chain = AX12Chain(range(1, 6), wire_timing=False)
    with PtyBus(chain) as bus:
        port = PortHandler(bus.path)
        assert port.openPort()
        yield chain, bus, port, PacketHandler(1.0)
        port.closePort()


def test_sdk_ping_read_write(pty_chain):
    chain, bus, port, ph = pty_chain
    assert answered(lambda: ph.ping(port, 3)) == (12, COMM_SUCCESS, 0)
    assert answered(lambda: ph.read2ByteTxRx(port, 3, 36)) == (512, COMM_SUCCESS, 0)
    assert answered(lambda: ph.read1ByteTxRx(port, 3, 5)) == (0, COMM_SUCCESS, 0)
    assert answered(lambda: ph.write2ByteTxRx(port, 3, 30, 700)) == (COMM_SUCCESS, 0)
    assert answered(lambda: ph.write1ByteTxRx(port, 3, 25, 1)) == (COMM_SUCCESS, 0)
    assert answered(lambda: ph.write2ByteTxRx(port, 3, 30, 5000)) == (COMM_SUCCESS, E.RANGE)
    assert answered(lambda: ph.write2ByteTxRx(port, 3, 36, 1)) == (COMM_SUCCESS, E.RANGE)
    assert ph.writeTxOnly(port, 3, 25, 1, [0]) == COMM_SUCCESS
    time.sleep(0.01)
    with bus.lock:
        assert reg(chain, 3, "goal_position") == 700 and reg(chain, 3, "led") == 0


def test_sdk_reg_write_action_factory_reset_sync_write(pty_chain):
    chain, bus, port, ph = pty_chain
    assert answered(lambda: ph.regWriteTxRx(port, 2, 30, 2, [0x2C, 0x01])) == (COMM_SUCCESS, 0)
    assert ph.action(port, p.BROADCAST_ID) == COMM_SUCCESS
    assert answered(lambda: ph.action(port, 4)) == COMM_SUCCESS  # unicast: reply with instruction error
    gsw = GroupSyncWrite(port, ph, 30, 2)
    for i in (1, 3, 5):
        assert gsw.addParam(i, [0x90, 0x01])  # goal 400
    assert not gsw.addParam(1, [0, 0])  # already present: the SDK refuses it
    assert gsw.txPacket() == COMM_SUCCESS
    # FACTORY_RESET cannot be repeated (the servo answers to ID 1 after it), so the SDK waits
    # up to 2 s for its reply instead of its ~34 ms, past which a loaded machine can starve the
    # emulator. The reply comes once every packet sent before it has been executed.
    port.setPacketTimeout = lambda packet_length: port.setPacketTimeoutMillis(2000)
    assert ph.factoryReset(port, 4) == (COMM_SUCCESS, 0)
    with bus.lock:
        assert reg(chain, 2, "goal_position") == 300
        assert [reg(chain, i, "goal_position") for i in (1, 3, 5)] == [400, 400, 400]
        assert chain.ids == [1, 2, 3, 1, 5]


def test_sdk_error_bits_and_missing_servo(pty_chain):
    chain, bus, port, ph = pty_chain
    with bus.lock:
        chain.backend.set_temperature(1, 80)
        chain.backend.set_errors(1, E.OVERLOAD)
    value, result, error = answered(lambda: ph.read2ByteTxRx(port, 2, 36))
    assert result == COMM_SUCCESS and error == E.OVERHEAT | E.OVERLOAD
    assert ph.getRxPacketError(error) == "[RxPacketError] Overheat error!"  # SDK names one bit only
    waits = []
    for _ in range(3):  # the median: one host stall must not stretch the SDK's wait past 0.1 s
        t0 = time.perf_counter()
        assert ph.read2ByteTxRx(port, 9, 36)[1] == COMM_RX_TIMEOUT
        waits.append(time.perf_counter() - t0)
    assert 0.030 < statistics.median(waits) < 0.1  # the SDK's hard-wired ~34 ms


def test_sdk_sees_corrupt_truncated_and_echoed_replies():
    for faults, expect in (("corrupt=1", COMM_RX_CORRUPT), ("truncate=1", COMM_RX_CORRUPT)):
        with PtyBus(AX12Chain([1], faults=faults, wire_timing=False)) as bus:
            port = PortHandler(bus.path)
            port.openPort()
            assert answered(lambda: PacketHandler(1.0).read2ByteTxRx(port, 1, 36))[1] == expect
            port.closePort()
    with PtyBus(AX12Chain([1], faults="echo", wire_timing=False)) as bus:
        port = PortHandler(bus.path)
        port.openPort()
        # the hazard the reference documents: the SDK takes the echo for the status
        assert answered(lambda: PacketHandler(1.0).read2ByteTxRx(port, 1, 36)) == (0x0224, COMM_SUCCESS, 2)
        port.closePort()


def test_sdk_status_return_level_1_makes_write_txrx_time_out(pty_chain):
    chain, bus, port, ph = pty_chain
    with bus.lock:
        chain.servo(3).set("status_return_level", 1)
    assert answered(lambda: ph.read2ByteTxRx(port, 3, 36))[1] == COMM_SUCCESS
    assert ph.write1ByteTxRx(port, 3, 25, 1)[0] == COMM_RX_TIMEOUT
    with bus.lock:
        chain.servo(3).set("status_return_level", 0)
    assert ph.ping(port, 3)[1] == COMM_RX_TIMEOUT  # PING answered, its READ of the model is not


def test_pty_bus_steps_physics_and_honours_wire_timing():
    with PtyBus(AX12Chain([1])) as bus:  # wire timing on
        port = PortHandler(bus.path)
        port.openPort()
        ph = PacketHandler(1.0)
        answered(lambda: ph.write1ByteTxRx(port, 1, 24, 1))
        answered(lambda: ph.write2ByteTxRx(port, 1, 30, 600))
        time.sleep(0.3)
        pos, result, _ = answered(lambda: ph.read2ByteTxRx(port, 1, 36))
        assert result == COMM_SUCCESS and pos == 600
        port.closePort()


def test_pty_bus_stops_cleanly_and_reports_a_dead_loop():
    bus = PtyBus(AX12Chain([1])).start()
    thread = bus._thread
    bus.stop()
    bus.stop()  # idempotent
    assert not thread.is_alive()
    with pytest.raises(OSError):
        os.fstat(bus._master)

    class Broken:
        def feed(self, data, now=None, baud=None):
            raise ZeroDivisionError

        def poll(self, now=None):
            return b""

        def next_due(self):
            return None

    bus = PtyBus(Broken()).start()
    fd = os.open(bus.path, os.O_RDWR | os.O_NOCTTY)
    os.write(fd, b"\xff")
    time.sleep(0.1)
    os.close(fd)
    with pytest.raises(RuntimeError, match="loop died"):
        bus.stop()


def test_pty_bus_command_line_serves_until_sigint():
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.Popen([sys.executable, "-m", "hal.emulator.pty_bus", "--ids", "1-3", "--faults", "drop=0.1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/")
        port = PortHandler(path)
        port.openPort()
        ok = [PacketHandler(1.0).ping(port, 2)[1] == COMM_SUCCESS for _ in range(5)]
        assert any(ok)
        port.closePort()
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=5) == 0
    bad = subprocess.run([sys.executable, "-m", "hal.emulator.pty_bus", "--faults", "dorp=1"],
                         capture_output=True, text=True, env=env, timeout=10)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "unknown fault 'dorp'" in bad.stderr


def test_sdk_sees_checksum_and_instruction_errors_and_lock(pty_chain):
    chain, bus, port, ph = pty_chain
    bad = bytearray(p.write(2, 25, [1]))
    bad[-1] ^= 0x0F  # the SDK cannot send a bad checksum: put raw bytes on the wire

    def send_raw():
        port.clearPort()
        port.writePort(bytes(bad))
        port.setPacketTimeout(6)
        return ph.rxPacket(port)[::-1]  # (result, rx), the shape answered() expects

    result, rx = answered(send_raw)
    assert result == COMM_SUCCESS and rx[2] == 2 and rx[4] == E.CHECKSUM
    _, result, error = answered(lambda: ph.txRxPacket(port, [0, 0, 4, 2, Instruction.ACTION, 0]))
    assert (result, error) == (COMM_SUCCESS, E.INSTRUCTION)  # ACTION without REG_WRITE
    _, result, error = answered(lambda: ph.txRxPacket(port, [0, 0, 4, 2, 0x44, 0]))
    assert (result, error) == (COMM_SUCCESS, E.INSTRUCTION)  # unknown instruction
    assert answered(lambda: ph.write1ByteTxRx(port, 4, 47, 1)) == (COMM_SUCCESS, 0)
    assert answered(lambda: ph.write1ByteTxRx(port, 4, 5, 10)) == (COMM_SUCCESS, E.RANGE)  # EEPROM locked
    with bus.lock:
        chain.servo(4).set("cw_angle_limit", 100)
    assert answered(lambda: ph.write2ByteTxRx(port, 4, 30, 50)) == (COMM_SUCCESS, E.ANGLE_LIMIT)


def test_sdk_at_the_wrong_baud_hears_nothing(pty_chain):
    chain, bus, port, ph = pty_chain
    assert port.setBaudRate(57600)
    assert ph.ping(port, 1)[1] == COMM_RX_TIMEOUT
    assert port.setBaudRate(1_000_000)
    assert answered(lambda: ph.ping(port, 1))[1] == COMM_SUCCESS


def test_follower_reports_load_with_direction():
    backend = FollowerBackend(1, position=500)
    chain = AX12Chain([1], backend)
    chain.feed(p.write(1, 24, [1]) + p.write(1, 30, p.u16(400)))
    st = backend.state(0)
    assert st.load == 1023 | 0x400 and st.moving  # full drive, CW
    chain.feed(p.write(1, 30, p.u16(520)))  # 20 ticks: inside the compliance slope, partial drive
    assert backend.state(0).load == round(1023 * (20 - 1) / 32)
