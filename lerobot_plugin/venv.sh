#!/usr/bin/env bash
# Make a virtual environment with lerobot 0.4.4 and this plugin, on a CPU machine with Python 3.11:
#     bash lerobot_plugin/venv.sh [VENV_DIR]      (default .venv-lerobot; about 2 minutes, 400 MB downloaded)
# lerobot 0.4.4 (the newest for Python 3.11; 0.5 needs 3.12) pins torch<2.11 and torchvision<0.26, whose wheels
# here are CUDA builds of several GB. So it is installed without its dependencies, which requirements.txt names
# at versions that work together, beside torch 2.13.0 (CPU) and torchvision 0.28.0.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${1:-$here/../.venv-lerobot}"
python3 -m venv "$venv"
source "$venv/bin/activate"
python -m pip install -q --upgrade pip
python -m pip install -q torch==2.13.0 torchvision==0.28.0
python -m pip install -q --no-deps lerobot==0.4.4
python -m pip install -q -r "$here/requirements.txt"
# torchvision 0.28.0 from the registry is a CUDA build: its C++ ops do not load beside a CPU torch, and two
# fake-kernel registrations (nms, qnms) are not guarded by extension._has_ops() as the others are, so
# `import torchvision` fails, and with it LeRobotDataset. Guard them as the others are guarded.
meta="$(python -c 'import importlib.util as u; print(u.find_spec("torchvision").submodule_search_locations[0])')/_meta_registrations.py"
sed -i 's/^@torch.library.register_fake("torchvision::\(q\?nms\)")$/@(torch.library.register_fake("torchvision::\1") if torchvision.extension._has_ops() else (lambda f: f))/' "$meta"
python -m pip install -q -e "$here"
python -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset; import lerobot_policy_tbd_vla" \
  && echo "lerobot venv ready: source $venv/bin/activate"
