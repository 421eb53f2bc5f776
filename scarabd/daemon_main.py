"""`scarabd`: the controller daemon.

Threads:
    control  (scarabd.loop.ControlLoop) the 10 ms loop, SCHED_FIFO when allowed; the only
             code touching the HAL and the controller.
    main     asyncio: the ZeroMQ ROUTER (commands) and PUB (telemetry), logging, signals.
Hand-offs: commands -> SimpleQueue inbox (applied at the next tick, answered through a
future); ticks -> Mailbox (latest + a bounded backlog, so each tick is published); events ->
bounded EventQueue.

SIGTERM / SIGINT / the `shutdown` command: stop walking, sit down, torque off, exit 0.
"""
from __future__ import annotations

import argparse
import asyncio
import gc
import os
import signal
import sys
import time
from dataclasses import replace

import msgpack
import zmq
import zmq.asyncio

from gait.controller import Controller, GaitMode, Velocity
from gait.patterns import GAIT_NAMES
from gait.robot import load_robot
from gait.trajectory import SwingShape
from scarabd import commands as proto
from scarabd import telemetry as tel
from scarabd.commands import Code, CommandError, Limits, ReplyCache, Rules
from scarabd.config import (ConfigError, DaemonConfig, build_estimator, estimator_kind, estimator_names,
                            load_config, parse_port)
from scarabd.endpoints import ipc_path, prepare_ipc
from scarabd.fault_injection import FaultContext, apply_fault, fault_names
from scarabd.lifecycle import Lifecycle, Supervisor
from estimator.guarded import GuardedEstimator, GuardPolicy
from scarabd.estimator_slots import EstimatorSlots, file_spec, parse_legs
from scarabd.logging_setup import configure_logging, get_logger
from scarabd.loop import ControlLoop
from scarabd.hal_backends import HalError, open_hal
from scarabd import security
from scarabd import watchdog as wd
from scarabd.sdnotify import Notifier, watchdog_interval_s

VERSION = "0.1.0"
MAX_INFLIGHT = 64  # commands waiting for the control loop; more get "busy"
COMMAND_TIMEOUT_S = 1.0  # the loop answers within a tick; this only guards a stuck loop
MAX_FRAME_BYTES = 65536  # zmq drops the peer beyond this; up to it, oversized = error reply
STATUS_TICKS = 100  # the status topic: once a second
ESTIMATOR_COMMANDS = ("estimator", "estimator_load", "estimator_rearm")  # prepared off the loop


def velocity_limits(ctl: Controller) -> Limits:
    """Per-axis limits of the fastest gait and swing shape (the controller scales combined
    commands to the current gait; beyond these no gait can go)."""
    best = [0.0, 0.0, 0.0]
    for gait in GAIT_NAMES:
        for shape in SwingShape:
            ctl.set_gait(gait)
            ctl.set_swing(shape.value)
            for axis, probe in enumerate((Velocity(10, 0, 0), Velocity(0, 10, 0), Velocity(0, 0, 10))):
                v = ctl.clamp_velocity(probe)
                best[axis] = max(best[axis], abs((v.vx, v.vy, v.yaw_rate)[axis]))
    return Limits(*best)


def another_daemon_answers(address: str, timeout_ms: int = 300, curve: security.CurveServer | None = None) -> bool:
    """Binding an ipc path that exists would steal it from a running daemon: ask it first.
    Under CURVE the probe uses the server's own key pair, which its authenticator accepts."""
    path = ipc_path(address)
    if path is None or not path.exists():
        return False
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.DEALER)
    s.linger = 0
    s.sndtimeo = timeout_ms
    try:
        if curve is not None:
            security.make_curve_client(s, curve.keys, curve.keys.public)
            timeout_ms = max(timeout_ms, 1000)  # the handshake and the ZAP round trip come first
        s.connect(address)
        s.send_multipart([b"", proto.request("scarabd-probe", 0, "status")])
        return bool(s.poll(timeout_ms))
    except zmq.Again:
        return False
    finally:
        s.close()


class Daemon:
    def __init__(self, cfg: DaemonConfig, stats_capacity: int = 6000):
        self.cfg = cfg
        self.stats_capacity = stats_capacity
        self.log = get_logger()
        self.t0_ns = time.monotonic_ns()
        self.counters = {"requests": 0, "errors": 0, "retries": 0, "telemetry_dropped": 0}
        self.cache = ReplyCache()
        self.inflight: dict[tuple[str, int], asyncio.Task] = {}
        self.latest: tel.TickFrame | None = None
        self.exit_code = 0
        self._overrun_log_ns = 0
        self._stop = asyncio.Event()
        self._wake = asyncio.Event()
        self.notifier = Notifier()  # systemd notify (a no-op outside systemd)
        self.curve: security.CurveServer | None = None
        self.authenticator = None
        self._rejected_keys: set[bytes] = set()
        self.watchdog: wd.WatchdogState | None = None  # set when systemd asked for pings
        self.watchdog_interval_s: float | None = None

    # --- start-up ---------------------------------------------------------------------------
    def _build(self) -> None:
        cfg = self.cfg
        robot = self.robot = load_robot(cfg.robot_description)

        def make_controller() -> Controller:
            # Hot swap and the guarded fallback (scarabd.estimator_slots); events resolved late,
            # as self.events is made after the probe controller.
            slots = EstimatorSlots(build_estimator(cfg.estimator, robot),
                                   emit=lambda name, **fields: self.events.post(name, **fields))
            ctl = Controller(robot, slots, gait=cfg.gait, mode=cfg.mode, swing=cfg.swing)
            ctl.max_speed()  # plans and caches the nominal swing now, not in the first walk tick
            return ctl

        probe = make_controller()  # a throwaway: the control thread gets its own below
        sit_joints = probe.sit_joints()
        self.rules = Rules(
            limits=velocity_limits(probe),
            gaits=GAIT_NAMES,
            modes=tuple(m.value for m in GaitMode),
            check_estimator=estimator_kind,
            fault_injection=cfg.fault_injection,
            faults=fault_names(),
        )
        self.hal = open_hal(cfg.hal, robot, sit_joints, terrain=cfg.terrain, seed=cfg.seed,
                            ports=dict(cfg.ports), packet_timeout_ms=cfg.packet_timeout_ms)
        self.events = tel.EventQueue()
        self.sup = Supervisor(make_controller, self.hal.torque, self.events.post,
                              int(cfg.deadman_timeout * 1e9))
        self.sup.configure_safety(cfg.safety_config())  # scarabd.safety: the [safety] watches
        self.sup.configure(held=self.hal.held_at_open)
        if cfg.fault_injection:
            self.sup.inject = lambda args: apply_fault(FaultContext(self.hal, self.sup, self.loop), args)
        self.loop = ControlLoop(
            self.hal, self.sup, self.events, fifo=cfg.fifo, rt_priority=cfg.rt_priority,
            rt_cpu=cfg.rt_cpu, mlock=cfg.mlock, timer_slack_ns=cfg.timer_slack_ns, spin_ns=cfg.spin_us * 1000,
            max_consecutive_overruns=cfg.max_consecutive_overruns, stats_capacity=self.stats_capacity,
        )

    def _bind(self) -> None:
        cfg = self.cfg
        for address in (cfg.command_endpoint, cfg.telemetry_endpoint):
            prepare_ipc(address)
        self.zctx = zmq.Context()
        actx = zmq.asyncio.Context.shadow(self.zctx)
        self.router = actx.socket(zmq.ROUTER)
        self.router.linger = 0
        self.router.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
        # The PUB is a plain socket used from the asyncio thread only: a NOBLOCK send on a
        # PUB never waits (a slow subscriber just loses messages past the HWM).
        self.pub = self.zctx.socket(zmq.PUB)
        self.pub.linger = 0
        self.pub.sndhwm = cfg.telemetry_hwm
        if self.curve is not None:
            self.authenticator, self.allow_list = security.start_authenticator(
                self.zctx, self.curve, on_reject=self._curve_rejected)
            for sock in (self.router, self.pub):
                security.make_curve_server(sock, self.curve)
        for sock, address in ((self.router, cfg.command_endpoint), (self.pub, cfg.telemetry_endpoint)):
            try:
                sock.bind(address)
            except zmq.ZMQError as exc:
                raise HalError(f"cannot bind {address}: {exc}") from None

    async def run(self) -> int:
        cfg = self.cfg
        aloop = asyncio.get_running_loop()
        try:
            if cfg.curve:  # keys first: a bad key is a config error, before anything opens
                self.curve = security.load_curve_server(cfg.curve_secret_key, cfg.curve_authorized_clients)
            if another_daemon_answers(cfg.command_endpoint, curve=self.curve):  # before the (slow) world is built
                raise HalError(f"another scarabd is already running at {cfg.command_endpoint}")
            self._build()
            self._bind()
        except HalError as exc:  # the HAL or the endpoints are not usable
            self.log.error("startup_failed", error=str(exc))
            self.notifier.status(f"startup failed: {exc}")
            if hasattr(self, "hal"):
                self.hal.close()
            self._stop_authenticator()
            return 1
        except ValueError as exc:  # the robot description or estimator named by the config
            print(f"scarabd: {exc}", file=sys.stderr)
            return 2
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                aloop.add_signal_handler(sig, self._on_signal, sig)
            except (ValueError, RuntimeError):  # not the main thread (in-process benches)
                pass
        sys.setswitchinterval(cfg.switch_interval)
        # Everything allocated so far is permanent: keep it out of every later collection. Done
        # before the control thread starts, as a full pass holds the GIL for 10-25 ms.
        gc.collect()
        gc.freeze()
        self.loop.mailbox.set_waker(lambda: aloop.call_soon_threadsafe(self._wake.set))
        self.loop.start()
        while not self.loop.started.is_set():
            await asyncio.sleep(0.005)
        tasks = [aloop.create_task(c) for c in (self._serve_commands(), self._publish_ticks(),
                                                self._watch_loop())]
        watchdog_s = watchdog_interval_s()
        if watchdog_s is not None:
            tasks.append(aloop.create_task(self._feed_watchdog(watchdog_s)))
        self._log_events()
        rt = self.loop.rt
        if cfg.fifo is True and not rt.fifo:
            self.log.error("realtime_required", reason=rt.reason)
            self.exit_code = 1
            self._stop.set()
        self.log.info("ready", hal=self.hal.kind, command=cfg.command_endpoint,
                      telemetry=cfg.telemetry_endpoint, fifo=rt.fifo, pid=os.getpid())
        if cfg.fault_injection:
            self.log.warning("fault_injection_enabled", faults=list(self.rules.faults))
        if self.curve is not None:
            self.log.info("curve_enabled", authorized_clients=len(self.curve.clients))
        self.notifier.ready(self._status_line())
        await self._stop.wait()
        await self._shutdown()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        self._log_events()
        # A linger lets the last replies and the exit event reach local peers (behind a backlog
        # of ticks on a slow host, 200 ms was seen to be too short); the loop is over by now.
        self.router.close(linger=1000)
        self.pub.close(linger=1000)
        self._stop_authenticator()
        self.zctx.term()
        self.log.info("exit", code=self.exit_code)
        return self.exit_code

    def _on_signal(self, sig) -> None:
        if self._stop.is_set():
            self.log.warning("already_stopping", signal=signal.Signals(sig).name)
            return
        self.log.info("signal", signal=signal.Signals(sig).name)
        self._stop.set()

    async def _shutdown(self) -> None:
        """Sit down, torque off. Telemetry and commands keep running until the robot is seated."""
        self.notifier.stopping("stopping: sitting down, then torque off")
        self.log.info("stopping", lifecycle=self.sup.state.value)
        if self.loop.alive:
            self.loop.submit("shutdown", {}, time.monotonic_ns())
            deadline = time.monotonic() + self.cfg.shutdown_timeout
            while not self.loop.finished.is_set() and time.monotonic() < deadline and self.loop.alive:
                await asyncio.sleep(0.02)
            if not self.loop.finished.is_set():
                self.log.error("sit_timeout", timeout_s=self.cfg.shutdown_timeout)
                self.exit_code = 1
        self.loop.stop()
        self.loop.mailbox.set_waker(None)
        self.hal.close()  # torque off (again): never leave the servos powered behind us
        # The loop's last ticks and events (seated, torque off, lifecycle) go out before "exit",
        # which subscribers and the recorder take as the end of the stream.
        self._publish_pending()
        self._publish(tel.TOPIC_EVENT, tel.event_message(time.monotonic_ns(), self.t0_ns, "exit",
                                                         {"torque": False, "code": self.exit_code}))

    # --- commands --------------------------------------------------------------------------------
    async def _serve_commands(self) -> None:
        while True:
            frames = await self.router.recv_multipart()
            rx_ns = time.monotonic_ns()
            self.counters["requests"] += 1
            try:
                envelope, payload = proto.split_envelope(frames)
                req = proto.parse_request(payload, self.rules)
            except CommandError as exc:
                self._reply(proto.error_envelope(frames), proto.error_reply(exc.seq, exc.code, exc.message))
                continue
            cached = self.cache.get(req.client, req.seq)
            if cached is not None:
                self.counters["retries"] += 1
                self._send(envelope, cached)
                continue
            key = (req.client, req.seq)
            if key in self.inflight:  # a retry of a request still executing: answer both
                self.counters["retries"] += 1
                asyncio.get_running_loop().create_task(self._answer_later(key, envelope))
                continue
            if len(self.inflight) >= MAX_INFLIGHT:
                self._reply(envelope, proto.error_reply(req.seq, Code.BUSY, "too many commands in flight"))
                continue
            task = asyncio.get_running_loop().create_task(self._execute(req, rx_ns))
            self.inflight[key] = task
            task.add_done_callback(lambda t, key=key, env=envelope: self._finish(key, env, t))

    def _finish(self, key, envelope, task: asyncio.Task) -> None:
        del self.inflight[key]
        if task.cancelled():
            return
        exc = task.exception()
        reply = task.result() if exc is None else proto.error_reply(key[1], Code.INTERNAL, f"{type(exc).__name__}: {exc}")
        data = proto.encode(reply)
        self.cache.put(key[0], key[1], data)
        self._send(envelope, data)
        if not reply["ok"]:
            self.counters["errors"] += 1

    async def _answer_later(self, key, envelope) -> None:
        task = self.inflight.get(key)
        if task is not None:
            await asyncio.wait([task])
        data = self.cache.get(*key)
        if data is not None:
            self._send(envelope, data)

    async def _execute(self, req: proto.Request, rx_ns: int) -> dict:
        if req.cmd == "status":
            return proto.ok_reply(req.seq, self.status())
        if req.cmd == "shutdown":
            self.log.info("shutdown_requested", client=req.client)
            self._stop.set()
            return proto.ok_reply(req.seq, {"lifecycle": self.sup.state.value, "stopping": True})
        args = dict(req.args)
        if req.cmd in ESTIMATOR_COMMANDS:
            try:  # built here, off the control thread: it may read a model file
                args.update(self._prepare_estimator(req.cmd, args))
            except (ValueError, OSError) as exc:
                self.log.warning("estimator_refused", cmd=req.cmd, error=str(exc))
                return proto.error_reply(req.seq, Code.BAD_ARGS, str(exc))
        fut = self.loop.submit(req.cmd, args, rx_ns)
        try:
            outcome, value = await asyncio.wait_for(asyncio.wrap_future(fut), COMMAND_TIMEOUT_S)
        except asyncio.TimeoutError:
            fut.cancel()
            return proto.error_reply(req.seq, Code.TIMEOUT, "the control loop did not answer")
        if outcome != "ok":
            return proto.error_reply(req.seq, outcome, value)
        result = {**value, "lifecycle": self.sup.state.value, "robot": self.sup.ctl.state.value}
        # Walk refreshes arrive at 10 Hz: not a log line each.
        (self.log.debug if req.cmd == "walk" else self.log.info)("command", cmd=req.cmd, client=req.client, seq=req.seq)
        return proto.ok_reply(req.seq, result)

    def _prepare_estimator(self, cmd: str, args: dict) -> dict:
        """Everything slow about an estimator command, off the control thread: read and validate
        the model, build the estimator and its guard policy, parse the legs."""
        out = {"leg_indices": parse_legs(args.get("legs", "all"))}
        if cmd in ("estimator", "estimator_load"):
            spec = args["name"] if cmd == "estimator" else file_spec(args["file"], args["kind"])
            policy = GuardPolicy.from_budget_us(args["budget_us"])
            out.update(name=spec, policy=policy,
                       estimator=GuardedEstimator(build_estimator(spec, self.robot), policy))
        return out

    def _reply(self, envelope, reply: dict) -> None:
        self.counters["errors"] += 1
        self._send(envelope, proto.encode(reply))

    def _send(self, envelope, data: bytes) -> None:
        try:  # ROUTER drops replies to vanished peers; NOBLOCK so it can never wait
            self.router.send_multipart([*envelope, data], flags=zmq.NOBLOCK)
        except zmq.ZMQError:
            pass

    # --- telemetry ------------------------------------------------------------------------------
    def _publish(self, topic: str, msg: dict) -> None:
        try:
            self.pub.send_multipart([topic.encode(), msgpack.packb(msg)], flags=zmq.NOBLOCK)
        except zmq.Again:
            self.counters["telemetry_dropped"] += 1

    async def _publish_ticks(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            self._publish_pending()

    def _publish_pending(self) -> None:
        """Every tick frame and event the loop produced since the last call, in order."""
        dec = self.cfg.telemetry_decimation
        # Every frame since the last wake-up, not just the latest: when this side falls a
        # few ticks behind (a loaded machine), subscribers and recordings still see each tick.
        for frame in self.loop.mailbox.drain():
            if self.latest is not None and frame.seq == self.latest.seq:
                continue
            self.latest = frame
            data = msgpack.packb(tel.tick_message(frame, self.t0_ns))
            self._send_raw(tel.TOPIC_TICK, data)
            if frame.tick % dec == 0:
                self._send_raw(tel.TOPIC_STATE, data)
            if frame.tick % STATUS_TICKS == 0:
                # Right after a tick, so the ~1 ms of statistics never overlaps a deadline
                # (the control thread would wait for the GIL).
                self._publish(tel.TOPIC_STATUS, self.status())
        self._log_events()

    def _send_raw(self, topic: str, data: bytes) -> None:
        try:
            self.pub.send_multipart([topic.encode(), data], flags=zmq.NOBLOCK)
        except zmq.Again:
            self.counters["telemetry_dropped"] += 1

    async def _watch_loop(self) -> None:
        """The control thread must stay alive; without ticks, status still goes out at 1 Hz."""
        last = None
        while True:
            await asyncio.sleep(1.0)
            seq = self.latest.seq if self.latest is not None else None
            if seq == last:
                self._publish(tel.TOPIC_STATUS, self.status())
            last = seq
            if not self.loop.alive and not self._stop.is_set():
                self.log.critical("control_thread_died")
                self.exit_code = 1
                self._stop.set()

    async def _feed_watchdog(self, interval_s: float) -> None:
        """WATCHDOG=1 at half of WatchdogSec, and only while the control loop is healthy
        (scarabd.watchdog): a stalled loop stops the pings and systemd restarts the daemon."""
        cfg = self.cfg
        state = self.watchdog = wd.WatchdogState(wd.WatchdogPolicy(
            cfg.watchdog_heartbeat_timeout, cfg.watchdog_overrun_storm, cfg.watchdog_stale_bus))
        self.watchdog_interval_s = interval_s
        period = wd.ping_period_s(interval_s)
        self.log.info("watchdog", interval_s=interval_s, ping_every_s=period)
        while True:
            ping, changed = state.check(wd.loop_sample(self.loop, self.latest, time.monotonic_ns()))
            if ping:
                self.notifier.watchdog()
            if changed and state.reason is not None:
                self.log.error("watchdog_withheld", reason=state.reason, interval_s=interval_s)
                self.notifier.status(f"UNHEALTHY, watchdog withheld: {state.reason}")
            elif changed:
                self.log.info("watchdog_resumed", withheld=state.pings_withheld)
                self.notifier.status(self._status_line())
            await asyncio.sleep(period)

    def _status_line(self, lifecycle: str | None = None) -> str:
        """One line for `systemctl status` (STATUS=)."""
        rt = self.loop.rt
        fifo = "fifo" if rt is not None and rt.fifo else "no fifo"
        return f"{lifecycle or self.sup.state.value}; hal {self.hal.kind}; {fifo}; {self.cfg.command_endpoint}"

    def _curve_rejected(self, key: bytes) -> None:
        # From the ZAP thread; structlog/logging are thread-safe. A scanner could flood this:
        # one line per rejected key (at most 100 keys) per daemon run is enough.
        seen = self._rejected_keys
        if key not in seen and len(seen) < 100:
            seen.add(key)
            self.log.warning("curve_client_rejected", client_key=key.decode(errors="replace"))

    def _stop_authenticator(self) -> None:
        if self.authenticator is not None:
            self.authenticator.stop()
            self.authenticator = None

    def status(self) -> dict:
        f, loop, sup, st = self.latest, self.loop, self.sup, self.loop.stats
        now = time.monotonic_ns()
        robot = None
        if f is not None:
            s = f.snapshot
            robot = {k: s[k] for k in ("state", "gait", "mode", "swing", "phase", "estimator", "swings")}
            # The latest frame may predate a command just answered: the state itself is read live
            # (one attribute read, safe across threads), so a status after a reply never lags it.
            robot["state"] = sup.ctl.state.value
        return {
            "schema": tel.SCHEMA,
            "type": "status",
            "t": (now - self.t0_ns) / 1e9,
            "version": VERSION,
            "pid": os.getpid(),
            "hal": self.hal.kind,
            "lifecycle": sup.state.value,
            "torque": sup.torque_on,
            "error": sup.error,
            "shutting_down": self._stop.is_set(),
            "robot": robot,
            "estimator": tel.estimator_status(f.snapshot) if f is not None else None,
            # live, as the state above: a status just after `walk` shows the walk it answered
            "command": sup.command_state(now) if f is not None else None,
            "pose": tel.pose_dict(f.pose) if f is not None else None,
            "realtime": loop.rt.as_dict() if loop.rt else None,
            "loop": {
                "ticks": loop.tick,
                "overruns": st.overruns,
                "skipped": st.skipped,
                "max_consecutive_overruns": st.max_consecutive,
                "last_second": st.summary(st.count - 100),
            },
            "counters": {**self.counters, "deadman_stops": sup.deadman_stops,
                         "telemetry_overwritten": loop.mailbox.overwritten,
                         "events_dropped": self.events.dropped},
            "limits": self.rules.limits.as_dict(),
            "deadman_timeout_s": self.cfg.deadman_timeout,
            "gaits": list(GAIT_NAMES),
            "modes": list(self.rules.modes),
            "estimators": estimator_names(),
            "faults": list(self.rules.faults) if self.cfg.fault_injection else [],
            "endpoints": {"command": self.cfg.command_endpoint, "telemetry": self.cfg.telemetry_endpoint},
            "curve": self.curve is not None,
            "watchdog": None if self.watchdog is None else {
                "interval_s": self.watchdog_interval_s, "healthy": self.watchdog.reason is None,
                "reason": self.watchdog.reason, "pings_withheld": self.watchdog.pings_withheld},
        }

    # --- events from the control thread -> log lines and the event topic ----------------------------
    def _log_events(self) -> None:
        for t_ns, name, fields in self.events.drain():
            self._publish(tel.TOPIC_EVENT, tel.event_message(t_ns, self.t0_ns, name, fields))
            if name == "realtime":
                if fields["fifo"]:
                    self.log.info("realtime", **fields)
                elif self.cfg.fifo is False:
                    self.log.info("realtime_disabled", **fields)
                else:  # the one warning of a degraded run
                    self.log.warning("rt_unavailable", **fields)
            elif name == "overrun":
                if t_ns - self._overrun_log_ns > 1_000_000_000:  # at most one line a second
                    self._overrun_log_ns = t_ns
                    self.log.warning("overrun", total=self.loop.stats.overruns, **fields)
            elif name in ("deadman_stop", "overrun_stop", "safety", "estimator_fallback", "estimator_shadow_dropped",
                          "adopted"):
                self.log.warning(name, **fields)
            elif name == "lifecycle" and fields["new"] == Lifecycle.ERROR.value:
                self.log.error("lifecycle", **fields)
            else:
                self.log.info(name, **fields)
            if name == "lifecycle" and not self._stop.is_set():
                self.notifier.status(self._status_line(fields["new"]))


# --- command line -------------------------------------------------------------------------------------


def parse_args(argv):
    p = argparse.ArgumentParser(prog="scarabd", description="SCARAB controller daemon")
    p.add_argument("--config", metavar="FILE", help="TOML configuration (default: built-in defaults)")
    p.add_argument("--hal", choices=("mock", "emulator", "dynamixel"), help="servo backend (default: emulator)")
    p.add_argument("--port", action="append", default=[], metavar="BUS=PATH",
                   help="serial device of a bus for --hal dynamixel (default: the robot description's)")
    p.add_argument("--terrain", help="emulator world terrain: flat, steps, rough")
    p.add_argument("--command-endpoint", metavar="ADDR", help="ROUTER address (ipc:// or loopback tcp://)")
    p.add_argument("--telemetry-endpoint", metavar="ADDR", help="PUB address (ipc:// or loopback tcp://)")
    p.add_argument("--allow-remote", action="store_true", help="allow binding non-loopback addresses")
    p.add_argument("--deadman", type=float, metavar="S", help="walk command timeout, s (default 0.5)")
    p.add_argument("--fifo", choices=("auto", "on", "off"),
                   help="SCHED_FIFO for the control thread: auto = try and degrade, on = required")
    p.add_argument("--fault-injection", action="store_true",
                   help="accept `inject` commands (tests, soak runs, drills; never on by default)")
    p.add_argument("--log-format", choices=("auto", "json", "console"))
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    p.add_argument("--check-config", action="store_true",
                   help="validate the configuration, robot, estimator, keys and serial ports, then exit "
                        "0 (usable) or 2 (not), opening nothing")
    return p.parse_args(argv)


def config_from_args(args) -> DaemonConfig:
    cfg = load_config(args.config)
    overrides = {
        "hal": args.hal, "terrain": args.terrain, "command_endpoint": args.command_endpoint,
        "telemetry_endpoint": args.telemetry_endpoint, "log_format": args.log_format,
        "log_level": args.log_level,
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if args.allow_remote:
        overrides["allow_remote"] = True
    if args.fault_injection:
        overrides["fault_injection"] = True
    if args.port:
        overrides["ports"] = tuple(sorted(parse_port(p) for p in args.port))
    if args.deadman is not None:
        if not 0.05 <= args.deadman <= 10.0:
            raise ConfigError(f"--deadman: expected 0.05-10 s, got {args.deadman}")
        overrides["deadman_timeout"] = args.deadman
    if args.fifo is not None:
        overrides["fifo"] = {"auto": None, "on": True, "off": False}[args.fifo]
    return replace(cfg, **overrides).check()


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ConfigError as exc:
        print(f"scarabd: {exc}", file=sys.stderr)
        return 2
    if args.check_config:
        from scarabd.check_config import check_config

        return check_config(cfg)
    configure_logging(cfg.log_level, cfg.log_format)
    return asyncio.run(Daemon(cfg).run())


if __name__ == "__main__":
    sys.exit(main())
