"""The Foxglove layout that ships with `scarabctl view` and fits the recordings too.

LAYOUT_PATH is the file (package data): a 3D panel following base_link in the world frame,
with the URDF from /robot_description, the /scene markers, the /pose and every frame of /tf,
and Plot panels of one leg's (LEG) set, measured and expected joint positions and its
residuals, from /joints. It is made by the Foxglove SDK's own layout types (foxglove.layouts),
so its format is the SDK's: `python -m scarabd.layouts.make` writes it again (the view extra), and
a test checks the file is what this makes.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

LAYOUT_PATH = Path(__file__).with_name("scarab-foxglove.json")
LEG = "LF"  # the leg the plots show; edit a series' path in Foxglove for another
COLOURS = {"set": "#4e98e2", "measured": "#f5a623", "expected": "#7ed321", "residual": "#d0021b"}


def build_layout(leg: str = LEG):
    """The layout as a foxglove.layouts.Layout (imports the SDK)."""
    import foxglove.layouts as fl

    from gait.link_frames import LINK_BASE
    from gait.robot import JOINT_NAMES
    from scarabd.foxglove_frames import (TOPIC_JOINTS, TOPIC_POSE, TOPIC_ROBOT_DESCRIPTION, TOPIC_SCENE,
                                         WORLD_FRAME)

    three_d = fl.ThreeDeePanel(
        title="SCARAB",
        config=fl.ThreeDeeConfig(
            follow_tf=LINK_BASE,
            fixed_frame=WORLD_FRAME,
            follow_mode="follow-position",
            camera_state=fl.ThreeDeeCameraState(distance=0.9, perspective=True, phi=55.0, theta_offset=30.0),
            scene=fl.BaseRendererSceneSettings(
                transforms=fl.BaseRendererTransforms(show_label=False, axis_size=0.02)),
            layers={
                "grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id=WORLD_FRAME, size=4.0, divisions=40,
                                                         label="Ground (z = 0)", order=1),
                "scarab-urdf": fl.BaseRendererUrdfLayerSettings(visible=True, label="SCARAB (URDF)", order=2,
                                                                source_type="topic", topic=TOPIC_ROBOT_DESCRIPTION,
                                                                display_mode="visual"),
            },
            topics={
                TOPIC_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                TOPIC_POSE: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow",
                                                             arrow_scale=(0.08, 0.01, 0.01)),
            },
        ),
    )

    def joint_plot(joint: str):
        return fl.PlotPanel(
            title=f"{leg} {joint}: set, measured, expected (rad)",
            config=fl.PlotConfig(paths=[
                fl.PlotSeries(value=f"{TOPIC_JOINTS}.{leg}.{joint}.{what}", label=f"{joint} {what}",
                              color=COLOURS[what], enabled=True)
                for what in ("set", "measured", "expected")], show_legend=True, legend_display="top"))

    residuals = fl.PlotPanel(
        title=f"{leg} residuals, measured - expected (rad)",
        config=fl.PlotConfig(paths=[
            fl.PlotSeries(value=f"{TOPIC_JOINTS}.{leg}.{joint}.residual", label=f"{joint} residual", enabled=True)
            for joint in JOINT_NAMES], show_legend=True, legend_display="top"))
    plots = fl.SplitContainer(direction="column", items=[
        *(fl.SplitItem(content=joint_plot(joint)) for joint in JOINT_NAMES), fl.SplitItem(content=residuals)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=plots)]))


def layout_json(leg: str = LEG) -> str:
    """The file's text: the SDK's JSON, indented for review."""
    return json.dumps(json.loads(build_layout(leg).to_json()), indent=2) + "\n"


def main() -> int:
    try:
        text = layout_json()
    except ImportError:
        print("python -m scarabd.layouts.make: needs the Foxglove SDK: pip install -e '.[view]'", file=sys.stderr)
        return 2
    LAYOUT_PATH.write_text(text)
    print(f"wrote {LAYOUT_PATH}")
    return 0
