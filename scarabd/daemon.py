"""The controller daemon: build the robot side, bind the endpoints, run, shut down.

Threads:
    control  (scarabd.loop.ControlLoop) the 10 ms loop, SCHED_FIFO when allowed; the only
             code touching the HAL and the controller.
    main     asyncio: the ZeroMQ ROUTER (scarabd.command_server) and PUB
             (scarabd.telemetry_publisher), logging, signals, the systemd watchdog.
    adapt    a child process (estimator.adaptation_worker): the oe legs' online adaptation.
Hand-offs: commands -> SimpleQueue inbox (applied at the next tick, answered through a
future); ticks -> Mailbox (latest + a bounded backlog, so each tick is published); events ->
bounded EventQueue.

SIGTERM / SIGINT / the `shutdown` command: stop walking, sit down, torque off, exit 0.
"""
from __future__ import annotations

import asyncio
import gc
import os
import signal
import sys
import time

import zmq
import zmq.asyncio

from estimator.adaptation_worker import start_shared_worker
from gait.controller import Controller, GaitMode, Velocity
from gait.patterns import GAIT_NAMES
from gait.robot import load_robot
from gait.trajectory import SwingShape
from scarabd import commands as proto
from scarabd import security
from scarabd import telemetry as tel
from scarabd import watchdog as wd
from scarabd.command_server import CommandServer, open_router
from scarabd.commands import Limits, Rules
from scarabd.config import DaemonConfig, build_estimator, estimator_kind
from scarabd.endpoints import SocketFile, ipc_path, prepare_ipc
from scarabd.estimator_slots import EstimatorSlots
from scarabd.event_log import EventLog
from scarabd.fault_injection import FaultContext, apply_fault, fault_names
from scarabd.hal_backends import HalError, open_hal
from scarabd.lifecycle import Supervisor
from scarabd.logging_setup import get_logger
from scarabd.loop import ControlLoop
from scarabd.sdnotify import Notifier, watchdog_interval_s
from scarabd.status_report import status_line, status_report
from scarabd.telemetry_publisher import TelemetryPublisher, open_pub

EXIT_LINGER_MS = 1000  # sockets at exit: the last replies and the exit event (docs/design/daemon.md)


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
        self.exit_code = 0
        self._stop = asyncio.Event()
        self.notifier = Notifier()  # systemd notify (a no-op outside systemd)
        self.curve: security.CurveServer | None = None
        self.authenticator = None
        self._rejected_keys: set[bytes] = set()
        self.watchdog: wd.WatchdogState | None = None  # set when systemd asked for pings
        self.watchdog_interval_s: float | None = None
        self.telemetry: TelemetryPublisher | None = None
        self.commands: CommandServer | None = None
        self.socket_files: list[SocketFile] = []  # ipc files bound here, removed at exit

    @property
    def latest(self) -> tel.TickFrame | None:
        """The last tick frame published."""
        return self.telemetry.latest if self.telemetry is not None else None

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def status(self) -> dict:
        return status_report(self)

    def _status_line(self, lifecycle: str | None = None) -> str:
        return status_line(self, lifecycle)

    # --- start-up ---------------------------------------------------------------------------
    def _build(self) -> None:
        cfg = self.cfg
        robot = self.robot = load_robot(cfg.robot_description)

        def make_controller() -> Controller:
            # Hot swap and the guarded fallback (scarabd.estimator_slots); events resolved late,
            # as self.events is made after the probe controller.
            slots = EstimatorSlots(build_estimator(cfg.estimator, robot), cfg.guard_policy(),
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
                            ports=dict(cfg.ports), packet_timeout_ms=cfg.packet_timeout_ms,
                            emulator_process=cfg.emulator_process)
        self.events = tel.EventQueue()
        self.sup = Supervisor(make_controller, self.hal.torque, self.events.post,
                              int(cfg.deadman_timeout * 1e9))
        self.sup.configure_safety(cfg.safety_config())  # scarabd.safety: the [safety] watches
        self.sup.guard_policy, self.sup.hal_kind = cfg.guard_policy(), self.hal.kind  # what `calibrate` loads under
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
        self.router = open_router(zmq.asyncio.Context.shadow(self.zctx))
        self.pub = open_pub(self.zctx, cfg.telemetry_hwm)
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
            if (bound := SocketFile.bound(address)) is not None:
                self.socket_files.append(bound)

    def _start(self) -> int | None:
        """Keys, the probe for another daemon, the world, the endpoints; an exit code on failure."""
        cfg = self.cfg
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
            self._remove_socket_files()
            return 1
        except ValueError as exc:  # the robot description or estimator named by the config
            print(f"scarabd: {exc}", file=sys.stderr)
            return 2
        events = EventLog(self.log, cfg.fifo, lambda: self.loop.stats.overruns, self._lifecycle_changed)
        self.telemetry = TelemetryPublisher(self.pub, self.loop.mailbox, self.events, self.counters, self.t0_ns,
                                            cfg.telemetry_decimation, self.status, events)
        self.commands = CommandServer(self.router, self.rules, self.loop, self.sup, self.robot, self.counters,
                                      self.status, self._stop.set, self.log, guard_policy=cfg.guard_policy())
        return None

    # --- run ----------------------------------------------------------------------------------
    async def run(self) -> int:
        cfg = self.cfg
        aloop = asyncio.get_running_loop()
        code = self._start()
        if code is not None:
            return code
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                aloop.add_signal_handler(sig, self._on_signal, sig)
            except (ValueError, RuntimeError):  # not the main thread (in-process benches)
                pass
        sys.setswitchinterval(cfg.switch_interval)
        start_shared_worker()  # the adaptation child's spawn and imports now, not in the first walk
        # Everything allocated so far is permanent: keep it out of every later collection. Done
        # before the control thread starts, as a full pass holds the GIL (docs/design/daemon.md).
        gc.collect()
        gc.freeze()
        wake = self.telemetry.wake
        self.loop.mailbox.set_waker(lambda: aloop.call_soon_threadsafe(wake.set))
        self.loop.start()
        while not self.loop.started.is_set():
            await asyncio.sleep(0.005)
        tasks = [aloop.create_task(c) for c in (self.commands.run(), self.telemetry.run(), self._watch_loop())]
        watchdog_s = watchdog_interval_s()
        if watchdog_s is not None:
            tasks.append(aloop.create_task(self._feed_watchdog(watchdog_s)))
        self.telemetry.publish_events()
        self._announce_ready()
        await self._stop.wait()
        await self._shutdown()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        self.telemetry.publish_events()
        self._close()
        self.log.info("exit", code=self.exit_code)
        return self.exit_code

    def _announce_ready(self) -> None:
        cfg, rt = self.cfg, self.loop.rt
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

    def _on_signal(self, sig) -> None:
        if self._stop.is_set():
            self.log.warning("already_stopping", signal=signal.Signals(sig).name)
            return
        self.log.info("signal", signal=signal.Signals(sig).name)
        self._stop.set()

    # --- shutdown -----------------------------------------------------------------------------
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
        self.telemetry.publish_pending()
        self.telemetry.publish_exit(time.monotonic_ns(), self.exit_code)

    def _close(self) -> None:
        # A linger lets the last replies and the exit event reach local peers; the loop is over.
        self.router.close(linger=EXIT_LINGER_MS)
        self.pub.close(linger=EXIT_LINGER_MS)
        self._stop_authenticator()
        self.zctx.term()
        self._remove_socket_files()

    def _remove_socket_files(self) -> None:
        """libzmq leaves ipc files behind; a file left would make the next client wait for a
        reply instead of hearing "not running" at once. Only the files this run bound go."""
        for f in self.socket_files:
            f.remove()
        self.socket_files = []

    # --- health -------------------------------------------------------------------------------
    async def _watch_loop(self) -> None:
        """The control thread must stay alive; without ticks, status still goes out at 1 Hz."""
        last = None
        while True:
            await asyncio.sleep(1.0)
            seq = self.latest.seq if self.latest is not None else None
            if seq == last:
                self.telemetry.publish(tel.TOPIC_STATUS, self.status())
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

    def _lifecycle_changed(self, new: str) -> None:
        if not self._stop.is_set():
            self.notifier.status(self._status_line(new))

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
