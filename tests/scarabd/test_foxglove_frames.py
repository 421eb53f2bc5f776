"""Telemetry ticks -> Foxglove's well-known messages (scarabd.foxglove_frames), pure.

The ticks are the daemon's own: a stood-up controller's snapshot through tick_message and a
msgpack round trip, as a subscriber receives them. The messages must name every link as
gait.link_frames does, carry its transforms at the measured joint positions, validate against
the JSON Schemas, and build the Foxglove SDK's protobuf messages (field names the SDK's)."""
from __future__ import annotations

import base64
import json
import math

import msgpack
import pytest

from gait.link_frames import LINK_BASE, base_poses, link_names, link_transforms, quat_rotate
from gait.robot import JOINT_NAMES, LEG_NAMES, load_robot
from scarabd import foxglove_frames as fx
from scarabd.foxglove_frames import CHANNELS, JSON_SCHEMAS, BadTick, FoxgloveFrames, encode
from scarabd.telemetry import LoopTiming, TickFrame, tick_message

ROBOT = load_robot()
POSE = ("simulator_ground_truth", 0.25, -0.125, 0.0875, 0.5, 0.01)


@pytest.fixture(scope="module")
def standing(standing_controller):
    return standing_controller()


def make_tick(standing, k: int = 100, pose=POSE, t0_ns: int = 0) -> dict:
    """The tick message of a standing controller at tick k, as a subscriber decodes it."""
    ctl, q = standing
    timing = LoopTiming(period=10_000_000, late=1000, overruns=0, skipped=0, read=1, control=1, write=1, world=1,
                        cpu=1, fifo=False)
    frame = TickFrame(seq=k, t_ns=t0_ns + 10_000_000 * k, tick=k, lifecycle="active", torque=True,
                      snapshot=ctl.snapshot(), measured=[float(v) + 0.01 for v in q], hal_time=0.01 * k, pose=pose,
                      command={"velocity": [0.0, 0.0, 0.0]}, loop=timing, age=[0] * 18, ok=[True] * 18)
    msg = msgpack.unpackb(msgpack.packb(tick_message(frame, 0)), raw=False)
    msg["estimator"] = {"name": "oe", "active": {leg: "oe" for leg in LEG_NAMES},
                        "fallback": {leg: None for leg in LEG_NAMES}, "shadow": None}
    for name in LEG_NAMES:  # a walking tick's estimates (a standing controller has none)
        msg["legs"][name]["expected"] = [v - 0.002 for v in msg["legs"][name]["measured"]]
        msg["legs"][name]["error"] = [0.002, 0.002, 0.002]
    return msg


def measured_q(tick: dict) -> list[float]:
    return [v for name in LEG_NAMES for v in tick["legs"][name]["measured"]]


# --- transforms and pose ------------------------------------------------------------------------


def test_every_link_has_its_transform_named_as_gait_names_it_at_the_measured_joints(standing):
    tick = make_tick(standing)
    out = FoxgloveFrames(ROBOT).messages(tick)
    assert set(out) == {"/tf", "/scene", "/pose", "/joints"}
    tf = out["/tf"]["transforms"]
    assert [t["child_frame_id"] for t in tf] == list(link_names(ROBOT))  # base_link (from world), then the legs
    assert tf[0]["parent_frame_id"] == fx.WORLD_FRAME and tf[0]["child_frame_id"] == LINK_BASE
    want = link_transforms(ROBOT, measured_q(tick))
    for got, lt in zip(tf[1:], want):
        assert (got["parent_frame_id"], got["child_frame_id"]) == (lt.parent, lt.child)
        assert [got["translation"][a] for a in "xyz"] == list(lt.translation)
        assert [got["rotation"][a] for a in "xyzw"] == list(lt.rotation)
    stamps = {(t["timestamp"]["sec"], t["timestamp"]["nsec"]) for t in tf}
    assert stamps == {(1, 0)}  # t = 1.00 s: the tick's own time


def test_world_to_base_link_is_the_pose_and_the_pose_message_says_the_same(standing):
    out = FoxgloveFrames(ROBOT).messages(make_tick(standing), stamp_ns=5_250_000_000)
    world = out["/tf"]["transforms"][0]
    assert world["translation"] == {"x": 0.25, "y": -0.125, "z": 0.0875}
    assert world["rotation"] == pytest.approx({"x": 0.0, "y": 0.0, "z": math.sin(0.25), "w": math.cos(0.25)})
    pose = out["/pose"]
    assert pose["frame_id"] == fx.WORLD_FRAME and pose["timestamp"] == {"sec": 5, "nsec": 250_000_000}
    assert pose["pose"] == {"position": world["translation"], "orientation": world["rotation"]}


def test_a_pose_without_height_stands_the_lowest_foot_on_the_ground(standing):
    tick = make_tick(standing, pose=("commanded_odometry", 0.5, 0.0, None, 0.0, None))
    world = FoxgloveFrames(ROBOT).messages(tick)["/tf"]["transforms"][0]
    poses = base_poses(ROBOT, measured_q(tick))
    lowest = min(poses[f"{leg}_foot"][0][2] for leg in LEG_NAMES)
    assert world["translation"]["z"] + lowest == pytest.approx(ROBOT.foot_radius)
    assert world["translation"]["z"] > 0.05


def test_without_a_pose_there_is_no_world_frame_and_no_pose_message(standing):
    tick = make_tick(standing, pose=None)
    out = FoxgloveFrames(ROBOT).messages(tick)
    assert "/pose" not in out and out["/tf"]["transforms"][0]["parent_frame_id"] == LINK_BASE
    assert len(out["/tf"]["transforms"]) == len(link_names(ROBOT)) - 1


def test_the_foot_frames_are_where_the_kinematics_puts_the_feet(standing):
    tick = make_tick(standing)
    poses = {}  # compose the message's own transforms, as Foxglove does
    for t in FoxgloveFrames(ROBOT).messages(tick)["/tf"]["transforms"]:
        tr, r = t["translation"], t["rotation"]
        p, q = poses.get(t["parent_frame_id"], ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
        d = quat_rotate(q, (tr["x"], tr["y"], tr["z"]))
        from gait.link_frames import quat_multiply

        poses[t["child_frame_id"]] = ((p[0] + d[0], p[1] + d[1], p[2] + d[2]),
                                      quat_multiply(q, (r["x"], r["y"], r["z"], r["w"])))
    from gait.kinematics import robot_kinematics

    q = measured_q(tick)
    for k, kin in enumerate(robot_kinematics(ROBOT)):
        foot_body = kin.foot_body(*q[3 * k:3 * k + 3])
        world_foot = poses[f"{LEG_NAMES[k]}_foot"][0]
        base = poses[LINK_BASE]
        expect = quat_rotate(base[1], foot_body)
        assert world_foot == pytest.approx(tuple(b + e for b, e in zip(base[0], expect)), abs=1e-12)


# --- contacts and the estimator's decisions ----------------------------------------------------------


def _scene_ids(scene: dict) -> tuple[set, set]:
    return ({e["id"] for e in scene["entities"]}, {d["id"] for d in scene["deletions"]})


def test_contact_spheres_only_for_legs_on_the_ground_and_a_text_per_leg(standing):
    tick = make_tick(standing)
    legs = tick["legs"]
    legs["LF"]["state"], legs["LF"]["contact"] = "swing_down", True  # the estimator decided: touched
    legs["LM"]["state"], legs["LM"]["contact"] = "swing_up", False  # in the air
    legs["LR"]["state"], legs["LR"]["contact"] = "swing_down", False  # still searching
    legs["RF"]["state"] = "hold"
    tick["estimator"]["active"]["RM"] = "threshold"
    tick["estimator"]["fallback"]["RM"] = "budget"
    scene = FoxgloveFrames(ROBOT).messages(tick)["/scene"]
    entities = {e["id"]: e for e in scene["entities"]}
    assert {i for i in entities if i.startswith("contact/")} == {f"contact/{leg}" for leg in ("LF", "RF", "RM", "RR")}
    assert {d["id"] for d in scene["deletions"]} == {"contact/LM", "contact/LR"}
    assert all(d["type"] == fx.DELETE_MATCHING_ID for d in scene["deletions"])
    assert entities["contact/LF"]["spheres"][0]["color"] == fx.CONTACT_COLOUR  # the estimator's decision
    assert entities["contact/RF"]["spheres"][0]["color"] == fx.SUPPORT_COLOUR  # down, no swing decision
    assert entities["contact/LF"]["metadata"] == [{"key": "what", "value": "estimator"}]
    for leg in LEG_NAMES:
        e = entities[f"estimator/{leg}"]
        assert e["frame_id"] == f"{leg}_foot" and e["frame_locked"] and len(e["texts"]) == 1
        if f"contact/{leg}" in entities:
            assert entities[f"contact/{leg}"]["frame_id"] == f"{leg}_foot"
    assert entities["estimator/LF"]["texts"][0]["text"] == "LF oe swing_down contact"
    assert entities["estimator/RM"]["texts"][0]["text"] == "RM threshold (fallback: budget) stance"
    assert entities["estimator/RM"]["texts"][0]["color"] == fx.FALLBACK_COLOUR


def test_the_scene_is_sent_when_it_changes_every_second_and_when_asked(standing):
    frames = FoxgloveFrames(ROBOT)
    tick = make_tick(standing)
    first = frames.messages(tick, stamp_ns=0)["/scene"]
    assert len(first["entities"]) == 12  # six spheres (all stand), six texts
    assert "/scene" not in frames.messages(tick, stamp_ns=10_000_000)  # nothing changed
    tick["legs"]["RR"]["state"] = "swing_up"
    change = frames.messages(tick, stamp_ns=20_000_000)["/scene"]
    assert _scene_ids(change) == ({"estimator/RR"}, {"contact/RR"})  # only the leg that changed
    assert "/scene" not in frames.messages(tick, stamp_ns=990_000_000)
    keyframe = frames.messages(tick, stamp_ns=1_000_000_000)["/scene"]
    assert len(keyframe["entities"]) == 11 and _scene_ids(keyframe)[1] == {"contact/RR"}
    asked = frames.messages(tick, stamp_ns=1_010_000_000, full_scene=True)["/scene"]
    assert len(asked["entities"]) == 11
    assert "/scene" in frames.messages(tick, stamp_ns=0)  # time went back (a daemon restart): all again


# --- plots -------------------------------------------------------------------------------------------


def test_joints_carry_set_measured_expected_and_residual_per_leg_and_joint(standing):
    tick = make_tick(standing, k=7)
    tick["legs"]["LM"]["expected"] = tick["legs"]["LM"]["error"] = None  # no estimate (not swinging)
    joints = FoxgloveFrames(ROBOT).messages(tick)["/joints"]
    assert joints["tick"] == 7 and joints["timestamp"] == {"sec": 0, "nsec": 70_000_000}
    for name in LEG_NAMES:
        leg = tick["legs"][name]
        row = joints[name]
        assert (row["state"], row["contact"], row["estimator"], row["fallback"]) == ("stance", False, "oe", None)
        for j, joint in enumerate(JOINT_NAMES):
            want = {"set": leg["goal"][j], "measured": leg["measured"][j],
                    "expected": None if leg["expected"] is None else leg["expected"][j],
                    "residual": None if leg["error"] is None else leg["error"][j]}
            assert row[joint] == want


def test_a_lost_joint_reading_is_null_in_the_plots_and_its_goal_in_the_transforms(standing):
    tick = make_tick(standing)
    tick["legs"]["RF"]["measured"][1] = float("nan")
    out = FoxgloveFrames(ROBOT).messages(tick)
    assert out["/joints"]["RF"]["femur"]["measured"] is None
    q = measured_q(tick)
    q[3 * LEG_NAMES.index("RF") + 1] = tick["legs"]["RF"]["goal"][1]
    femur = next(t for t in out["/tf"]["transforms"] if t["child_frame_id"] == "RF_femur")
    want = next(lt for lt in link_transforms(ROBOT, q) if lt.child == "RF_femur")
    assert [femur["rotation"][a] for a in "xyzw"] == list(want.rotation)
    json.loads(encode("/joints", out["/joints"]))  # valid JSON: no NaN left


# --- what is not a tick --------------------------------------------------------------------------------


@pytest.mark.parametrize("damage, words", [
    (lambda m: "garbage", "not a map"),
    (lambda m: {**m, "legs": None}, "legs: expected a map"),
    (lambda m: {**m, "legs": {k: v for k, v in m["legs"].items() if k != "RM"}}, "legs.RM: missing"),
    (lambda m: {**m, "legs": {**m["legs"], "LF": {**m["legs"]["LF"], "measured": [0.1, 0.2]}}},
     "legs.LF.measured: expected 3"),
    (lambda m: {**m, "t": "soon"}, "t: expected seconds"),
    (lambda m: {**m, "pose": {"position": "here"}}, "pose.position"),
])
def test_a_message_that_is_not_a_tick_is_one_bad_tick_error_naming_what(standing, damage, words):
    with pytest.raises(BadTick, match=words.replace(".", r"\.")):
        FoxgloveFrames(ROBOT).messages(damage(make_tick(standing)))


def test_keys_it_does_not_know_and_odd_estimator_maps_are_ignored(standing):
    tick = make_tick(standing)
    tick["from_the_future"] = {"x": 1}
    tick["legs"]["LF"]["torque_nm"] = [0.1, 0.2, 0.3]
    tick["estimator"] = {"name": 3, "active": ["not", "a", "map"]}
    out = FoxgloveFrames(ROBOT).messages(tick)
    assert out["/joints"]["LF"]["estimator"] is None
    assert out["/scene"]["entities"][1]["texts"][0]["text"].startswith("LF ? ")


# --- the JSON: schemas, encoding, the SDK ---------------------------------------------------------------


_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def validate(value, schema: dict, where: str = "$") -> None:
    """The JSON Schema keywords JSON_SCHEMAS use; stricter than JSON Schema in one way: a key
    the schema does not list is an error (it would be a misspelt field)."""
    if "oneOf" in schema:
        assert any(value == option["const"] for option in schema["oneOf"]), f"{where}: {value!r} not an option"
        return
    types = schema.get("type")
    types = [types] if isinstance(types, str) else types or []
    ok = False
    for t in types:
        if t == "number":
            ok |= isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        elif t == "integer":
            ok |= isinstance(value, int) and not isinstance(value, bool)
        else:
            ok |= isinstance(value, _TYPES[t])
    assert ok, f"{where}: {value!r:.60} is not {types}"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        assert schema.get("minimum", -math.inf) <= value <= schema.get("maximum", math.inf), where
    if schema.get("contentEncoding") == "base64":
        base64.b64decode(value, validate=True)
    if isinstance(value, dict):
        props = schema.get("properties", {})
        missing = set(schema.get("required", ())) - set(value)
        assert not missing, f"{where}: missing {sorted(missing)}"
        for key, v in value.items():
            assert key in props, f"{where}: {key!r} is not a field of {schema.get('title')}"
            validate(v, props[key], f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, v in enumerate(value):
            validate(v, schema["items"], f"{where}[{i}]")


def _every_primitive() -> dict:
    """One entity with one of each primitive: the schema structure of those the view does not
    send yet, checked against the SDK too."""
    pose = {"position": {"x": 0.0, "y": 0.0, "z": 0.1}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    c = {"r": 1.0, "g": 0.5, "b": 0.0, "a": 1.0}
    v = {"x": 0.1, "y": 0.1, "z": 0.1}
    pts = [{"x": 0.0, "y": 0.0, "z": 0.0}, {"x": 0.1, "y": 0.0, "z": 0.0}, {"x": 0.0, "y": 0.1, "z": 0.0}]
    ts = {"sec": 1, "nsec": 2}
    return {"deletions": [{"timestamp": ts, "type": 1, "id": ""}], "entities": [{
        "timestamp": ts, "frame_id": "base_link", "id": "all", "lifetime": {"sec": 0, "nsec": 5}, "frame_locked": False,
        "metadata": [{"key": "k", "value": "v"}],
        "arrows": [{"pose": pose, "shaft_length": 0.1, "shaft_diameter": 0.01, "head_length": 0.02,
                    "head_diameter": 0.02, "color": c}],
        "cubes": [{"pose": pose, "size": v, "color": c}], "spheres": [{"pose": pose, "size": v, "color": c}],
        "cylinders": [{"pose": pose, "size": v, "bottom_scale": 1.0, "top_scale": 0.5, "color": c}],
        "lines": [{"type": 2, "pose": pose, "thickness": 2.0, "scale_invariant": True, "points": pts[:2],
                   "color": c, "colors": [c, c], "indices": [0, 1]}],
        "triangles": [{"pose": pose, "points": pts, "color": c, "colors": [], "indices": []}],
        "texts": [{"pose": pose, "billboard": True, "font_size": 12.0, "scale_invariant": True, "color": c,
                   "text": "hi"}],
        "models": [{"pose": pose, "scale": v, "color": c, "override_color": False, "url": "", "media_type": "model/stl",
                    "data": base64.b64encode(b"solid x").decode()}],
    }]}


def _all_messages(standing) -> list[tuple[str, dict]]:
    frames = FoxgloveFrames(ROBOT)
    out = []
    for pose in (POSE, ("commanded_odometry", 0.5, 0.0, None, 0.1, None)):
        tick = make_tick(standing, pose=pose)
        tick["legs"]["LM"]["state"], tick["legs"]["LR"]["contact"] = "swing_up", True
        tick["estimator"]["fallback"]["RR"] = "raised"
        out += list(frames.messages(tick, full_scene=True).items())
    out.append(("/scene", _every_primitive()))
    out.append(("/robot_description", fx.robot_description("<robot name='scarab'/>")))
    return out


def test_every_message_validates_against_its_json_schema(standing):
    schemas = {**CHANNELS, fx.TOPIC_ROBOT_DESCRIPTION: fx.SCHEMA_STRING}
    for topic, msg in _all_messages(standing):
        schema = JSON_SCHEMAS[schemas[topic]]
        validate(json.loads(encode(topic, msg)), schema, topic)
    assert JSON_SCHEMAS["foxglove.FrameTransforms"]["title"] == "foxglove.FrameTransforms"
    for name, schema in JSON_SCHEMAS.items():
        assert schema["title"] == name and schema["type"] == "object"


def test_the_tf_encoder_writes_the_same_json_value_as_json_does(standing):
    msg = FoxgloveFrames(ROBOT).messages(make_tick(standing))["/tf"]
    fast = encode("/tf", msg)
    assert json.loads(fast) == msg and fast != json.dumps(msg).encode()
    msg["transforms"][3]["rotation"]["x"] = float("inf")  # not what messages makes, but never invalid JSON
    assert json.loads(encode("/tf", msg))["transforms"][3]["rotation"]["x"] is None


class SdkMessages:
    """The JSON-form dicts -> foxglove.messages objects, every key passed as the class's keyword
    argument: a key the SDK does not know is a TypeError."""

    def __init__(self, fm):
        self.fm = fm
        self.lists = {"transforms": fm.FrameTransform, "entities": fm.SceneEntity, "deletions": fm.SceneEntityDeletion,
                      "metadata": fm.KeyValuePair, "arrows": fm.ArrowPrimitive, "cubes": fm.CubePrimitive,
                      "spheres": fm.SpherePrimitive, "cylinders": fm.CylinderPrimitive, "lines": fm.LinePrimitive,
                      "triangles": fm.TriangleListPrimitive, "texts": fm.TextPrimitive, "models": fm.ModelPrimitive,
                      "points": fm.Point3, "colors": fm.Color}
        self.objects = {"translation": fm.Vector3, "rotation": fm.Quaternion, "position": fm.Vector3,
                        "orientation": fm.Quaternion, "pose": fm.Pose, "size": fm.Vector3, "scale": fm.Vector3,
                        "color": fm.Color}
        deletion, line = fm.SceneEntityDeletionType, fm.LinePrimitiveLineType
        self.enums = {(fm.SceneEntityDeletion, "type"): (deletion.MatchingId, deletion.All),
                      (fm.LinePrimitive, "type"): (line.LineStrip, line.LineLoop, line.LineList)}

    def build(self, cls, d: dict):
        fm, kw = self.fm, {}
        for key, value in d.items():
            if key in ("timestamp", "lifetime"):
                value = (fm.Timestamp if key == "timestamp" else fm.Duration)(value["sec"], value["nsec"])
            elif key in self.lists:
                value = [self.build(self.lists[key], v) for v in value]
            elif key in self.objects:
                value = self.build(self.objects[key], value)
            elif (cls, key) in self.enums:
                value = self.enums[cls, key][value]
            elif key == "data" and cls is fm.ModelPrimitive:
                value = base64.b64decode(value)
            kw[key] = value
        return cls(**kw)


def test_the_messages_build_the_sdks_protobuf_messages_with_the_same_schema_names(standing):
    foxglove = pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    fm = foxglove.messages
    sdk = SdkMessages(fm)
    classes = {"foxglove.FrameTransforms": fm.FrameTransforms, "foxglove.SceneUpdate": fm.SceneUpdate,
               "foxglove.PoseInFrame": fm.PoseInFrame}
    built = set()
    for topic, msg in _all_messages(standing):
        name = CHANNELS.get(topic)
        if name not in classes:
            continue
        cls = classes[name]
        assert cls.get_schema().name == name  # the SDK's schema of that class has our name
        data = sdk.build(cls, json.loads(encode(topic, msg))).encode()
        assert isinstance(data, bytes) and len(data) > 10
        built.add(name)
    assert built == set(classes)
    with pytest.raises(TypeError):  # the proof works: a misspelt field is refused
        sdk.build(fm.FrameTransform, {"child_frame": "x"})


def test_the_shipped_layout_is_what_the_sdk_makes_and_plots_fields_the_joints_have(standing):
    from scarabd.layouts import LAYOUT_PATH, LEG

    text = LAYOUT_PATH.read_text()
    layout = json.loads(text)
    paths = []

    def walk(node):
        if isinstance(node, dict):
            if node.get("panelType") == "Plot":
                paths.extend(p["value"] for p in node["config"]["paths"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
    walk(layout)
    joints = FoxgloveFrames(ROBOT).messages(make_tick(standing))["/joints"]
    assert len(paths) == 12
    for path in paths:
        topic, *fields = path.split(".")
        assert topic == "/joints" and fields[0] == LEG
        value = joints
        for f in fields:
            value = value[f]
        assert isinstance(value, float), path
    three_d = layout["content"]["items"][0]["content"]
    assert three_d["panelType"] == "ThreeDee" and three_d["config"]["followTf"] == LINK_BASE
    assert three_d["config"]["layers"]["scarab-urdf"]["topic"] == fx.TOPIC_ROBOT_DESCRIPTION
    pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    from scarabd.layouts import layout_json

    assert text == layout_json(), "python -m scarabd.layouts.make writes it again"


def test_a_bad_tick_leaves_the_scene_as_it_was(standing):
    frames = FoxgloveFrames(ROBOT)
    tick = make_tick(standing)
    frames.messages(tick, stamp_ns=0)
    changed = make_tick(standing)
    changed["legs"]["LF"]["state"] = "swing_up"
    changed["pose"] = {"position": None}  # fails after the legs were read
    with pytest.raises(BadTick):
        frames.messages(changed, stamp_ns=10_000_000)
    changed["pose"] = tick["pose"]
    scene = frames.messages(changed, stamp_ns=20_000_000)["/scene"]  # LF's change is still sent
    assert _scene_ids(scene) == ({"estimator/LF"}, {"contact/LF"})
