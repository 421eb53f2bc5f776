"""The daemon's PUB side: every tick frame, the decimated state topic, the status once a
second, and the control thread's events, in the order the loop produced them.

The PUB is a plain socket used from the asyncio thread only: a NOBLOCK send on a PUB never
waits (a slow subscriber just loses messages past the HWM, counted as `telemetry_dropped`).
All messages go out through `send`, the one path to the socket.
"""
from __future__ import annotations

import asyncio
from typing import Callable

import msgpack
import zmq

from scarabd import telemetry as tel

STATUS_TICKS = 100  # the status topic: once a second


def open_pub(zctx: zmq.Context, hwm: int) -> zmq.Socket:
    pub = zctx.socket(zmq.PUB)
    pub.linger = 0
    pub.sndhwm = hwm
    return pub


class TelemetryPublisher:
    def __init__(self, pub: zmq.Socket, mailbox, events: tel.EventQueue, counters: dict, t0_ns: int,
                 decimation: int, status: Callable[[], dict], on_event: Callable[[int, str, dict], None]):
        self.pub = pub
        self.mailbox = mailbox  # the control loop's tick frames (scarabd.telemetry.Mailbox)
        self.events = events
        self.counters = counters  # shared with the status: telemetry_dropped is counted here
        self.t0_ns = t0_ns
        self.decimation = decimation  # the state topic: every Nth tick
        self.status = status
        self.on_event = on_event  # (t_ns, name, fields): the event's log line, after it is sent
        self.latest: tel.TickFrame | None = None
        self.wake = asyncio.Event()  # set (thread-safely) by the mailbox when a frame arrives

    def send(self, topic: str, data: bytes) -> None:
        try:
            self.pub.send_multipart([topic.encode(), data], flags=zmq.NOBLOCK)
        except zmq.Again:
            self.counters["telemetry_dropped"] += 1

    def publish(self, topic: str, msg: dict) -> None:
        self.send(topic, msgpack.packb(msg))

    async def run(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            self.publish_pending()

    def publish_pending(self) -> None:
        """Every tick frame and event the loop produced since the last call, in order."""
        # Every frame since the last wake-up, not just the latest: when this side falls a
        # few ticks behind (a loaded machine), subscribers and recordings still see each tick.
        for frame in self.mailbox.drain():
            if self.latest is not None and frame.seq == self.latest.seq:
                continue
            self.latest = frame
            data = msgpack.packb(tel.tick_message(frame, self.t0_ns))
            self.send(tel.TOPIC_TICK, data)
            if frame.tick % self.decimation == 0:
                self.send(tel.TOPIC_STATE, data)
            if frame.tick % STATUS_TICKS == 0:
                # Right after a tick, so computing the status never overlaps a deadline
                # (the control thread would wait for the GIL): docs/design/daemon.md.
                self.publish(tel.TOPIC_STATUS, self.status())
        self.publish_events()

    def publish_events(self) -> None:
        """The control thread's events since the last call: each on the event topic, then logged."""
        for t_ns, name, fields in self.events.drain():
            self.publish(tel.TOPIC_EVENT, tel.event_message(t_ns, self.t0_ns, name, fields))
            self.on_event(t_ns, name, fields)

    def publish_exit(self, t_ns: int, code: int) -> None:
        """The last message of a run: subscribers and the recorder take it as the end of the stream."""
        self.publish(tel.TOPIC_EVENT, tel.event_message(t_ns, self.t0_ns, "exit", {"torque": False, "code": code}))
