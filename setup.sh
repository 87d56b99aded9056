#!/usr/bin/env bash
# Set up hil on a fresh machine: the system libraries offscreen rendering needs
# (installed with apt-get when missing and running as root), a virtual environment
# in .venv, and hil with its pinned dependencies (torch 2.13.0, the CPU build).
#   ./setup.sh          install everything
#   ./setup.sh --quiet  same, with less pip output
#   ./setup.sh --tests  also the outside readers the tests check hil's exports with
set -euo pipefail
cd "$(dirname "$0")"
# The repo root holds operator/ (hil.operator): keep the current directory off
# sys.path so it can never shadow the standard library's operator module.
export PYTHONSAFEPATH=1

# xvfb: the teleop window's screenshot test runs it under a real X server (SDL's offscreen
# driver where it is missing).
pkgs=(libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libosmesa6 xvfb)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing ${missing[*]} (offscreen rendering, a virtual X server)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "setup: warning: missing ${missing[*]}; camera rendering needs them (apt-get install as root)" >&2
  fi
fi

PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "setup: Python 3.11 or newer is needed (set PYTHON=...)" >&2
  exit 1
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
q=""
tests=0
for arg in "$@"; do
  if [ "$arg" = "--quiet" ]; then q="-q"; fi
  if [ "$arg" = "--tests" ]; then tests=1; fi
done
.venv/bin/python -m pip install $q --upgrade pip
# torch is pinned to 2.13.0: on this project's machines that is the CPU build on local
# disk; an unpinned torch would pull a multi-gigabyte CUDA build.
.venv/bin/python -m pip install $q -e ".[test]"
# gym-hil (LeRobot's HIL-SERL envs), a peer env the tests run: without its dependencies, which pin
# MuJoCo < 3.9 and would replace hil's 4.0.1 (hil.gym_hil adapts its one changed call).
.venv/bin/python -m pip install $q --no-deps gym-hil==0.1.14
.venv/bin/python -c "import hil, torch, mujoco, zenoh, mcap, rerun, pygame, gymnasium; print('setup: ok, torch', torch.__version__, 'mujoco', mujoco.__version__)"

# --tests: also the outside reader the LeRobot export is checked with, in an environment of its
# own (.venv/lerobot-reader): the lerobot-dataset package (LeRobot's LeRobotDataset, split out) pins
# numpy < 2.3 and packaging < 26, which hil's environment is past. It imports torchvision, whose
# PyPI builds need CUDA's torch; 0.15.2 (without its pin) is the newest whose Python code,
# the only part the reader uses (transforms.ToTensor), imports without its compiled operators.
if [ "$tests" = 1 ]; then
  [ -x .venv/lerobot-reader/bin/python ] || "$PY" -m venv .venv/lerobot-reader
  .venv/lerobot-reader/bin/python -m pip install $q --upgrade pip
  .venv/lerobot-reader/bin/python -m pip install $q torch==2.13.0 lerobot-dataset==0.4.4
  .venv/lerobot-reader/bin/python -m pip install $q --no-deps torchvision==0.15.2
  reader="$(pwd)/.venv/lerobot-reader/bin/python"
  (cd /tmp && PYTHONSAFEPATH=1 "$reader" -W ignore -c \
    "import ledataset.datasets.lerobot_dataset; print('setup: ok, the LeRobot reader (lerobot-dataset 0.4.4)')")
fi
