#!/usr/bin/env python3
"""Render SCARAB from its URDF (gait.urdf) at the standing pose, for the README.

    .venv/bin/python scripts/render_robot.py [-o docs/figures/scarab-urdf.png] [--renderer auto|mujoco|matplotlib]

mujoco: the URDF loaded by MuJoCo (`MjSpec`), a floor added, the joints set by name to
`hal.emulator.world.standing_pose`, drawn by MuJoCo's offscreen renderer (needs an OpenGL
backend: MUJOCO_GL=egl, set here unless already given; Mesa's llvmpipe will do).
matplotlib: the same pose drawn from `gait.link_frames` (trunk box, links as tubes, feet as
dots), for a machine without OpenGL. auto: mujoco, else matplotlib.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MUJOCO_GL", "egl")

from gait.link_frames import base_poses  # noqa: E402
from gait.robot import JOINT_NAMES, LEG_NAMES, load_robot  # noqa: E402
from gait.urdf import robot_urdf  # noqa: E402

DEFAULT_OUTPUT = REPO / "docs" / "figures" / "scarab-urdf.png"
WIDTH, HEIGHT = 1200, 800
# MuJoCo fuses joint-less bodies by default (the root into the world, the feet into the tibias).
MUJOCO_EXTENSION = '<mujoco><compiler fusestatic="false" discardvisual="false"/></mujoco>'


def standing(robot):
    from hal.emulator.world import standing_pose

    return standing_pose(robot)


def render_mujoco(robot, q, path: Path) -> None:
    import xml.etree.ElementTree as ET

    import mujoco
    from PIL import Image

    root = ET.fromstring(robot_urdf(robot))
    root.insert(0, ET.fromstring(MUJOCO_EXTENSION))
    spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))
    spec.body("base_link").pos = [0.0, 0.0, robot.gait.stand_height + robot.foot_radius]
    spec.visual.global_.offwidth, spec.visual.global_.offheight = WIDTH, HEIGHT
    spec.visual.quality.shadowsize = 4096
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.86, 0.86, 0.84], rgb2=[0.78, 0.78, 0.76], width=512, height=512)
    grid = spec.add_material(name="grid", texrepeat=[8, 8], reflectance=0.0)
    grid.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[1.0, 1.0, 1.0], rgb2=[0.85, 0.88, 0.92], width=256, height=256)
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.01], material="grid")
    spec.worldbody.add_light(pos=[0.4, 0.6, 1.5], dir=[-0.3, -0.4, -1.0], castshadow=True)
    model = spec.compile()
    data = mujoco.MjData(model)
    for k, name in enumerate(f"{leg}_{joint}" for leg in LEG_NAMES for joint in JOINT_NAMES):
        data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]] = q[k]
    mujoco.mj_forward(model, data)
    # The URDF's collision geoms coincide with its visuals: hide them.
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if model.geom_bodyid[g] != 0 and not name.endswith("_visual"):
            model.geom_rgba[g, 3] = 0.0
    camera = mujoco.MjvCamera()
    camera.lookat[:] = [0.0, 0.0, 0.06]
    camera.distance, camera.azimuth, camera.elevation = 0.75, 215.0, -28.0
    with mujoco.Renderer(model, HEIGHT, WIDTH) as renderer:
        renderer.update_scene(data, camera)
        Image.fromarray(renderer.render()).save(path)


def render_matplotlib(robot, q, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    z0 = robot.gait.stand_height + robot.foot_radius
    poses = base_poses(robot, q)
    fig = plt.figure(figsize=(WIDTH / 150, HEIGHT / 150), dpi=150)
    ax = fig.add_subplot(projection="3d")
    sx, sy, sz = (s / 2 for s in robot.body_size)
    c = np.array([[x, y, z + z0] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
    ax.add_collection3d(Poly3DCollection([c[f] for f in faces], facecolor=(0.2, 0.2, 0.25, 0.9), edgecolor="k"))
    for leg in LEG_NAMES:
        chain = np.array([poses[f"{leg}_{link}"][0] for link in ("coxa", "femur", "tibia", "foot")]) + [0, 0, z0]
        for a, b, colour, width in ((0, 1, "#d98c1a", 9), (1, 2, "#bfbfc7", 9), (2, 3, "#d98c1a", 5)):
            ax.plot(*chain[[a, b]].T, color=colour, linewidth=width, solid_capstyle="round")
        ax.scatter(*chain[3], s=60, color="k", depthshade=False)
    r = 0.3
    ax.set(xlim=(-r, r), ylim=(-r, r), zlim=(0, 2 * r / 3), xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    ax.set_box_aspect((1, 1, 1 / 3))
    ax.set_zticks([0.0, 0.1, 0.2])
    ax.view_init(elev=28, azim=215 - 180)
    ax.set_title(f"{robot.name} from its URDF, standing pose")
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-o", "--output", default=str(DEFAULT_OUTPUT), help="PNG to write (default: %(default)s)")
    p.add_argument("--robot", metavar="TOML", help="robot description (default: the shipped SCARAB description)")
    p.add_argument("--renderer", choices=["auto", "mujoco", "matplotlib"], default="auto",
                   help="auto: MuJoCo offscreen, or matplotlib without OpenGL (default: auto)")
    args = p.parse_args(argv)
    robot = load_robot(args.robot)
    q = standing(robot)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    renderer = args.renderer
    if renderer in ("auto", "mujoco"):
        try:
            render_mujoco(robot, q, out)
            renderer = "mujoco"
        except Exception as exc:  # no OpenGL backend: fall back, or fail when mujoco was asked for
            if renderer == "mujoco":
                raise
            print(f"render_robot: MuJoCo offscreen rendering unavailable ({type(exc).__name__}: {exc}); "
                  "using matplotlib", file=sys.stderr)
            renderer = "matplotlib"
    if renderer == "matplotlib":
        render_matplotlib(robot, q, out)
    print(f"{out} ({renderer}, standing pose: stand_height {robot.gait.stand_height:g} m, "
          f"reach {robot.gait.stand_reach:g} m; {math.degrees(max(abs(v) for v in q)):.0f} deg largest joint angle)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
