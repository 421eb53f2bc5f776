#!/usr/bin/env bash
# A venv for another physics engine, for `scarab bench engines --python DIR/bin/python`: the
# package set of constraints.txt with MuJoCo at VERSION. The project itself is not installed
# there (pip install -e would rewrite this checkout's egg-info); the bench runs this checkout's
# code through PYTHONPATH.
#   scripts/engine_venv.sh /tmp/venv-mj4 4.2.0
set -euo pipefail
if [ $# -ne 2 ]; then
    echo "usage: $0 VENV_DIR MUJOCO_VERSION" >&2
    exit 2
fi
dir=$1
version=$2
root=$(cd "$(dirname "$0")/.." && pwd)
${PYTHON:-python3} -m venv "$dir"
"$dir/bin/python" -m pip install --quiet --upgrade pip
# MuJoCo 4 is three wheels (mujoco, mujoco-core, mujoco-studio), pinned to each other by mujoco.
sed "s/^mujoco==.*/mujoco==$version/" "$root/constraints.txt" > "$dir/constraints.txt"
"$dir/bin/python" -m pip install --quiet -r "$dir/constraints.txt"
"$dir/bin/python" -c 'import mujoco; print("mujoco", mujoco.__version__, "in", __import__("sys").prefix)'
