"""Fuzzing: random and mutated byte streams never crash or hang the parser, the emulator or the
driver's decoding (the SDK's receive path plus classify_reply), each example in bounded time."""
import random
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal import protocol1 as p
from hal.dynamixel import Comm, DynamixelBus, SampleFlag, classify_reply
from hal.emulator.bus import AX12Chain, FollowerBackend
from hal.emulator.faults import FaultSpecError, parse_faults
from hal.emulator.pty_bus import PtyBus
from hal.protocol1 import Direction, Packet, Rejected, StreamParser

FUZZ = settings(max_examples=150, deadline=500, suppress_health_check=[HealthCheck.too_slow])

random_bytes = st.binary(max_size=2048)
servo_ids = st.sampled_from([0, 1, 2, 7, 18, 253, p.BROADCAST_ID])


@st.composite
def instructions(draw):
    sid = draw(servo_ids)
    kind = draw(st.sampled_from(["ping", "read", "write", "reg", "action", "reset", "sync", "raw"]))
    if kind == "ping":
        return p.ping(sid)
    if kind == "read":
        return p.read(sid, draw(st.integers(0, 60)), draw(st.integers(0, 60)))
    if kind in ("write", "reg"):
        data = draw(st.binary(min_size=1, max_size=8))
        return (p.write if kind == "write" else p.reg_write)(sid, draw(st.integers(0, 60)), data)
    if kind == "action":
        return p.action(sid)
    if kind == "reset":
        return p.reset(sid)
    if kind == "sync":
        n = draw(st.integers(1, 4))
        ids = draw(st.lists(st.integers(0, 20), min_size=1, max_size=6, unique=True))
        return p.sync_write(draw(st.integers(0, 55)), n, {i: draw(st.binary(min_size=n, max_size=n)) for i in ids})
    return p.encode_instruction(sid, draw(st.integers(0, 255)), draw(st.binary(max_size=12)))


@st.composite
def mutated_streams(draw):
    data = bytearray(b"".join(draw(st.lists(instructions(), min_size=1, max_size=12))))
    for _ in range(draw(st.integers(0, 6))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "ff"]))
        k = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[k] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            data[k:k] = draw(st.binary(min_size=1, max_size=4))
        elif op == "delete" and data:
            del data[k]
        else:
            data[k:k] = b"\xff\xff"
    return bytes(data)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(points, points[1:])]


# ---- the parser -------------------------------------------------------------------------------

@FUZZ
@given(data=random_bytes, direction=st.sampled_from(list(Direction)))
def test_parser_never_raises_and_stays_bounded(data, direction):
    parser = StreamParser(direction)
    for item in parser.feed(data):
        assert isinstance(item, (Packet, Rejected))
        if isinstance(item, Packet):
            assert item.encode() in data  # only real, checksum-correct packets come out
    assert parser.pending < p.MAX_PACKET


@FUZZ
@given(data=mutated_streams(), cuts=st.lists(st.integers(0, 4096), max_size=10))
def test_parser_result_does_not_depend_on_chunking(data, cuts):
    whole = [x for x in StreamParser().feed(data) if isinstance(x, Packet)]
    parser = StreamParser()
    pieces = [x for c in chunked(data, cuts) for x in parser.feed(c) if isinstance(x, Packet)]
    assert pieces == whole


@FUZZ
@given(garbage=st.binary(max_size=300).map(lambda b: b.replace(b"\xff", b"")), packets=st.lists(instructions(), min_size=1, max_size=5))
def test_parser_resynchronises_after_garbage(garbage, packets):
    got = [x for x in StreamParser().feed(garbage + b"".join(packets)) if isinstance(x, Packet)]
    assert [x.encode() for x in got] == packets


# ---- the emulator -----------------------------------------------------------------------------

def _status_only(out: bytes, ids: set[int]) -> None:
    items = StreamParser(Direction.STATUS).feed(out)
    assert all(isinstance(x, Packet) for x in items), items  # replies are always well formed
    assert all(x.id in ids for x in items)


@FUZZ
@given(data=random_bytes, cuts=st.lists(st.integers(0, 4096), max_size=6))
def test_emulator_survives_random_bytes(data, cuts):
    chain = AX12Chain(range(1, 8), eeprom={})
    ids = {0, 1, 2, 3, 4, 5, 6, 7}  # RESET/ID writes may move servos to other IDs
    for k, chunk in enumerate(chunked(data, cuts)):
        out = chain.feed(chunk, now=k * 1e-3) + chain.poll(k * 1e-3 + 1.0)
        _status_only(out, ids | set(chain.ids))


@FUZZ
@given(data=mutated_streams(), timed=st.booleans())
def test_emulator_survives_mutated_streams_and_still_answers(data, timed):
    faulty = AX12Chain(range(1, 8), faults="drop=0.1,corrupt=0.1,truncate=0.1,late=0.1,echo=0.2,seed=1")
    out = faulty.feed(data, now=1.0 if timed else None) + faulty.poll(5.0 if timed else None)
    assert isinstance(out, bytes)
    # whatever the stream did to the servos, after a pause a clean PING is understood
    chain = AX12Chain(range(1, 8), eeprom={})
    chain.feed(data, now=1.0)
    chain.poll(1.5)
    unique = [i for i in chain.ids if chain.ids.count(i) == 1]
    if unique:
        got = p.parse_packets(chain.feed(p.ping(unique[0]), now=2.0) + chain.poll(2.1))
        assert [x.id for x in got] == [unique[0]]


# ---- the driver's decoding --------------------------------------------------------------------

class ScriptedPort:
    """Stands in for PortHandler: whatever the host sends, the next canned bytes come back.
    The packet timeout fires once the canned bytes are used up, so nothing can spin forever."""

    def __init__(self, chunks: list[bytes]):
        self.chunks = list(chunks)
        self.pending = b""
        self.is_using = False
        self.tx_time_per_byte = 0.01
        self.baudrate = 1_000_000

    def clearPort(self):  # noqa: N802
        self.pending = self.chunks.pop(0) if self.chunks else b""

    def writePort(self, packet):  # noqa: N802
        return len(packet)

    def readPort(self, length):  # noqa: N802
        out, self.pending = self.pending[:length], self.pending[length:]
        return out

    def getBytesAvailable(self):  # noqa: N802
        return len(self.pending)

    def setPacketTimeout(self, n):  # noqa: N802
        pass

    def isPacketTimeout(self):  # noqa: N802
        return not self.pending

    def closePort(self):  # noqa: N802
        pass


def scripted_bus(chunks: list[bytes], ids=(1, 2, 3)) -> DynamixelBus:
    bus = DynamixelBus("/dev/null", ids)
    bus._port = ScriptedPort(chunks)
    bus._open = True
    return bus


@FUZZ
@given(chunks=st.lists(st.one_of(random_bytes, mutated_streams(),
                                 st.builds(lambda i, e, d: p.encode_packet(i, e, d), servo_ids,
                                           st.integers(0, 255), st.binary(max_size=10))),
                       min_size=1, max_size=12))
def test_driver_decoding_never_crashes_on_any_reply(chunks):
    bus = scripted_bus(chunks)
    t0 = time.perf_counter()
    for r in (bus.ping(1), bus.read(2, 36, 8), bus.write(3, 25, [1])):
        assert isinstance(r.comm, Comm)
        if r.comm is Comm.OK:
            assert r.error <= 0x7F
    for s in bus.read_states().values():
        assert isinstance(s.flags, SampleFlag)
        if s.ok:
            assert all(v is not None for v in (s.position, s.speed, s.load, s.voltage, s.temperature))
    assert time.perf_counter() - t0 < 0.5


@FUZZ
@given(tx=st.lists(st.integers(0, 255), max_size=12), rx=st.one_of(st.none(), st.lists(st.integers(0, 255), max_size=64)),
       result=st.sampled_from([0, -3001, -3002, -1000, -1001, -9000]), read_length=st.one_of(st.none(), st.integers(1, 50)))
def test_classify_reply_is_total(tx, rx, result, read_length):
    r = classify_reply(tx, rx, result, read_length)
    if r.comm is Comm.OK:
        assert len(r.data) == (read_length or 0) or (r.data == b"" and r.error & 0x58)


@FUZZ
@given(st.integers(0, 255))
def test_error_decoding_round_trips(bits):
    names = p.decode_error(bits)
    masks = dict((n, m) for m, n in p.ERROR_NAMES)
    assert sum(masks[n] for n in names) == bits


# ---- end to end on a pty -----------------------------------------------------------------------

class Babbler:
    """A 'bus' that answers every write with random bytes, sometimes valid-looking packets."""

    def __init__(self, seed: int):
        self.rng = random.Random(seed)

    def feed(self, data, now=None, baud=None):
        r = self.rng.random()
        if r < 0.3:
            return self.rng.randbytes(self.rng.randint(0, 40))
        if r < 0.6:
            return p.encode_packet(self.rng.choice([1, 2, 3, 200]), self.rng.randint(0, 0x7F),
                                   self.rng.randbytes(self.rng.randint(0, 12)))
        return b""

    def poll(self, now=None):
        return b""

    def next_due(self):
        return None


def test_driver_on_a_babbling_bus_stays_within_its_timeouts():
    with PtyBus(Babbler(7)) as server, DynamixelBus(server.path, (1, 2, 3), packet_timeout_ms=3.0) as bus:
        for _ in range(30):
            t0 = time.perf_counter()
            samples = bus.read_states()
            assert time.perf_counter() - t0 < 0.5  # bounded (nominally 3 x 3 ms), whatever comes back
            assert set(samples) == {1, 2, 3}
        bus.self_check()


def _soak(ticks: int, faults: str) -> None:
    backend = FollowerBackend(18, position=[100 + 40 * k for k in range(18)])
    chain = AX12Chain(range(1, 19), backend, faults, wire_timing=False)
    with PtyBus(chain) as server, DynamixelBus(server.path, range(1, 19), packet_timeout_ms=3.0,
                                                reprobe_every=5) as bus:
        good = 0
        for _ in range(ticks):
            for sid, s in bus.read_states().items():
                if s.ok:
                    good += 1
                    assert s.position == 100 + 40 * (sid - 1)  # never another servo's data
            bus.write_goals({i: 100 + 40 * (i - 1) for i in range(1, 19)})
        assert good > ticks * 18 * 0.3


def test_driver_under_every_fault_at_once():
    _soak(15, "drop=0.1,corrupt=0.1,truncate=0.1,late=0.1,late_by=0.004,echo=0.3,seed=2")


@pytest.mark.slow
def test_driver_soak_under_every_fault_at_once():
    _soak(1000, "drop=0.05,corrupt=0.05,truncate=0.05,late=0.05,late_by=0.004,echo=0.3,seed=9")


@FUZZ
@given(st.one_of(st.text(max_size=60),
                 st.lists(st.sampled_from(["drop=0.1", "echo", "missing=2", "brownout@1", "idreset=3@0.5",
                                           "late_by=0.01", "seed=4", "=", "@", ",", "+", "x", "1e9", "-1"]),
                          max_size=8).map(",".join)))
def test_fault_spec_parser_fails_only_with_a_clear_error(spec):
    try:
        parse_faults(spec)
    except FaultSpecError as exc:
        assert str(exc)
