"""The rooms of the tree and who may import whom (docs/architecture.md, DESIGN section 3).

Every import of every module is read with `ast`, at module level and inside functions alike,
so a robot module cannot reach the lab or the emulator by a lazy import either; the one
sanctioned lazy import is the daemon building the emulator world when `--hal emulator` asks.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("gait", "hal", "estimator", "scarabd", "lab")

# Third-party modules the robot half may import (its `pip install .` dependencies).
ROBOT_THIRD_PARTY = {"numpy", "serial", "dynamixel_sdk", "zmq", "msgpack", "structlog", "mcap"}
ROBOT_ROOMS = ("gait", "hal", "estimator", "scarabd")

# room -> the rooms of this tree it may import (itself included).
MAY_IMPORT = {
    "gait": {"gait"},
    "hal": {"gait", "hal"},
    "hal.emulator": {"gait", "hal", "hal.emulator"},
    "estimator": {"gait", "hal", "estimator"},
    "scarabd": {"gait", "hal", "estimator", "scarabd"},
    "lab": {"gait", "hal", "hal.emulator", "estimator", "scarabd", "lab"},
}
THIRD_PARTY_EXTRA = {"gait": set(), "hal.emulator": {"mujoco"}}  # beyond the stdlib and numpy
# (module, room) pairs allowed inside a function only: the daemon opens the emulator on request.
LAZY_ALLOWED = {("scarabd.hal_backends", "hal.emulator")}
# (module, third-party package) pairs allowed inside a function only: a workstation extra that
# the module asks for when run (`scarabctl view`, the view extra), never at import time.
LAZY_THIRD_PARTY = {("scarabd.view", "foxglove"), ("scarabd.layouts", "foxglove")}


def room_of(module: str) -> str | None:
    if module == "hal.emulator" or module.startswith("hal.emulator."):
        return "hal.emulator"
    top = module.split(".")[0]
    return top if top in MAY_IMPORT else None


def module_name(path: Path, root: Path = REPO) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> list[tuple[str, int, bool]]:
    """(imported module, line, at module level) for every import statement in the file."""
    tree = ast.parse(path.read_text(), str(path))
    top_level = {id(n) for n in tree.body}
    # imports under `if TYPE_CHECKING:` or try/except at module level still run at import time
    for n in tree.body:
        if isinstance(n, (ast.If, ast.Try)):
            top_level.update(id(c) for c in ast.walk(n))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, id(node) in top_level) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.module, node.lineno, id(node) in top_level))
            # `from hal import emulator` imports hal.emulator
            out += [(f"{node.module}.{a.name}", node.lineno, id(node) in top_level) for a in node.names
                    if room_of(f"{node.module}.{a.name}") == "hal.emulator"]
    return out


def violations(root: Path = REPO) -> list[str]:
    stdlib = sys.stdlib_module_names
    found = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            mod = module_name(path, root)
            room = room_of(mod)
            for target, line, at_top in imports_of(path):
                troom = room_of(target)
                where = f"{path.relative_to(root)}:{line}: {mod} imports {target}"
                if troom is not None:
                    if troom in MAY_IMPORT[room]:
                        continue
                    if (mod, troom) in LAZY_ALLOWED and not at_top:
                        continue
                    found.append(f"{where} (room {room} may not import {troom})")
                    continue
                top = target.split(".")[0]
                if top in stdlib or top == "numpy" or room == "lab":
                    continue
                if top in THIRD_PARTY_EXTRA.get(room, set()):
                    continue
                if (mod, top) in LAZY_THIRD_PARTY and not at_top:
                    continue
                if room == "gait" or (room in ROBOT_ROOMS and top not in ROBOT_THIRD_PARTY):
                    found.append(f"{where} (third-party {top} is not a robot dependency)")
    return found


def test_every_module_imports_only_what_its_room_may():
    assert violations() == []


def test_the_rule_catches_a_robot_module_reaching_into_the_lab(tmp_path):
    """A scratch copy of the tree with one deliberate violation each: the test must see them."""
    for pkg in PACKAGES:
        subprocess.run(["cp", "-r", str(REPO / pkg), str(tmp_path / pkg)], check=True)
    (tmp_path / "estimator" / "sneaky.py").write_text("def f():\n    from lab.logio import read_log\n")
    (tmp_path / "scarabd" / "sneaky.py").write_text("import mujoco\nfrom hal.emulator import world\n")
    (tmp_path / "gait" / "sneaky.py").write_text("import scipy.optimize\n")
    (tmp_path / "scarabd" / "view.py").write_text("import foxglove\n")  # the view's extra, at import time
    every = violations(tmp_path)  # one scan of the scratch tree serves both checks
    found = [v for v in every if "sneaky" in v]
    assert any("estimator/sneaky.py:2" in v and "may not import lab" in v for v in found), found
    assert any("scarabd/sneaky.py:1" in v and "mujoco" in v for v in found), found
    assert any("scarabd/sneaky.py:2" in v and "may not import hal.emulator" in v for v in found), found
    assert any("gait/sneaky.py:1" in v and "scipy" in v for v in found), found
    assert len({v.split(' imports ')[0] for v in found}) == 4, found
    assert [v for v in every if "view.py" in v] == [
        "scarabd/view.py:1: scarabd.view imports foxglove (third-party foxglove is not a robot dependency)"]


ROBOT_MODULES = sorted(
    module_name(p) for room in ROBOT_ROOMS for p in (REPO / room).rglob("*.py")
    if room_of(module_name(p)) in ROBOT_ROOMS
)


def test_the_daemons_modules_load_no_physics_plots_or_lab():
    """Import every robot module in a fresh interpreter, as the robot would, and look."""
    probe = (
        "import importlib, sys\n"
        f"for m in {ROBOT_MODULES!r}: importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('mujoco', 'matplotlib', 'sklearn', 'scipy', 'lab', 'foxglove') or m.startswith('hal.emulator'))\n"
        "print(' '.join(bad))\n"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    assert len(ROBOT_MODULES) > 40
    assert r.stdout.split() == []


@pytest.mark.parametrize("module", ["scarabd.daemon_main", "scarabd.ctl"])
def test_the_entry_points_of_the_robot_are_robot_modules(module):
    assert module in ROBOT_MODULES
