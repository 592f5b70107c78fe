#!/usr/bin/env bash
# Meta-World's extras into a venv:  bash data/metaworld_setup.sh VENV   (default .venv-lerobot)
# MuJoCo renders on the CPU through OSMesa (software OpenGL, MUJOCO_GL=osmesa), a system library: installed
# with apt-get when it is missing (needs root), then requirements-metaworld.txt into the venv.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
venv="${1:-.venv-lerobot}"
if ! ldconfig -p | grep -q libOSMesa; then
  apt-get install -y -q libosmesa6 > /dev/null
fi
"$venv/bin/python" -m pip install -q -r "$here/requirements-metaworld.txt"
MUJOCO_GL=osmesa "$venv/bin/python" -c "import metaworld, mujoco; print('metaworld', metaworld.__name__, 'mujoco', mujoco.__version__)"
