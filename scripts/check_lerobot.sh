#!/usr/bin/env bash
# LeRobot compatibility check (`make check-lerobot`): lerobot's own LeRobotDataset opens a
# freshly generated falldata dataset as it is on disk.
#
# 1. Builds .venv-lerobot (once; rebuilt when the pins below change) with lerobot
#    $LEROBOT_VERSION and only the dependencies its dataset reader imports. lerobot 0.4.4 is
#    the last release for Python 3.11 (0.5 on need 3.12). Its declared torch<2.11 and
#    torchvision<0.26 would pull a CUDA torch of several GB from PyPI, so lerobot goes in
#    with --no-deps beside the CPU torch the project uses (torch 2.13.0) and the torchvision
#    made for it (0.28.0); PyPI's torchvision is a CUDA build whose compiled ops cannot load
#    beside a CPU torch, and `check_lerobot.py patch-torchvision` makes it importable all the
#    same (a two-line guard, see its docstring; lerobot needs torchvision only for image and
#    video features, which falldata has none of).
# 2. Generates a 4-episode dataset (2 shards) with the project's falldata (.venv/bin/falldata,
#    or $FALLDATA), in a temporary directory removed afterwards.
# 3. Reads it in .venv-lerobot (`check_lerobot.py read`, offline) and prints one PASS line.
# Exits non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."

LEROBOT_VERSION=0.4.4
TORCH_VERSION=2.13.0
TORCHVISION_VERSION=0.28.0
# lerobot 0.4.4's own ranges for what LeRobotDataset imports (its full list adds robots,
# policies, training and logging: cmake, diffusers, gymnasium, opencv, wandb, ...).
LEROBOT_DEPS=("datasets>=4.0.0,<5.0.0" "huggingface-hub>=0.34.2,<0.36.0" "jsonlines>=4.0.0,<5.0.0"
              "packaging>=24.2,<26.0" "draccus==0.10.0" "av>=15.0.0,<16.0.0" "accelerate>=1.10.0,<2.0.0"
              "deepdiff>=7.0.1,<9.0.0" "termcolor>=2.4.0,<4.0.0" "einops>=0.8.0,<0.9.0")

PYTHON=${PYTHON:-python3}
VENV=${LEROBOT_VENV:-.venv-lerobot}
FALLDATA=${FALLDATA:-.venv/bin/falldata}
EPISODES=4
PINS="lerobot==$LEROBOT_VERSION torch==$TORCH_VERSION torchvision==$TORCHVISION_VERSION ${LEROBOT_DEPS[*]}"
STAMP=$VENV/.installed

if [[ ! -x $FALLDATA ]]; then
  echo "FAIL: $FALLDATA not found: run \`make install\` first (or set FALLDATA)" >&2; exit 1
fi

if [[ ! -f $STAMP || "$(cat "$STAMP")" != "$PINS" ]]; then
  echo "== building $VENV (lerobot $LEROBOT_VERSION, torch $TORCH_VERSION CPU, torchvision $TORCHVISION_VERSION)"
  rm -f "$STAMP"
  [[ -x $VENV/bin/python ]] || "$PYTHON" -m venv "$VENV"
  pip=("$VENV/bin/python" -m pip install -q)
  "${pip[@]}" --upgrade pip
  # torch first, so that nothing after it pulls a CUDA build.
  "${pip[@]}" "torch==$TORCH_VERSION"
  "${pip[@]}" "torchvision==$TORCHVISION_VERSION" "${LEROBOT_DEPS[@]}"
  # Last and without its dependencies (see the top of this file): pip then has nothing to
  # resolve and reports no conflicts for the ranges we knowingly leave.
  "${pip[@]}" --no-deps "lerobot==$LEROBOT_VERSION"
  "$VENV/bin/python" scripts/check_lerobot.py patch-torchvision
  echo "$PINS" > "$STAMP"
fi

WORK=$(mktemp -d "${TMPDIR:-/tmp}/falldata-lerobot.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
echo "== generating $EPISODES episodes with $FALLDATA"
"$FALLDATA" generate "$WORK/ds" --episodes "$EPISODES" --shard-size 2 --workers 1 --seed 11 --no-progress
echo "== reading them with lerobot $LEROBOT_VERSION's LeRobotDataset"
# HF_HOME in the scratch directory: the `datasets` cache it writes is removed with it.
HF_HOME="$WORK/hf" HF_HUB_OFFLINE=1 "$VENV/bin/python" scripts/check_lerobot.py read "$WORK/ds" --episodes "$EPISODES"
