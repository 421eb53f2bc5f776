"""`scarabctl view`: the daemon's telemetry served live to Foxglove over WebSocket (foxglove-sdk).

A separate process (`scarabctl view` spawns it; `python -m scarabd.view` runs it directly),
never inside the daemon: it subscribes to the PUB telemetry like the recorder (same endpoint
discovery, same CURVE options) and serves, per tick, what scarabd.foxglove_frames makes of it:
/tf, /scene, /pose and /joints as JSON channels with the well-known schemas' names and JSON
Schemas, the very bytes the recorder writes (one encoder, one contract; cheaper here than
building the SDK's protobuf objects from the same dicts), and the URDF (gait.urdf) both as
the asset ROBOT_DESCRIPTION_URI and on /robot_description, sent again to every client that
subscribes to it. A view that falls behind drops the oldest ticks, in zmq and in the SDK's
per-client queue: a live view shows now, not a backlog.

Needs the `view` extra (`pip install '.[view]'`); without it, one line and exit 2. foxglove
is imported here only, inside functions: importing this module (or scarabd.ctl) never does.
Channels, frames, rates and costs: docs/design/foxglove-view.md.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time

from scarabd.cliutil import UserError
from scarabd.foxglove_frames import (CHANNELS, JSON_SCHEMAS, ROBOT_DESCRIPTION_URI, SCHEMA_STRING,
                                     TOPIC_ROBOT_DESCRIPTION, TOPIC_SCENE, FoxgloveFrames, encode, robot_description)
from scarabd.recorder import Stop, TickSequence, no_telemetry, not_running, receive_all, subscribe
from scarabd.telemetry import TOPIC_EVENT, TOPIC_TICK
from scarabd.view_options import add_options, option_problem

RCVHWM = 500  # ticks (5 s) queued in zmq before the oldest are dropped
MISSING_EXTRA = ("scarabd-view: the Foxglove SDK (foxglove-sdk) is not installed; "
                 "install the view extra: pip install 'scarabd[view]' (from a checkout: pip install -e '.[view]')")
WARN_EVERY_S = 10.0  # at most one warning line about unusable ticks this often


# --- the server ---------------------------------------------------------------------------------


class _Subscriptions:
    """The SDK's ServerListener: notes which clients just subscribed to the latched-ish channels."""

    def __init__(self):
        self.description_due = False
        self.scene_due = False

    def on_subscribe(self, client, channel) -> None:
        if channel.topic == TOPIC_ROBOT_DESCRIPTION:
            self.description_due = True
        elif channel.topic == TOPIC_SCENE:
            self.scene_due = True  # the markers only change now and then: send them all

    def on_unsubscribe(self, client, channel) -> None:
        pass


class FoxgloveView:
    """Telemetry ticks -> the SDK's channels (no sockets of ours here: `handle` is the per-tick
    call, `serve` the loop around it)."""

    def __init__(self, foxglove, robot, urdf: str, out=None):
        self.fg = foxglove
        self.frames = FoxgloveFrames(robot)
        self.urdf = urdf
        self.out = out or sys.stderr
        self.channels = {topic: self._json_channel(topic, name) for topic, name in CHANNELS.items()}
        self.description = self._json_channel(TOPIC_ROBOT_DESCRIPTION, SCHEMA_STRING)
        self.listener = _Subscriptions()
        self.seq = TickSequence()
        self.served = 0  # ticks sent to at least one client
        self.unwatched = 0  # ticks no client subscribed to
        self.bad = 0
        self.undecodable = 0
        self._offset_ns: int | None = None  # wall clock - daemon time, fixed per daemon run
        self._restarts = 0
        self._warned_at = -float("inf")
        self._bad_since_warning = 0

    def _json_channel(self, topic: str, schema_name: str):
        schema = self.fg.Schema(name=schema_name, encoding="jsonschema",
                                data=json.dumps(JSON_SCHEMAS[schema_name], separators=(",", ":")).encode())
        return self.fg.Channel(topic, schema=schema, message_encoding="json")

    def asset(self, uri: str) -> bytes | None:
        """The SDK's asset handler: the URDF for ROBOT_DESCRIPTION_URI, nothing else."""
        return self.urdf.encode() if uri == ROBOT_DESCRIPTION_URI else None

    def send_description(self) -> None:
        self.listener.description_due = False
        self.description.log(encode(TOPIC_ROBOT_DESCRIPTION, robot_description(self.urdf)), log_time=time.time_ns())

    def count_undecodable(self) -> None:
        self.undecodable += 1
        self._warn("a message that is not scarab-telemetry/1 msgpack")

    def handle(self, topic: str, body: dict) -> None:
        if self.listener.description_due:
            self.send_description()
        if topic != TOPIC_TICK:
            if topic == TOPIC_EVENT and body.get("event") == "exit":
                print("scarabd-view: the daemon exited; serving on, waiting for it to come back", file=self.out,
                      flush=True)
            return
        tick = body.get("tick")
        if isinstance(tick, int) and not isinstance(tick, bool):
            self.seq.see(tick)
        t = body.get("t")
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not 0 <= t < 1e9:
            self._bad(f"tick {tick!r:.20}: t is {t!r:.20}")
            return
        t_ns = round(t * 1e9)
        if self._offset_ns is None or self.seq.restarts != self._restarts:  # a daemon (re)start: re-anchor
            self._offset_ns, self._restarts = time.time_ns() - t_ns, self.seq.restarts
        stamp = self._offset_ns + t_ns
        watched = [(name, ch) for name, ch in self.channels.items() if ch.has_sinks()]
        if not watched:  # nobody subscribed: nothing to make (a subscriber to /scene gets all of it)
            self.unwatched += 1
            return
        full_scene, self.listener.scene_due = self.listener.scene_due, False
        try:
            messages = self.frames.messages(body, stamp_ns=stamp, full_scene=full_scene)
            for name, ch in watched:
                msg = messages.get(name)
                if msg is not None:
                    ch.log(encode(name, msg), log_time=stamp)
        except Exception as exc:  # a garbage tick must not end the view
            self._bad(f"tick {tick!r:.20}: {exc}")
            return
        self.served += 1

    def _bad(self, why: str) -> None:
        self.bad += 1
        self._warn(why)

    def _warn(self, why: str) -> None:
        self._bad_since_warning += 1
        now = time.monotonic()
        if now - self._warned_at >= WARN_EVERY_S:
            n = self._bad_since_warning - 1
            more = f" ({n} more since the last warning)" if n else ""
            print(f"scarabd-view: warning: skipped {why}{more}; {self.bad + self.undecodable} skipped so far",
                  file=self.out, flush=True)
            self._warned_at, self._bad_since_warning = now, 0

    def summary(self) -> str:
        seq = self.seq
        return (f"{seq.count} ticks received" + (f" ({seq.first}..{seq.last})" if seq.first is not None else "")
                + f", {self.served} served, {self.unwatched} with no client, {seq.missing} missing from the "
                  f"telemetry, {self.bad} unusable, {self.undecodable} undecodable")


def serve(endpoint: str, host: str, port: int, robot, *, wait: float = 5.0, curve=None, stop: Stop | None = None,
          out=None) -> int:
    """Serve until a signal. Returns the exit status: 0 stopped, 1 no daemon / no telemetry,
    2 the address cannot be served."""
    import foxglove

    from gait.urdf import robot_urdf

    stop = stop or Stop()
    out = out or sys.stderr
    problem = not_running(endpoint)
    if problem is not None:
        print(f"scarabd-view: {problem}", file=out)
        return 1
    sub = subscribe(endpoint, (TOPIC_TICK, TOPIC_EVENT), curve=curve, rcvhwm=RCVHWM)
    server = None
    try:
        if not sub.poll(int(wait * 1000)):
            print(f"scarabd-view: {no_telemetry(endpoint, wait, curve)}", file=out)
            return 1
        view = FoxgloveView(foxglove, robot, robot_urdf(robot), out=out)
        try:
            server = foxglove.start_server(name="scarabd", host=host, port=port, asset_handler=view.asset,
                                           server_listener=view.listener)
        except Exception as exc:  # address in use, not ours to bind
            print(f"scarabd-view: cannot serve on {host}:{port}: {exc}", file=out)
            return 2
        from scarabd.layouts import LAYOUT_PATH

        print(f"scarabd-view: serving {endpoint} on ws://{host}:{server.port} (Foxglove: Open connection, "
              f"Foxglove WebSocket; or {server.app_url()}); layout {LAYOUT_PATH}", file=out, flush=True)
        while not stop.reason:
            if sub.poll(100):
                receive_all(sub, view.handle, view.count_undecodable)
            elif view.listener.description_due:
                view.send_description()
    finally:
        sub.close()
        if server is not None:
            server.stop()
    print(f"scarabd-view: {view.summary()}; stopped by {stop.reason}", file=out, flush=True)
    return 0


# --- the command line ---------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from scarabd.cliutil import DefaultsHelpFormatter
    from scarabd.endpoints import client_endpoints

    p = argparse.ArgumentParser(prog="scarabd-view", description="Serve scarabd telemetry to Foxglove (WebSocket)",
                                formatter_class=DefaultsHelpFormatter)
    add_options(p)
    p.add_argument("--telemetry", default=None, metavar="ADDR",
                   help=f"daemon PUB address (default: $SCARABD_TELEMETRY, else found as scarabctl finds it: "
                        f"now {client_endpoints().telemetry})")
    p.add_argument("--server-key", metavar="FILE", default=None,
                   help="CURVE: the daemon's public key file (default: $SCARABD_SERVER_KEY, else no CURVE)")
    p.add_argument("--client-key", metavar="FILE", default=None,
                   help="CURVE: this client's secret key file (default: $SCARABD_CLIENT_KEY, else no CURVE)")
    return p


def main(argv=None) -> int:
    from scarabd.endpoints import client_endpoints
    from scarabd.security import client_curve

    args = build_parser().parse_args(argv)
    try:
        import foxglove  # noqa: F401 (the extra: checked before anything else is done)
    except ImportError:
        print(MISSING_EXTRA, file=sys.stderr)
        return 2
    from gait.robot import load_robot

    stop = Stop()
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        problem = option_problem(args)
        if problem is not None:
            raise UserError(problem)
        curve = client_curve(args.server_key, args.client_key)
        robot = load_robot(args.robot)
    except (UserError, ValueError) as exc:  # ValueError: KeyFileError, RobotConfigError
        print(f"scarabd-view: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"scarabd-view: {args.robot}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    endpoint = client_endpoints(telemetry=args.telemetry).telemetry
    return serve(endpoint, args.host, args.port, robot, wait=args.wait, curve=curve, stop=stop)


if __name__ == "__main__":
    sys.exit(main())
