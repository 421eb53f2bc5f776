"""The daemon's ROUTER side: requests -> validated (scarabd.commands) -> the control loop's
inbox -> one reply each.

`status` and `shutdown` are answered here; every other command is applied by the loop at its
next tick and answered through a future. A retry (same client and seq) of an answered request
gets the cached reply, a retry of one still executing gets the same answer when it is done:
nothing runs twice. Replies are sent NOBLOCK: the ROUTER drops replies to vanished peers and
never waits.
"""
from __future__ import annotations

import asyncio
import time
from dataclasses import replace
from typing import Callable

import zmq
import zmq.asyncio

from estimator.guarded import GuardedEstimator, GuardPolicy
from scarabd import commands as proto
from scarabd.commands import Code, CommandError, ReplyCache, Rules
from scarabd.config import build_estimator
from scarabd.estimator_slots import file_spec, parse_legs

MAX_INFLIGHT = 64  # commands waiting for the control loop; more get "busy"
COMMAND_TIMEOUT_S = 1.0  # the loop answers within a tick; this only guards a stuck loop
MAX_FRAME_BYTES = 65536  # zmq drops the peer beyond this; up to it, oversized = error reply
ESTIMATOR_COMMANDS = ("estimator", "estimator_load", "estimator_rearm")  # prepared off the loop


def open_router(actx: zmq.asyncio.Context) -> zmq.asyncio.Socket:
    router = actx.socket(zmq.ROUTER)
    router.linger = 0
    router.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
    return router


class CommandServer:
    def __init__(self, router: zmq.asyncio.Socket, rules: Rules, loop, sup, robot, counters: dict,
                 status: Callable[[], dict], request_stop: Callable[[], None], log,
                 guard_policy: GuardPolicy = GuardPolicy()):
        self.router = router
        self.rules = rules
        self.loop = loop  # the control loop (scarabd.loop.ControlLoop): submit() is its inbox
        self.sup = sup  # read live for the lifecycle and robot state of a reply
        self.robot = robot  # estimators are built for it here, off the control thread
        self.counters = counters  # shared with the status: requests, errors, retries
        self.status = status
        self.request_stop = request_stop  # the `shutdown` command
        self.log = log
        self.guard_policy = guard_policy  # the config's budget: an `estimator load` without --budget-us gets it
        self.cache = ReplyCache()
        self.inflight: dict[tuple[str, int], asyncio.Task] = {}

    async def run(self) -> None:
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
            self.request_stop()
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
            policy = self.guard_policy if args.get("budget_us") is None else \
                replace(self.guard_policy, budget_ns=int(args["budget_us"] * 1000))
            out.update(name=spec, policy=policy,
                       estimator=GuardedEstimator(build_estimator(spec, self.robot), policy))
        return out

    def _reply(self, envelope, reply: dict) -> None:
        """An error reply to a request that never reached `_execute` (malformed, busy)."""
        self.counters["errors"] += 1
        self._send(envelope, proto.encode(reply))

    def _send(self, envelope, data: bytes) -> None:
        try:  # ROUTER drops replies to vanished peers; NOBLOCK so it can never wait
            self.router.send_multipart([*envelope, data], flags=zmq.NOBLOCK)
        except zmq.ZMQError:
            pass
