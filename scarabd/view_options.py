"""The options of the Foxglove view, one definition for `scarabctl view` and `python -m scarabd.view`.

Its own module so that scarabctl gets them without importing the view (and with it the
kinematics and the converter) at start-up.
"""
from __future__ import annotations

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765


def add_options(p) -> None:
    """--host, --port, --robot and --wait on the argparse parser `p`."""
    p.add_argument("--host", default=DEFAULT_HOST, help="address to serve on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="WebSocket port (0: any free one)")
    p.add_argument("--robot", metavar="FILE", default=None,
                   help="robot description TOML (default: the packaged SCARAB's; "
                        "give the daemon's if it runs another)")
    p.add_argument("--wait", type=float, default=5.0, metavar="S", help="give up after S s without telemetry")


def option_problem(args) -> str | None:
    """What is wrong with the parsed --port and --wait, in one line; None when nothing is."""
    if not 0 <= args.port <= 65535:
        return f"--port {args.port}: must be in [0, 65535]"
    if not 0 < args.wait <= 3600:
        return "--wait must be in (0, 3600] s"
    return None
