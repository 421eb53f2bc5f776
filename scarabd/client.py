"""The request/reply client of scarabd (used by scarabctl, the tests and the soak bench).

Requests go over a DEALER socket with the lazy-pirate pattern: wait `timeout` for the reply,
resend the *same* (client, seq) up to `retries` times (the daemon answers a retry from its
cache, so nothing runs twice), then raise DaemonUnavailable. An error reply raises
CommandFailed with the daemon's code and message. What is known without waiting (no socket
file, nothing listening on it, no permission) is raised at once, before any request.
"""
from __future__ import annotations

import os
import time
import uuid

import msgpack
import zmq

from scarabd import commands as proto
from scarabd.endpoints import ipc_problem

WALK_RESEND_S = 0.1  # walk refreshes: 5 per default 0.5 s deadman
NO_REPLY_HINT = ("is it running? (a daemon with [security] keys answers only CURVE clients: "
                 "--server-key/--client-key or $SCARABD_SERVER_KEY/$SCARABD_CLIENT_KEY)")
CURVE_NO_REPLY_HINT = "is it running, and is this client's key authorized?"


class DaemonUnavailable(Exception):
    """No answer from the daemon: the message is the one line to print."""


class CommandFailed(Exception):
    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


class Client:
    def __init__(self, endpoint: str, timeout: float = 0.5, retries: int = 3, ctx=None, curve=None):
        self.endpoint = endpoint
        self.curve = curve  # None, or (client KeyPair, server public key): scarabd.security
        self.timeout_ms = max(1, int(timeout * 1000))
        self.retries = max(1, retries)
        self.client_id = f"scarabctl-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.seq = int(time.time() * 1000) % 1_000_000 * 1000  # fresh per run, readable in logs
        self.ctx = ctx or zmq.Context.instance()
        self.sock = None

    def _socket(self):
        if self.sock is None:
            problem = ipc_problem(self.endpoint)
            if problem is not None:
                raise DaemonUnavailable(problem)
            self.sock = self.ctx.socket(zmq.DEALER)
            self.sock.linger = 0
            # A DEALER with no live peer blocks in send (after a refused CURVE handshake it has
            # none): bound the wait like a missing reply.
            self.sock.sndtimeo = self.timeout_ms
            if self.curve is not None:
                from scarabd.security import make_curve_client

                make_curve_client(self.sock, *self.curve)
            self.sock.connect(self.endpoint)
        return self.sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def call(self, cmd: str, **args) -> dict:
        """Send one request and return its result; CommandFailed on an error reply."""
        self.seq += 1
        payload = proto.request(self.client_id, self.seq, cmd, **args)
        sock = self._socket()
        for _ in range(self.retries):
            try:
                sock.send_multipart([b"", payload])
            except zmq.Again:  # waited timeout_ms for a peer to take it: this try is lost
                continue
            deadline = time.monotonic() + self.timeout_ms / 1000
            while (left := deadline - time.monotonic()) > 0:
                if not sock.poll(int(left * 1000) + 1):
                    break
                reply = self._decode(sock.recv_multipart())
                if reply is None or reply.get("seq") != self.seq:
                    continue  # a late answer to an earlier request
                if reply.get("ok"):
                    return reply.get("result") or {}
                err = reply.get("error") or {}
                raise CommandFailed(str(err.get("code")), str(err.get("message")))
        hint = NO_REPLY_HINT if self.curve is None else CURVE_NO_REPLY_HINT
        raise DaemonUnavailable(
            f"no reply from scarabd at {self.endpoint} ({self.retries} tries, {self.timeout_ms} ms each); {hint}"
        )

    @staticmethod
    def _decode(frames):
        try:
            reply = msgpack.unpackb(frames[-1], raw=False)
        except Exception:
            return None
        return reply if isinstance(reply, dict) else None
