#!/usr/bin/env bash
# Meta-World's extras into a venv:  bash data/metaworld_setup.sh VENV   (default .venv-lerobot)
# MuJoCo renders on the CPU through OSMesa (software OpenGL, MUJOCO_GL=osmesa), a system library: installed
# with apt-get when it is missing (needs root; the package lists are updated first if it is not found), then
# requirements-metaworld.txt into the venv.
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
venv="${1:-.venv-lerobot}"
if ! ldconfig -p | grep -q libOSMesa; then
  if ! apt-get install -y -q libosmesa6 > /dev/null; then
    apt-get update -q > /dev/null
    apt-get install -y -q libosmesa6 > /dev/null
  fi
fi
"$venv/bin/python" -m pip install -q -r "$here/requirements-metaworld.txt"
MUJOCO_GL=osmesa "$venv/bin/python" -c "import metaworld, mujoco; print('metaworld and mujoco', mujoco.__version__)"
