"""Protocol 1.0 codec, stream parser, control table and wire-time model (pure, no I/O)."""
import time

import pytest

from hal import control_table as ct
from hal import protocol1 as p
from hal.protocol1 import Direction, Packet, Rejected, RejectReason, StreamParser


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# ---- encoding: the manual's worked examples (reference §1.2-1.4) ------------------------------

def test_write_example_from_manual():
    assert p.write(1, 0x0C, [0x64, 0xAA]) == h("FF FF 01 05 03 0C 64 AA DC")


def test_sync_write_example_from_manual():
    pkt = p.sync_write(0x1E, 4, {0: h("10 00 50 01"), 1: h("20 02 60 03")})
    assert pkt == h("FF FF FE 0E 83 1E 04 00 10 00 50 01 01 20 02 60 03 67")


def test_bulk_read_example_checksum():
    pkt = p.encode_instruction(p.BROADCAST_ID, p.Instruction.BULK_READ, h("00 02 01 1E 02 02 24"))
    assert pkt == h("FF FF FE 09 92 00 02 01 1E 02 02 24 1D")


def test_status_example_overload_and_overheat():
    assert p.encode_status(1, 0x24) == h("FF FF 01 02 24 D8")
    assert p.decode_error(0x24) == ("overheat", "overload")


def test_simple_instructions():
    assert p.ping(1) == h("FF FF 01 02 01 FB")
    assert p.read(1, 36, 2) == h("FF FF 01 04 02 24 02 D2")
    assert p.action() == p.encode_instruction(0xFE, 5)
    assert p.reset(3)[4] == p.Instruction.RESET
    assert p.reg_write(2, 30, p.u16(512))[4] == p.Instruction.REG_WRITE
    assert p.u16(0x1234) == b"\x34\x12"


def test_checksum_is_inverted_low_byte_of_sum():
    assert p.checksum([1, 5, 3, 0x0C, 0x64, 0xAA]) == 0xDC
    assert p.checksum([]) == 0xFF


@pytest.mark.parametrize("bits, names", [
    (0x01, ("voltage",)), (0x02, ("angle_limit",)), (0x04, ("overheat",)), (0x08, ("range",)),
    (0x10, ("checksum",)), (0x20, ("overload",)), (0x40, ("instruction",)), (0x00, ()),
    (0x7F, ("voltage", "angle_limit", "overheat", "range", "checksum", "overload", "instruction")),
    (0x80, ("bit7",)),
])
def test_decode_error_names_every_bit(bits, names):
    assert p.decode_error(bits) == names


@pytest.mark.parametrize("call, message", [
    (lambda: p.ping(255), "ID"),
    (lambda: p.ping(-1), "ID"),
    (lambda: p.encode_status(254, 0), "status ID"),
    (lambda: p.encode_status(1, 0x80), "error byte"),
    (lambda: p.write(1, 300, [1]), "address"),
    (lambda: p.write(1, 3, [256]), "bytes 0..255"),
    (lambda: p.write(1, 3, "abc"), "bytes 0..255"),
    (lambda: p.encode_packet(1, 1, bytes(p.MAX_PARAMS + 1)), "exceed"),
    (lambda: p.sync_write(30, 2, {1: [1]}), "expected 2"),
    (lambda: p.sync_write(30, 0, {}), "at least 1"),
    (lambda: p.sync_write(30, 1, {254: [1]}), "sync write ID"),
    (lambda: p.u16(70000), "16-bit"),
])
def test_encoding_rejects_bad_values_with_a_clear_error(call, message):
    with pytest.raises(p.ProtocolError, match=message):
        call()


# ---- stream parser ----------------------------------------------------------------------------

def test_parser_yields_one_packet():
    out = StreamParser().feed(p.read(1, 36, 2))
    assert out == [Packet(1, p.Instruction.READ, b"\x24\x02")]


def test_parser_handles_byte_by_byte_feeding():
    parser = StreamParser()
    stream = p.ping(1) + p.write(2, 30, p.u16(512)) + p.action()
    got = [x for b in stream for x in parser.feed(bytes([b]))]
    assert [x.id for x in got] == [1, 2, 0xFE]
    assert parser.pending == 0


def test_parser_skips_garbage_and_reports_it():
    out = StreamParser().feed(b"\x00\x12\xff" + p.ping(7))
    assert isinstance(out[0], Rejected) and out[0].reason is RejectReason.GARBAGE
    assert out[-1] == Packet(7, 1, b"")


def test_parser_slides_over_extra_preamble_bytes():
    out = StreamParser().feed(b"\xff\xff\xff\xff" + p.ping(7)[2:])
    assert out[-1] == Packet(7, 1, b"")


def test_bad_checksum_is_rejected_with_the_claimed_id_and_the_next_packet_survives():
    bad = bytearray(p.read(4, 36, 2))
    bad[-1] ^= 0x55
    out = StreamParser().feed(bytes(bad) + p.ping(5))
    rejects = [x for x in out if isinstance(x, Rejected) and x.reason is RejectReason.BAD_CHECKSUM]
    assert rejects and rejects[0].id == 4
    assert out[-1] == Packet(5, 1, b"")


def test_corrupt_length_does_not_swallow_the_following_packet():
    bad = bytearray(p.ping(4))
    bad[3] = 40  # claims 40 more bytes: the next packet falls inside it
    out = StreamParser().feed(bytes(bad) + p.read(5, 36, 2) + bytes(40))
    assert Packet(5, 2, b"\x24\x02") in out


@pytest.mark.parametrize("length", [0, 1, 250])
def test_bad_length_is_rejected(length):
    out = StreamParser().feed(bytes((0xFF, 0xFF, 1, length)) + bytes(10))
    assert any(isinstance(x, Rejected) and x.reason is RejectReason.BAD_LENGTH for x in out)


def test_status_direction_rejects_broadcast_id_and_bit7():
    parser = StreamParser(Direction.STATUS)
    raw = p.encode_packet(0xFE, 0, b"")
    assert [x.reason for x in parser.feed(raw) if isinstance(x, Rejected)][0] is RejectReason.BAD_ID
    raw = p.encode_packet(3, 0x80, b"")
    assert any(x.reason is RejectReason.BAD_ERROR_BYTE for x in parser.feed(raw) if isinstance(x, Rejected))
    assert parser.feed(p.encode_status(3, 0x24)) == [Packet(3, 0x24, b"")]


def test_parser_buffer_is_bounded_and_linear_time():
    parser = StreamParser()
    t0 = time.perf_counter()
    for _ in range(50):
        parser.feed(b"\xff\xff\x01\xf0" + bytes(20_000))  # long claims, then garbage
        assert parser.pending < p.MAX_PACKET
    assert time.perf_counter() - t0 < 2.0
    parser.feed(b"\xff\xff\x01\x80")  # an incomplete 132-byte packet
    assert 0 < parser.pending < p.MAX_PACKET
    assert parser.reset() and parser.pending == 0


def test_parse_packets_convenience():
    data = p.encode_status(1, 0, b"\x00\x02") + b"junk" + p.encode_status(2, 0x20)
    assert [x.id for x in p.parse_packets(data)] == [1, 2]


# ---- control table ----------------------------------------------------------------------------

def test_control_table_is_consistent():
    seen = set()
    for r in ct.REGISTERS:
        span = set(range(r.address, r.end))
        assert not span & seen, r.name
        seen |= span
        assert r.end <= ct.TABLE_SIZE
        assert (r.area is ct.Area.EEPROM) == (r.address < ct.EEPROM_END)
        if r.writable:
            assert r.low is not None and r.high is not None and r.low <= r.high
            if r.default is not None:
                assert r.in_range(r.default), r.name
        assert r.size in (1, 2)


def test_control_table_key_entries():
    assert (ct.register("goal_position").address, ct.register("goal_position").size) == (30, 2)
    assert ct.register("present_position").address == 36 and not ct.register("present_position").writable
    assert ct.register("return_delay_time").default == 250
    assert ct.register("status_return_level").high == 2
    assert ct.register("lock").area is ct.Area.RAM
    assert ct.register_at(10) is None and ct.register_at(45) is None  # reserved
    assert ct.register_at(31).name == "goal_position"
    assert [r.name for r in ct.registers_in(30, 6)] == ["goal_position", "moving_speed", "torque_limit"]
    with pytest.raises(KeyError, match="no AX-12A register"):
        ct.register("nope")


def test_factory_image_defaults():
    img = ct.factory_image()
    assert ct.get(img, "model_number") == 12 and ct.get(img, "id") == 1
    assert ct.get(img, "ccw_angle_limit") == 1023 and ct.get(img, "shutdown") == 0x24
    assert ct.moving_speed_high(0, 0) == 2047 and ct.moving_speed_high(0, 1023) == 1023


# ---- wire-time model (reference §4.2) ----------------------------------------------------------

@pytest.mark.parametrize("n, read_bytes, rdt_us, expected_ms", [
    (18, 2, 0, 3.90), (18, 8, 0, 4.98), (18, 2, 500, 12.90), (9, 2, 0, 2.0),
])
def test_wire_time_model_matches_reference(n, read_bytes, rdt_us, expected_ms):
    assert p.wire_time_model(n, read_bytes, return_delay_us=rdt_us) * 1e3 == pytest.approx(expected_ms, abs=0.02)


def test_wire_time_model_isr_worst_case_and_errors():
    assert p.wire_time_model(18, 2, firmware_latency_us=152) * 1e3 == pytest.approx(6.24, abs=0.01)
    assert p.wire_time_model(0, 2) == 0.0
    with pytest.raises(ValueError):
        p.wire_time_model(-1, 2)
