"""`scarabctl view`: the telemetry served to Foxglove over WebSocket (scarabd.view).

A client in the test speaks Foxglove's WebSocket protocol (the SDK names it foxglove.sdk.v1,
formerly foxglove.websocket.v1: JSON ops, then binary message data, opcode 0x01 + u32
subscription id + u64 log time + payload). Against a fake publisher it proves that garbage
does not end the view; against the daemon walking on the emulator, that every link's
transform, the contacts and the plots arrive for >= 95 % of the ticks, in the right frames."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time

import msgpack
import pytest

from gait.link_frames import link_names
from gait.robot import LEG_NAMES, load_robot
from scarabd import foxglove_frames as fx

from conftest import VENV_BIN, interrupt_and_wait

pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
pytest.importorskip("websockets.sync.client")
from lab.bench.foxglove_client import FoxgloveClient, serving_port  # noqa: E402

ROBOT = load_robot()
TOPICS = {"/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate", "/pose": "foxglove.PoseInFrame",
          "/joints": "scarab.Joints", "/robot_description": "std_msgs/String"}


def _serving_port(proc) -> tuple[int, list[str]]:
    return serving_port(proc.stderr)


def _view(telemetry: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([str(VENV_BIN / "python"), "-m", "scarabd.view", "--telemetry", telemetry, "--port", "0",
                             *extra], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _stop(proc, timeout: float = 30) -> str:
    try:
        return interrupt_and_wait(proc, timeout)
    except AssertionError:
        proc.kill()
        raise


# --- without a daemon -----------------------------------------------------------------------------


def test_without_the_sdk_the_view_names_the_extra_in_one_line_and_exits_2(tmp_path):
    probe = ("import sys; sys.modules['foxglove'] = None\n"  # import foxglove -> ImportError
             "from scarabd.view import main\n"
             f"sys.exit(main(['--telemetry', 'ipc://{tmp_path}/none.ipc']))\n")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "view extra" in r.stderr and "[view]" in r.stderr and "foxglove-sdk" in r.stderr


def test_scarabctl_the_recorder_and_the_view_module_never_import_foxglove_by_themselves():
    probe = "import sys, scarabd.ctl, scarabd.recorder, scarabd.view, scarabd.layouts; print('foxglove' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr


def test_scarabctl_view_takes_the_views_own_defaults():
    from scarabd import view, view_options
    from scarabd.ctl import parse_args

    args = parse_args(["view"], {})
    assert (args.host, args.port, args.wait, args.robot) == (view_options.DEFAULT_HOST, view_options.DEFAULT_PORT,
                                                            5.0, None)
    defaults = view.build_parser().parse_args([])
    assert (defaults.host, defaults.port, defaults.wait) == (args.host, args.port, args.wait)


def _tick(k: int, **extra) -> dict:
    """A tick message with the fields the view reads (a walking robot's shape)."""
    legs = {name: {"state": "stance" if i % 2 else "swing_up", "contact": False, "measured": [0.0, 0.6, -0.3],
                   "goal": [0.0, 0.6, -0.3], "expected": [0.0, 0.59, -0.3], "error": [0.0, 0.01, 0.0], "age": [0, 0, 0],
                   "ok": [True] * 3} for i, name in enumerate(LEG_NAMES)}
    return {"schema": "scarab-telemetry/1", "type": "tick", "t": 0.01 * k, "tick": k, "legs": legs,
            "pose": {"source": "commanded_odometry", "position": [0.001 * k, 0.0, None], "yaw": 0.0, "tilt": None},
            "estimator": {"name": "threshold", "active": {n: "threshold" for n in LEG_NAMES},
                          "fallback": {n: None for n in LEG_NAMES}, "shadow": None}, **extra}


def test_garbage_on_the_telemetry_is_skipped_warned_and_counted_and_the_view_serves_on(tmp_path):
    import zmq

    endpoint = f"ipc://{tmp_path}/t.ipc"
    pub = zmq.Context.instance().socket(zmq.PUB)
    pub.linger = 0
    pub.bind(endpoint)
    proc = _view(endpoint, "--wait", "30")
    client = None
    try:
        port_box: list = []
        reader = threading.Thread(target=lambda: port_box.append(_serving_port(proc)), daemon=True)
        reader.start()
        k = 0
        while reader.is_alive():  # a SUB joins late: publish until the view says it serves
            k += 1
            pub.send_multipart([b"tick", msgpack.packb(_tick(k))])
            time.sleep(0.02)
        port, _ = port_box[0]
        client = FoxgloveClient(f"ws://127.0.0.1:{port}")
        client.wait_advertised(TOPICS)
        client.subscribe(["/tf", "/joints"])
        time.sleep(0.5)  # the subscription reaches the server
        first = k + 100
        good = []
        for i in range(20):
            n = first + 2 * i
            pub.send_multipart([b"tick", msgpack.packb(_tick(n, from_a_newer_daemon={"x": [1, 2]}))])  # served
            good.append(n)
            bad = [[b"tick", b"\xc1 not msgpack"], [b"tick", msgpack.packb([1, 2, 3])], [b"tick"],
                   [b"tick", msgpack.packb({"type": "tick", "tick": n + 1, "t": 0.01 * (n + 1)})],  # no legs
                   [b"tick", msgpack.packb(_tick(n + 1, t="later"))]]
            pub.send_multipart(bad[i % len(bad)])
            time.sleep(0.01)
        last = good[-1]
        got = client.receive(until=lambda ms: any(t == "/joints" and json.loads(p)["tick"] == last for t, _, p in ms))
        ticks = {json.loads(p)["tick"] for t, _, p in got if t == "/joints"}
        assert set(good) <= ticks and not ticks & {n + 1 for n in good}
        tf = [json.loads(p) for t, _, p in got if t == "/tf"]
        assert tf and all(len(m["transforms"]) == len(link_names(ROBOT)) for m in tf)
        assert proc.poll() is None  # still serving
    finally:
        if client is not None:
            client.close()
        err = _stop(proc)
        pub.close()
    assert proc.returncode == 0, err
    assert "warning: skipped" in err and err.count("warning") == 1  # one line, not one per bad tick
    summary = err.strip().splitlines()[-1]
    unusable, undecodable = map(int, re.search(r"(\d+) unusable, (\d+) undecodable", summary).groups())
    assert unusable == 8 and undecodable == 12, summary  # 4 + 4 bad ticks, 4 + 4 + 4 undecodable
    assert "stopped by SIGINT" in summary


# --- against the daemon -----------------------------------------------------------------------------


@pytest.mark.slow
def test_a_walk_reaches_a_foxglove_client_with_every_link_contacts_and_plots(daemon, walk_refresher):
    lim = daemon.stand()["limits"]
    # Through scarabctl, as a user starts it: it spawns the view process and passes SIGINT on.
    ctl = subprocess.Popen([str(VENV_BIN / "scarabctl"), "--telemetry-endpoint", daemon.telemetry, "view",
                            "--port", "0"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    client = None
    try:
        port, lines = _serving_port(ctl)
        assert "scarab-foxglove.json" in lines[-1]  # where the layout is
        client = FoxgloveClient(f"ws://127.0.0.1:{port}")
        channels = client.wait_advertised(TOPICS)
        for topic, schema in TOPICS.items():
            c = channels[topic]
            assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("json", schema, "jsonschema"), c
            assert json.loads(c["schema"]) == fx.JSON_SCHEMAS[schema]
        assert "assets" in client.server_info["capabilities"]
        client.subscribe(list(TOPICS))
        client.fetch_asset(fx.ROBOT_DESCRIPTION_URI)
        seen: list[int] = []  # the ticks of /joints so far

        def five_seconds_of_ticks(messages) -> bool:  # 500 ticks, however long a loaded host takes
            topic, _, payload = messages[-1]
            if topic == "/joints":
                seen.append(json.loads(payload)["tick"])
            return len(seen) > 1 and seen[-1] - seen[0] >= 500

        with walk_refresher(daemon.command, vx=lim["vx"]) as walker:
            got = client.receive(until=five_seconds_of_ticks, timeout=300)
            assert daemon.status()["robot"]["state"] == "walking"
        assert not walker.errors
    finally:
        if client is not None:
            client.close()
        err = _stop(ctl)
    assert ctl.returncode == 0 and " served, " in err and "stopped by SIGINT" in err, err

    by_topic: dict[str, list] = {t: [] for t in TOPICS}
    for topic, log_time, payload in got:
        by_topic[topic].append((log_time, json.loads(payload)))
    # the robot description: once on subscribing, and as the asset the URDF layer can fetch by URL
    (_, description), = by_topic["/robot_description"]
    status, urdf = client.assets[7]
    assert status == 0 and urdf.decode() == description["data"]
    assert all(f'<link name="{name}"' in description["data"] for name in link_names(ROBOT))

    # >= 95 % of the ticks, each with every link's transform, in the frames gait names
    joints = by_topic["/joints"]
    ticks = [m["tick"] for _, m in joints]
    span = ticks[-1] - ticks[0] + 1
    assert span > 500  # 5 s of ticks
    delivered = len(set(ticks)) / span
    tf_times = {t for t, _ in by_topic["/tf"]}
    assert delivered >= 0.95 and len(tf_times & {t for t, _ in joints}) >= 0.95 * span
    # (the rate /tf reaches a client at, in wall time, is `scarab bench view`'s to measure)
    rate = (len(tf_times) - 1) / ((max(tf_times) - min(tf_times)) / 1e9)
    names = list(link_names(ROBOT))
    for log_time, m in by_topic["/tf"]:
        assert [t["child_frame_id"] for t in m["transforms"]] == names
        assert m["transforms"][0]["parent_frame_id"] == fx.WORLD_FRAME
        stamp = m["transforms"][0]["timestamp"]
        assert stamp["sec"] * 10**9 + stamp["nsec"] == log_time  # message time = log time
    assert len(by_topic["/pose"]) >= 0.95 * span
    assert {m["frame_id"] for _, m in by_topic["/pose"]} == {fx.WORLD_FRAME}
    print(f"delivered {len(set(ticks))}/{span} ticks ({100 * delivered:.1f} %), /tf at {rate:.1f} Hz, "
          f"{len(by_topic['/scene'])} scene updates")

    # the scene, replayed as Foxglove keeps it: a sphere on each foot on the ground, nowhere else
    entities: dict[str, dict] = {}
    agree = checked = 0
    decided = set()
    stream = sorted([(t, 0, m) for t, m in by_topic["/scene"]] + [(t, 1, m) for t, m in joints], key=lambda x: x[:2])
    for _, kind, m in stream:
        if kind == 0:
            for d in m["deletions"]:
                entities.pop(d["id"], None)
            entities.update({e["id"]: e for e in m["entities"]})
            continue
        if not any(i.startswith("estimator/") for i in entities):
            continue  # before the first full scene
        on_ground = {leg for leg in LEG_NAMES if m[leg]["contact"] or m[leg]["state"] in fx.GROUND_STATES}
        shown = {i.split("/")[1] for i in entities if i.startswith("contact/")}
        checked += 1
        agree += on_ground == shown
        decided |= {leg for leg in LEG_NAMES if m[leg]["contact"]}
    assert checked > 300 and agree >= 0.95 * checked, (agree, checked)
    assert all(e["frame_id"] == f"{e['id'].split('/')[1]}_foot" for e in entities.values())
    assert decided, "no leg's contact was decided by the estimator in 5 s of walking"
    assert {leg for leg in LEG_NAMES if f"estimator/{leg}" in entities} == set(LEG_NAMES)
    # the plots: per leg and joint set, measured, expected, residual; the coxa swings
    coxa = [m["LF"]["coxa"]["set"] for _, m in joints]
    assert max(coxa) - min(coxa) > 0.02
    assert all(set(m["LF"]["femur"]) == {"set", "measured", "expected", "residual"} for _, m in joints)
    assert any(m["LF"]["femur"]["residual"] is not None for _, m in joints)
