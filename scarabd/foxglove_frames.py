"""Telemetry ticks -> Foxglove's well-known messages, as plain dicts in their JSON form.

Pure: no foxglove import, no I/O, no clock. `FoxgloveFrames(robot).messages(tick)` turns one
`scarab-telemetry/1` tick message (scarabd.telemetry.tick_message, as a subscriber decodes it)
into the message of each channel in CHANNELS, field names exactly as Foxglove's schemas have
them; `JSON_SCHEMAS` are those schemas (the structure of foxglove/schemas' jsonschema, MIT).
The live view (scarabd.view) and the recorder (scarabd.recorder) both send what this returns,
so a recording and the live view hold the same messages, in the same frames.

* /tf: world -> base_link from the tick's pose (yaw only: the pose's tilt has no axis), then
  the 24 link transforms of gait.link_frames at the *measured* joint positions (a joint read
  as non-finite takes its goal). A pose without z (commanded odometry) puts the lowest foot
  on z = 0.
* /scene: a sphere on each foot on the ground (the estimator's contact decision, or a leg in
  stance/hold/move), deletions for the others, and a text per leg: the estimator deciding it,
  its fallback, its state. Entities are frame-locked to the feet, so only the legs whose
  markers change are sent, and every leg at least once every SCENE_KEYFRAME_S (and when the
  caller asks: a client that just subscribed). What was sent per leg is the one state kept
  between calls.
* /pose: the body pose in world. /joints: per leg and joint set, measured, expected, residual.

Frames, channels and costs: docs/design/foxglove-view.md.
"""
from __future__ import annotations

import json
import math

from gait.kinematics import robot_kinematics
from gait.link_frames import LINK_BASE, frames_of
from gait.robot import JOINT_NAMES, LEG_NAMES, Robot
from scarabd.telemetry import json_safe

WORLD_FRAME = "world"
TOPIC_TF, TOPIC_SCENE, TOPIC_POSE, TOPIC_JOINTS = "/tf", "/scene", "/pose", "/joints"
TOPIC_ROBOT_DESCRIPTION = "/robot_description"  # Foxglove's URDF layer looks for this name
SCHEMA_FRAME_TRANSFORMS = "foxglove.FrameTransforms"
SCHEMA_SCENE_UPDATE = "foxglove.SceneUpdate"
SCHEMA_POSE_IN_FRAME = "foxglove.PoseInFrame"
SCHEMA_JOINTS = "scarab.Joints"
SCHEMA_STRING = "std_msgs/String"  # what Foxglove reads a /robot_description URDF from
# The channels of every tick, topic -> schema name; /robot_description is sent once.
CHANNELS = {TOPIC_TF: SCHEMA_FRAME_TRANSFORMS, TOPIC_SCENE: SCHEMA_SCENE_UPDATE,
            TOPIC_POSE: SCHEMA_POSE_IN_FRAME, TOPIC_JOINTS: SCHEMA_JOINTS}
ROBOT_DESCRIPTION_URI = "package://scarab/scarab.urdf"  # what the live view's asset handler serves

GROUND_STATES = frozenset(("stance", "hold", "move"))  # a foot on the ground without a swing decision
DELETE_MATCHING_ID = 0  # foxglove.SceneEntityDeletionType.MATCHING_ID

# colours (r, g, b, a)
CONTACT_COLOUR = {"r": 0.1, "g": 0.85, "b": 0.2, "a": 0.9}  # the estimator decided: contact
SUPPORT_COLOUR = {"r": 0.25, "g": 0.45, "b": 0.95, "a": 0.6}  # on the ground: stance, hold, move
TEXT_COLOUR = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
FALLBACK_COLOUR = {"r": 1.0, "g": 0.55, "b": 0.0, "a": 1.0}
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_ORIGIN = {"x": 0.0, "y": 0.0, "z": 0.0}
_ZERO_DURATION = {"sec": 0, "nsec": 0}  # lifetime 0: until replaced or deleted
SCENE_KEYFRAME_S = 1.0  # every leg's markers at least this often (a seek, a late subscriber)


class BadTick(ValueError):
    """A message that is not a usable tick (missing or mistyped fields): the one line says what."""


def timestamp(ns: int) -> dict:
    """Nanoseconds -> Foxglove's {sec, nsec} (negative times clamp to 0: the schema's minimum)."""
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def robot_description(urdf: str) -> dict:
    """The /robot_description message (std_msgs/String: {data})."""
    return {"data": urdf}


def _finite(v) -> bool:
    """A finite int or float (not a bool): x - x is 0 only for those (inf - inf is NaN)."""
    t = type(v)
    return (t is float or t is int) and v - v == 0


def _num(v):
    """A JSON number, or null for what is not a finite one."""
    t = type(v)
    return v if t is float and v - v == 0.0 else float(v) if t is int else None


def _three(leg: str, d: dict, key: str, optional: bool = False) -> list | None:
    v = d.get(key)
    if v is None and optional:
        return None
    if type(v) not in (list, tuple) or len(v) != 3:
        raise BadTick(f"legs.{leg}.{key}: expected 3 joint values, got {v!r:.60}")
    return v


class FoxgloveFrames:
    """One robot's conversion of tick messages; `messages(tick)` is the per-tick call."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.link_frames = frames_of(robot)
        self.names = self.link_frames.names  # base_link, then per leg coxa, femur, tibia, foot
        self._kin = robot_kinematics(robot)
        d = 3.0 * robot.foot_radius  # a bit larger than the foot: visible around the URDF's sphere
        self._sphere_size = {"x": d, "y": d, "z": d}
        self._text_pose = {"position": {"x": 0.0, "y": 0.0, "z": 4.0 * robot.foot_radius}, "orientation": _IDENTITY}
        self._foot_frames = tuple(f"{leg}_foot" for leg in LEG_NAMES)
        self._scene_keys: list = [None] * len(LEG_NAMES)  # per leg what its markers show now
        self._keyframe_ns: int | None = None  # stamp of the last scene with every leg

    # --- the per-tick call ----------------------------------------------------------------------
    def messages(self, tick: dict, stamp_ns: int | None = None, full_scene: bool = False) -> dict[str, dict]:
        """topic -> message for CHANNELS: /tf and /joints always, /pose when the tick has a pose,
        /scene when a leg's markers change, every SCENE_KEYFRAME_S of stamps, or with
        full_scene. Stamped with stamp_ns (the caller's clock), else with the tick's `t`.
        BadTick for a message that is not a tick; keys it does not know are ignored (schema 1
        only adds keys). The messages share their constant parts (colours, stamps): read them,
        encode them, do not change them."""
        if type(tick) is not dict:
            raise BadTick(f"not a map: {type(tick).__name__}")
        if stamp_ns is None:
            t = tick.get("t")
            if not _finite(t) or not 0 <= t < 1e9:
                raise BadTick(f"t: expected seconds since the daemon started, got {t!r:.40}")
            stamp_ns = round(t * 1e9)
        legs = tick.get("legs")
        if type(legs) is not dict:
            raise BadTick(f"legs: expected a map of the six legs, got {type(legs).__name__}")
        est = tick.get("estimator")
        est = est if type(est) is dict else {}
        active, fallback, default_est = est.get("active"), est.get("fallback"), est.get("name")
        active = active if type(active) is dict else {}
        fallback = fallback if type(fallback) is dict else {}
        default_est = default_est if type(default_est) is str else None
        ts = timestamp(stamp_ns)
        keyframe = self._keyframe_ns
        full_scene = full_scene or keyframe is None or not 0 <= stamp_ns - keyframe < SCENE_KEYFRAME_S * 1e9
        keys, sent = self._scene_keys, list(self._scene_keys)  # kept only once the whole tick converts
        entities, deletions = [], []
        tick_no = tick.get("tick")
        joints = {"timestamp": ts, "tick": tick_no if type(tick_no) is int else None}
        q = []
        for k, name in enumerate(LEG_NAMES):
            leg = legs.get(name)
            if type(leg) is not dict:
                raise BadTick(f"legs.{name}: missing")
            meas, goal = _three(name, leg, "measured"), _three(name, leg, "goal")
            expected, error = _three(name, leg, "expected", True), _three(name, leg, "error", True)
            state = leg.get("state")
            state = state if type(state) is str else "?"
            contact = leg.get("contact") is True
            who = active.get(name)
            who = who if type(who) is str else default_est
            why = fallback.get(name)
            why = None if why is None else str(why)
            row = {"state": state, "contact": contact, "estimator": who, "fallback": why}
            key = (state, contact, who, why)
            if full_scene or key != keys[k]:
                sent[k] = key
                self._leg_markers(k, name, row, ts, entities, deletions)
            for j in range(3):
                m, g = _num(meas[j]), _num(goal[j])
                q.append(m if m is not None else g if g is not None else 0.0)  # a lost read: its goal
                row[JOINT_NAMES[j]] = {"set": g, "measured": m,
                                       "expected": None if expected is None else _num(expected[j]),
                                       "residual": None if error is None else _num(error[j])}
            joints[name] = row

        transforms = []
        out = {}
        world = self._world_transform(tick.get("pose"), q, ts)
        if world is not None:
            transforms.append(world[0])
            out[TOPIC_POSE] = world[1]
        for lt in self.link_frames.transforms(q):
            x, y, z = lt.translation
            rx, ry, rz, rw = lt.rotation
            transforms.append({"timestamp": ts, "parent_frame_id": lt.parent, "child_frame_id": lt.child,
                               "translation": {"x": x, "y": y, "z": z},
                               "rotation": {"x": rx, "y": ry, "z": rz, "w": rw}})
        out[TOPIC_TF] = {"transforms": transforms}
        if entities:
            out[TOPIC_SCENE] = {"deletions": deletions, "entities": entities}
        out[TOPIC_JOINTS] = joints
        self._scene_keys = sent
        if full_scene:
            self._keyframe_ns = stamp_ns
        return out

    def on_ground(self, row: dict) -> bool:
        """A leg shown in contact: the estimator's decision, or a leg down without a swing."""
        return row["contact"] or row["state"] in GROUND_STATES

    def _leg_markers(self, k: int, name: str, row: dict, ts: dict, entities: list, deletions: list) -> None:
        """One leg's contact sphere (or its deletion) and estimator text."""
        contact, who, why = row["contact"], row["estimator"], row["fallback"]
        cid = f"contact/{name}"
        if self.on_ground(row):
            entities.append(self._entity(ts, self._foot_frames[k], cid, "estimator" if contact else "support",
                                         spheres=[{"pose": {"position": _ORIGIN, "orientation": _IDENTITY},
                                                   "size": self._sphere_size,
                                                   "color": CONTACT_COLOUR if contact else SUPPORT_COLOUR}]))
        else:
            deletions.append({"timestamp": ts, "type": DELETE_MATCHING_ID, "id": cid})
        label = f"{name} {who or '?'}" + (f" (fallback: {why})" if why else "") + f" {row['state']}" + \
            (" contact" if contact else "")
        entities.append(self._entity(ts, self._foot_frames[k], f"estimator/{name}", who or "",
                                     texts=[{"pose": self._text_pose, "billboard": True, "font_size": 14.0,
                                             "scale_invariant": True,
                                             "color": FALLBACK_COLOUR if why else TEXT_COLOUR, "text": label}]))

    # --- parts ------------------------------------------------------------------------------------
    def _world_transform(self, pose, q: list, ts: dict) -> tuple[dict, dict] | None:
        """(world -> base_link FrameTransform, PoseInFrame) from the tick's pose map, or None."""
        if not isinstance(pose, dict):
            return None
        p = pose.get("position")
        if not isinstance(p, (list, tuple)) or len(p) != 3 or not (_finite(p[0]) and _finite(p[1])):
            raise BadTick(f"pose.position: expected [x, y, z], got {p!r:.60}")
        yaw = pose.get("yaw")
        yaw = float(yaw) if _finite(yaw) else 0.0
        z = float(p[2]) if _finite(p[2]) else self._lowest_foot_on_ground(q)
        translation = {"x": float(p[0]), "y": float(p[1]), "z": z}
        rotation = {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * yaw), "w": math.cos(0.5 * yaw)}
        return ({"timestamp": ts, "parent_frame_id": WORLD_FRAME, "child_frame_id": LINK_BASE,
                 "translation": translation, "rotation": rotation},
                {"timestamp": ts, "frame_id": WORLD_FRAME, "pose": {"position": translation, "orientation": rotation}})

    def _lowest_foot_on_ground(self, q: list) -> float:
        """The body height that puts the lowest foot centre's sphere on z = 0 (flat ground)."""
        low = min(kin.foot_body(q[3 * k], q[3 * k + 1], q[3 * k + 2])[2] for k, kin in enumerate(self._kin))
        return self.robot.foot_radius - low

    @staticmethod
    def _entity(ts: dict, frame: str, eid: str, what: str, spheres=(), texts=()) -> dict:
        return {"timestamp": ts, "frame_id": frame, "id": eid, "lifetime": _ZERO_DURATION, "frame_locked": True,
                "metadata": [{"key": "what", "value": what}], "arrows": [], "cubes": [],
                "spheres": list(spheres), "cylinders": [], "lines": [], "triangles": [], "texts": list(texts),
                "models": []}


# --- JSON text -----------------------------------------------------------------------------------

_TRANSFORM_JSON = ('{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":%s,"child_frame_id":%s,'
                   '"translation":{"x":%r,"y":%r,"z":%r},"rotation":{"x":%r,"y":%r,"z":%r,"w":%r}}')
_NAME_JSON: dict[str, str] = {}


def _name_json(name: str) -> str:
    text = _NAME_JSON.get(name)
    if text is None:
        text = _NAME_JSON[name] = json.dumps(name)
    return text


def encode(topic: str, msg: dict) -> bytes:
    """A message of `messages` as compact JSON (what the recorder writes; NaN never leaves as
    NaN). /tf, the largest, goes through a template that is about twice as fast as json.dumps
    and gives the same JSON value; its numbers are finite by construction, and the template
    text is checked for the tokens a non-finite float would leave."""
    if topic == TOPIC_TF:
        parts = []
        for t in msg["transforms"]:
            ts, tr, r = t["timestamp"], t["translation"], t["rotation"]
            parts.append(_TRANSFORM_JSON % (ts["sec"], ts["nsec"], _name_json(t["parent_frame_id"]),
                                            _name_json(t["child_frame_id"]), tr["x"], tr["y"], tr["z"],
                                            r["x"], r["y"], r["z"], r["w"]))
        text = '{"transforms":[' + ",".join(parts) + "]}"
        if "nan" not in text and "inf" not in text:
            return text.encode()
    return _json_bytes(msg)


def _json_bytes(msg: dict) -> bytes:
    try:
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:  # NaN/inf where a caller put one: null, as everywhere in the telemetry
        return json.dumps(json_safe(msg), separators=(",", ":"), allow_nan=False).encode()


# --- the JSON Schemas ------------------------------------------------------------------------------
# The structure of Foxglove's published jsonschema files (github.com/foxglove/foxglove-sdk,
# schemas/jsonschema, MIT): titles, types, required fields and enum values, without the
# descriptions. Foxglove recognises a well-known schema by its name; the structure lets its
# panels list the fields.


def _o(title: str | None, props: dict, required=None) -> dict:
    d = {"type": "object", "properties": props, "required": list(props) if required is None else required}
    if title:
        d = {"title": title, **d}
    return d


def _arr(item: dict) -> dict:
    return {"type": "array", "items": item}


_NUMBER, _STRING, _BOOLEAN = {"type": "number"}, {"type": "string"}, {"type": "boolean"}
_BYTES = {"type": "string", "contentEncoding": "base64"}
_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration", "properties": {
    "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _vector3() -> dict:
    return _o("foxglove.Vector3", {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER})


def _point3() -> dict:
    return _o("foxglove.Point3", {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER})


def _quaternion() -> dict:
    return _o("foxglove.Quaternion", {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER})


def _color() -> dict:
    return _o("foxglove.Color", {"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER})


def _pose() -> dict:
    return _o("foxglove.Pose", {"position": _vector3(), "orientation": _quaternion()})


def _enum(title: str, *names: str) -> dict:
    return {"title": title, "oneOf": [{"title": n, "const": i} for i, n in enumerate(names)]}


def _frame_transforms() -> dict:
    transform = _o("foxglove.FrameTransform", {
        "timestamp": _TIME, "parent_frame_id": _STRING, "child_frame_id": _STRING,
        "translation": _vector3(), "rotation": _quaternion()})
    return _o(SCHEMA_FRAME_TRANSFORMS, {"transforms": _arr(transform)})


def _scene_update() -> dict:
    indices = _arr({"type": "integer", "minimum": 0})
    entity = _o("foxglove.SceneEntity", {
        "timestamp": _TIME, "frame_id": _STRING, "id": _STRING, "lifetime": _DURATION, "frame_locked": _BOOLEAN,
        "metadata": _arr(_o("foxglove.KeyValuePair", {"key": _STRING, "value": _STRING})),
        "arrows": _arr(_o("foxglove.ArrowPrimitive", {
            "pose": _pose(), "shaft_length": _NUMBER, "shaft_diameter": _NUMBER, "head_length": _NUMBER,
            "head_diameter": _NUMBER, "color": _color()})),
        "cubes": _arr(_o("foxglove.CubePrimitive", {"pose": _pose(), "size": _vector3(), "color": _color()})),
        "spheres": _arr(_o("foxglove.SpherePrimitive", {"pose": _pose(), "size": _vector3(), "color": _color()})),
        "cylinders": _arr(_o("foxglove.CylinderPrimitive", {
            "pose": _pose(), "size": _vector3(), "bottom_scale": _NUMBER, "top_scale": _NUMBER, "color": _color()})),
        "lines": _arr(_o("foxglove.LinePrimitive", {
            "type": _enum("foxglove.LineType", "LINE_STRIP", "LINE_LOOP", "LINE_LIST"), "pose": _pose(),
            "thickness": _NUMBER, "scale_invariant": _BOOLEAN, "points": _arr(_point3()), "color": _color(),
            "colors": _arr(_color()), "indices": indices})),
        "triangles": _arr(_o("foxglove.TriangleListPrimitive", {
            "pose": _pose(), "points": _arr(_point3()), "color": _color(), "colors": _arr(_color()),
            "indices": indices})),
        "texts": _arr(_o("foxglove.TextPrimitive", {
            "pose": _pose(), "billboard": _BOOLEAN, "font_size": _NUMBER, "scale_invariant": _BOOLEAN,
            "color": _color(), "text": _STRING})),
        "models": _arr(_o("foxglove.ModelPrimitive", {
            "pose": _pose(), "scale": _vector3(), "color": _color(), "override_color": _BOOLEAN, "url": _STRING,
            "media_type": _STRING, "data": _BYTES})),
    })
    deletion = _o("foxglove.SceneEntityDeletion", {
        "timestamp": _TIME, "type": _enum("foxglove.SceneEntityDeletionType", "MATCHING_ID", "ALL"), "id": _STRING})
    return _o(SCHEMA_SCENE_UPDATE, {"deletions": _arr(deletion), "entities": _arr(entity)})


def _pose_in_frame() -> dict:
    return _o(SCHEMA_POSE_IN_FRAME, {"timestamp": _TIME, "frame_id": _STRING, "pose": _pose()})


def _joints() -> dict:
    value = {"type": ["number", "null"]}
    joint = _o(None, {"set": {**value, "description": "goal sent this tick, rad"},
                      "measured": {**value, "description": "position read this tick, rad"},
                      "expected": {**value, "description": "the estimator's free-motion expectation, rad"},
                      "residual": {**value, "description": "measured - expected (the estimator's error), rad"}})
    leg = _o(None, {"state": _STRING, "contact": {**_BOOLEAN, "description": "the estimator's contact decision"},
                    "estimator": {"type": ["string", "null"], "description": "the estimator deciding this leg"},
                    "fallback": {"type": ["string", "null"], "description": "why it fell back, if it did"},
                    **{j: joint for j in JOINT_NAMES}})
    return {"title": SCHEMA_JOINTS, "description": "per leg and joint: set, measured, expected, residual (rad)",
            **_o(None, {"timestamp": _TIME, "tick": {"type": ["integer", "null"]}, **{n: leg for n in LEG_NAMES}})}


def _string() -> dict:
    return _o(SCHEMA_STRING, {"data": _STRING})


JSON_SCHEMAS: dict[str, dict] = {
    SCHEMA_FRAME_TRANSFORMS: _frame_transforms(),
    SCHEMA_SCENE_UPDATE: _scene_update(),
    SCHEMA_POSE_IN_FRAME: _pose_in_frame(),
    SCHEMA_JOINTS: _joints(),
    SCHEMA_STRING: _string(),
}
