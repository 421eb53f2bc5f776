"""scarabctl's text: status, tick, event and other telemetry messages as lines for a terminal,
and any message made JSON-safe (non-finite floats -> null, bytes -> hex).
"""
from __future__ import annotations

import math

SIMULATED_LEVELS = "simulated-air-swings"  # estimator.model_store.PROVENANCE_SOURCES: our world's, not the robot's


def _f(v, fmt="+.3f") -> str:
    return "-" if v is None else format(v, fmt)


def format_status(s: dict) -> str:
    robot = s.get("robot") or {}
    cmd = s.get("command") or {}
    pose = s.get("pose")
    loop = s.get("loop") or {}
    last = loop.get("last_second") or {}
    rt = s.get("realtime") or {}
    v = cmd.get("velocity") or [0, 0, 0]
    lines = [
        f"scarabd {s.get('version')}  pid {s.get('pid')}  hal {s.get('hal')}  lifecycle {s.get('lifecycle')}"
        + (f"  ERROR: {s['error']}" if s.get("error") else ""),
        f"robot    {robot.get('state')}  gait {robot.get('gait')}  mode {robot.get('mode')}  "
        f"swing {robot.get('swing')}  estimator {robot.get('estimator')}  swings {robot.get('swings')}",
        f"command  vx {_f(v[0])} m/s  vy {_f(v[1])} m/s  yaw {_f(v[2])} rad/s  "
        f"deadman {_f(cmd.get('deadman_s'), '.2f')} s  deadman stops {cmd.get('deadman_stops')}",
    ]
    lines += safety_lines(s.get("safety") or {})
    lines += estimator_lines(s.get("estimator") or {})
    lines.append(calibration_line(s.get("calibration")))
    if pose:
        p = pose["position"]
        lines.append(f"pose     x {_f(p[0])} y {_f(p[1])} z {_f(p[2])} m  yaw {_f(math.degrees(pose['yaw']), '+.1f')} deg  ({pose['source']})")
    jit = last.get("jitter_us") or {}
    late = last.get("late_us") or {}
    lines.append(
        f"loop     ticks {loop.get('ticks')}  overruns {loop.get('overruns')}  "
        f"jitter p99 {_f(jit.get('p99'), '.0f')} us  late p99 {_f(late.get('p99'), '.0f')} us  "
        f"fifo {'yes' if rt.get('fifo') else 'no (' + str(rt.get('reason')) + ')'}"
    )
    return "\n".join(lines)


def safety_lines(safety: dict) -> list[str]:
    """One line when a safety layer is in effect (the trunk off its feet, a leg tucked up,
    servos on reduced torque); none for a robot on its feet with nothing reduced."""
    parts = []
    if safety.get("trunk") not in (None, "upright"):
        parts.append(f"trunk {safety['trunk']}")
    if safety.get("disabled_leg"):
        parts.append(f"leg {safety['disabled_leg']} tucked up")
    if safety.get("reduced"):
        parts.append(f"reduced torque on {', '.join(safety['reduced'])}")
    return [f"safety   {'; '.join(parts)}"] if parts else []


def estimator_lines(est: dict) -> list[str]:
    """One line per leg that is not running its model (a fallback: since when, why) or whose
    model carries an injected fault, then the way back; one line naming the legs whose model's
    decision levels were simulated in our world (the shipped model's), and one for a shadow;
    none when every leg runs its own model unharmed."""
    lines = []
    legs = est.get("legs") or {}
    for name, leg in legs.items():
        fb, injected = leg.get("fallback"), leg.get("injected")
        if fb is None and injected is None:
            continue
        text = f"estimator {name}  {leg.get('estimator')}"
        if fb is not None:
            since = "" if fb.get("since_t") is None else \
                f" since t {fb['since_t']:.2f} s ({fb.get('for_s') or 0:.1f} s ago)"
            text += f", fallback from {leg.get('model')}{since}: {fb.get('reason')}"
            if fb.get("rearmed"):
                text += f"  (re-armed: back on {leg.get('model')} at its next swing)"
        if injected is not None:
            text += f"  [fault {injected} injected]"
        lines.append(text)
    if lines:
        down = [n for n, leg in legs.items() if leg.get("fallback") and not leg["fallback"].get("rearmed")]
        ways = []
        if any(leg.get("injected") for leg in legs.values()):
            ways.append("end injected faults: scarabctl inject clear")
        if down:
            ways.append("retry the model: scarabctl estimator rearm")
        if ways:
            lines.append("estimator " + "; ".join(ways))
    simulated = [name for name, leg in legs.items() if leg.get("levels") == SIMULATED_LEVELS]
    if simulated:
        on = "every leg" if len(simulated) == len(legs) == 6 else ",".join(simulated)
        lines.append(f"estimator levels of {on} simulated in our world, not measured on this robot: "
                     "scarabctl calibrate sets them on the robot")
    if est.get("shadow"):
        lines.append(f"shadow   {est['shadow']} on {','.join(est.get('shadow_legs') or [])}")
    return lines


def calibration_line(cal: dict | None) -> str:
    """The `calibrate` run (scarabd.calibration's snapshot): idle, where it is, or how the last
    one ended: done (where the models went, which legs took them), aborted or failed (why)."""
    if not cal:
        return "calibrate idle"
    phase, legs, n = cal.get("phase"), cal.get("legs") or [], cal.get("swings")
    out = cal.get("out")
    if phase == "planning":
        return f"calibrate planning {','.join(legs)}, {n} swings each ({cal.get('support')})  -> {out}"
    if phase == "swinging":
        leg, done = cal.get("leg"), cal.get("leg_swings_done") or 0
        which = f"leg {legs.index(leg) + 1} of {len(legs)}, " if leg in legs else ""
        return (f"calibrate running  leg {leg} swing {min(done + 1, n or done + 1)}/{n}  "
                f"({which}{100 * (cal.get('progress') or 0):.0f} % of all swings)  -> {out}")
    if phase == "returning":
        return f"calibrate aborting  leg {cal.get('leg')} back to its hold position ({cal.get('reason')})"
    if phase == "fitting":
        return f"calibrate fitting {','.join(legs)} off the control loop  -> {out}"
    if phase == "done":
        r = cal.get("result") or {}
        models = r.get("models") or {}
        loaded = cal.get("loaded") or []
        where = r.get("out") or out
        if models and all(str(path) == f"{where}/oe-{leg}.model" for leg, path in models.items()):
            went = f"{where}/oe-LEG.model for {','.join(models)}"
        else:
            went = ", ".join(str(path) for path in models.values()) or "none"
        took = f"loaded on {','.join(loaded)}" if loaded else "not loaded"
        error = f"  ({r['load_error']})" if r.get("load_error") else ""
        return f"calibrate done  models {went}  {took}{error}"
    if phase == "aborted":
        return f"calibrate aborted: {cal.get('reason')} ({cal.get('swings_done') or 0} swings done; nothing loaded)"
    if phase == "failed":
        return f"calibrate failed: {cal.get('reason')}"
    return f"calibrate {phase}"


def format_tick(m: dict) -> str:
    r = m.get("robot") or {}
    v = (m.get("command") or {}).get("velocity") or [0, 0, 0]
    pose = m.get("pose")
    where = ""
    if pose:
        p = pose["position"]
        where = f"  x {_f(p[0])} y {_f(p[1])} yaw {_f(math.degrees(pose['yaw']), '+.1f')}deg"
    contacts = "".join("x" if c else "." for c in m.get("contact") or [])
    lp = m.get("loop") or {}
    return (f"t {m.get('t', 0):9.2f}  tick {m.get('tick')}  {m.get('lifecycle')}/{r.get('state')}  "
            f"v {_f(v[0])} {_f(v[1])} {_f(v[2])}{where}  contact {contacts}  late {_f(lp.get('late_us'), '.0f')}us")


def format_message(topic: str, m: dict) -> str:
    kind = m.get("type")
    if kind == "tick":
        return f"[{topic}] " + format_tick(m)
    if kind == "status":
        return f"[{topic}] " + format_status(m).replace("\n", " | ")
    if kind == "event":
        fields = " ".join(f"{k}={v}" for k, v in m.items() if k not in ("schema", "type", "t", "event"))
        return f"[{topic}] t {m.get('t', 0):9.2f}  {m.get('event')}  {fields}"
    return f"[{topic}] {m}"
