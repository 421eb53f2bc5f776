"""scarabctl teleop: drive the robot from the keyboard.

The pure parts (key decoding, one key -> new velocity, the status line) are separate from the
terminal loop so they are tested without a terminal. The loop puts the terminal in cbreak mode
without ISIG (Ctrl-C arrives as a key, so it quits through the same path and the robot is
stopped), refreshes `walk` every WALK_RESEND_S while moving, and restores the terminal on exit.
"""
from __future__ import annotations

import os
import select
import sys
import time

from scarabd.client import WALK_RESEND_S, Client, CommandFailed, DaemonUnavailable

ARROWS = {b"A": "up", b"B": "down", b"C": "right", b"D": "left"}


def decode_keys(data: bytes) -> list[str]:
    """Raw terminal bytes -> key names (arrow escape sequences become up/down/left/right)."""
    keys, i = [], 0
    while i < len(data):
        b = data[i : i + 1]
        if b == b"\x1b" and data[i + 1 : i + 2] in (b"[", b"O") and data[i + 2 : i + 3] in ARROWS:
            keys.append(ARROWS[data[i + 2 : i + 3]])
            i += 3
            continue
        keys.append({b"\x03": "ctrl-c", b"\x04": "ctrl-d", b" ": "space", b"\x1b": "esc"}.get(b, b.decode("latin-1").lower()))
        i += 1
    return keys


TELEOP_KEYS = {
    "w": ("vx", +1), "up": ("vx", +1), "s": ("vx", -1), "down": ("vx", -1),
    "a": ("vy", +1), "left": ("vy", +1), "d": ("vy", -1), "right": ("vy", -1),
    "q": ("yaw_rate", +1), "e": ("yaw_rate", -1),
}
TELEOP_ACTIONS = {"space": "stop", "r": "stand", "f": "sit", "x": "quit", "ctrl-c": "quit", "ctrl-d": "quit", "esc": "quit"}
TELEOP_HELP = "w/s or up/down: forward/back  a/d or left/right: sideways  q/e: turn  space: stop  r: stand  f: sit  x: quit"


def teleop_key(key: str, velocity: dict, limits: dict, steps: int = 5) -> tuple[dict, str | None]:
    """One key press -> (new velocity, action). Each press moves an axis by 1/steps of its limit."""
    if key in TELEOP_ACTIONS:
        action = TELEOP_ACTIONS[key]
        if action == "stop":
            return {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}, "stop"
        return velocity, action
    if key in TELEOP_KEYS:
        axis, sign = TELEOP_KEYS[key]
        lim = limits[axis]
        step = lim / steps
        v = dict(velocity)
        v[axis] = max(-lim, min(lim, round(v[axis] / step + sign) * step))  # on the grid: no drift
        return v, None
    return velocity, None


def teleop_line(velocity: dict, lifecycle: str, robot: str, note: str = "") -> str:
    v = velocity
    text = (f"vx {v['vx']:+.3f} m/s  vy {v['vy']:+.3f} m/s  yaw {v['yaw_rate']:+.3f} rad/s  "
            f"[{lifecycle}/{robot}]")
    return text + (f"  {note}" if note else "")


def cmd_teleop(client: Client, args) -> int:
    import termios
    import tty

    if not sys.stdin.isatty():
        print("scarabctl: teleop needs a terminal on stdin", file=sys.stderr)
        return 2
    status = client.call("status")
    limits = status["limits"]
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    out = sys.stdout
    velocity = {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}
    state = (status.get("lifecycle"), (status.get("robot") or {}).get("state"))
    walking = False
    note = ""
    try:
        tty.setcbreak(fd)  # keys arrive one by one, no echo; Ctrl-C arrives as a byte below
        attrs = termios.tcgetattr(fd)
        attrs[3] &= ~termios.ISIG
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        out.write(TELEOP_HELP + "\n")  # after the mode switch, which flushes pending input
        last_send = 0.0
        while True:
            ready, _, _ = select.select([fd], [], [], WALK_RESEND_S)
            action = None
            if ready:
                for key in decode_keys(os.read(fd, 64)):
                    velocity, act = teleop_key(key, velocity, limits)
                    action = act or action
            if action == "quit":
                break
            try:
                if action in ("stand", "sit"):
                    r = client.call(action)
                    state, note = (r.get("lifecycle"), r.get("robot")), ""
                moving = any(velocity.values())
                if action == "stop" or (walking and not moving):
                    r = client.call("stop")
                    state, walking = (r.get("lifecycle"), r.get("robot")), False
                elif moving and (ready or time.monotonic() - last_send >= WALK_RESEND_S):
                    r = client.call("walk", **velocity)
                    state, walking, note = (r.get("lifecycle"), r.get("robot")), True, ""
                    last_send = time.monotonic()
            except CommandFailed as exc:
                note = f"refused: {exc.message}"
                velocity, walking = {"vx": 0.0, "vy": 0.0, "yaw_rate": 0.0}, False
            out.write("\r\x1b[K" + teleop_line(velocity, *state, note))
            out.flush()
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        out.write("\n")
        try:
            if walking:
                client.call("stop")
        except (CommandFailed, DaemonUnavailable):
            pass
    return 0
