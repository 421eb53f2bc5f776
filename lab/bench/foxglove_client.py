"""A client of Foxglove's WebSocket protocol, as much as the view's tests and bench need.

foxglove-sdk names the protocol `foxglove.sdk.v1` (formerly `foxglove.websocket.v1`; the wire
format is the same): JSON control ops (serverInfo, advertise, subscribe, fetchAsset), then binary
frames, a message being opcode 0x01 + u32 subscription id + u64 log time + payload. Needs the
`websockets` package (the view and dev extras carry it).

`python -m lab.bench.foxglove_client URL TOPIC...` is such a client in a process of its own (a
bench's, so that it shares no GIL with the daemon it measures): it subscribes, receives until
its stdin closes, then prints one JSON line, {topic: messages} and the tick numbers of /joints.
"""
from __future__ import annotations

import json
import re
import struct
import sys
import threading
import time

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
SERVING = re.compile(r"on ws://[\w.:\[\]-]+?:(\d+)")  # the view's "serving ... on ws://HOST:PORT" line


class FoxgloveClient:
    """One connection: `wait_advertised`, `subscribe`, then `receive` (topic, log_time, payload)."""

    def __init__(self, url: str, open_timeout: float = 20.0):
        from websockets.sync.client import connect
        from websockets.typing import Subprotocol

        connecting = connect(url, subprotocols=[Subprotocol(p) for p in SUBPROTOCOLS], max_size=None,
                             open_timeout=open_timeout)
        self.ws = connecting.__enter__()  # the connection (websockets 17 warns about a bare connect())
        self.channels: dict[int, dict] = {}
        self.server_info: dict | None = None
        self.subscriptions: dict[int, str] = {}
        self.assets: dict[int, tuple[int, bytes]] = {}

    def close(self) -> None:
        self.ws.close()

    def _take(self, raw) -> tuple | None:
        """One frame: control ops are kept; a message is returned as (topic, log_time, payload)."""
        if isinstance(raw, str):
            op = json.loads(raw)
            if op["op"] == "serverInfo":
                self.server_info = op
            elif op["op"] == "advertise":
                self.channels.update({c["id"]: c for c in op["channels"]})
            return None
        if raw[0] == 0x01:
            sub, log_time = struct.unpack_from("<IQ", raw, 1)
            return self.subscriptions[sub], log_time, raw[13:]
        if raw[0] == 0x04:  # fetchAsset response: u32 request id, u8 status, u32 error length, error, data
            request, status, n = struct.unpack_from("<IBI", raw, 1)
            self.assets[request] = (status, raw[10 + n:])
        return None

    def wait_advertised(self, topics, timeout: float = 20.0) -> dict[str, dict]:
        """topic -> channel, once every one of `topics` is advertised (TimeoutError otherwise)."""
        deadline = time.monotonic() + timeout
        while not set(topics) <= {c["topic"] for c in self.channels.values()}:
            self._take(self.ws.recv(timeout=max(0.01, deadline - time.monotonic())))
        return {c["topic"]: c for c in self.channels.values()}

    def subscribe(self, topics) -> None:
        by_topic = {c["topic"]: cid for cid, c in self.channels.items()}
        subs = [{"id": i, "channelId": by_topic[t]} for i, t in enumerate(topics, start=len(self.subscriptions))]
        self.subscriptions.update({s["id"]: t for s, t in zip(subs, topics)})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def fetch_asset(self, uri: str, request: int = 7) -> None:
        self.ws.send(json.dumps({"op": "fetchAsset", "uri": uri, "requestId": request}))

    def receive(self, seconds: float | None = None, until=None, timeout: float = 20.0, stop=None) -> list[tuple]:
        """Messages for `seconds`, or until until(messages) holds (AssertionError after timeout),
        or until stop() is true (checked at least every 0.2 s)."""
        out: list[tuple] = []
        end = time.monotonic() + (seconds if seconds is not None else timeout)
        while (left := end - time.monotonic()) > 0 and not (stop is not None and stop()):
            try:
                raw = self.ws.recv(timeout=min(left, 0.2) if stop is not None else left)
            except TimeoutError:
                if stop is not None:
                    continue
                break
            m = self._take(raw)
            if m is not None:
                out.append(m)
                if until is not None and until(out):
                    return out
        assert until is None, f"not there within {timeout} s; got {len(out)} messages"
        return out


def serving_port(stderr) -> tuple[int, list[str]]:
    """The port from the view's "serving ... on ws://HOST:PORT" line, read off its stderr, and the
    lines read up to it (RuntimeError with them when the view ends before serving)."""
    lines = []
    while True:
        line = stderr.readline()
        if not line:
            raise RuntimeError("the view ended before serving: " + "".join(lines) + stderr.read())
        lines.append(line)
        m = SERVING.search(line)
        if m:
            return int(m.group(1)), lines


def main(argv=None) -> int:
    url, *topics = (sys.argv[1:] if argv is None else argv)
    client = FoxgloveClient(url)
    client.wait_advertised(topics)
    client.subscribe(topics)
    print("subscribed", flush=True)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    counts: dict[str, int] = {}
    ticks: list[int] = []
    for topic, _, payload in client.receive(seconds=24 * 3600, stop=done.is_set):
        counts[topic] = counts.get(topic, 0) + 1
        if topic == "/joints":
            tick = json.loads(payload).get("tick")
            if isinstance(tick, int):
                ticks.append(tick)
    client.close()
    print(json.dumps({"messages": counts, "ticks": ticks}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
