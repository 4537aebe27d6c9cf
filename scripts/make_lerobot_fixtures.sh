#!/usr/bin/env bash
# Build the LeRobot fixtures under tests/data/fixtures/lerobot/ with LeRobot's own writer and reader.
#
# Not part of CI: LeRobot needs its own Python (0.6.x needs >= 3.12) and pulls CUDA torch (~5 GB).
# Two throwaway venvs: lerobot 0.6.1 (writes codebase v3.0) and lerobot 0.3.3 (the last that writes
# v2.1). Each writes a tiny dataset (2 episodes x 10 frames, 32 px, a flat colour per frame) and records
# what its LeRobotDataset(video_backend="pyav") returns per frame. Then our exporter writes a v3.0
# dataset from a small RLDS dataset and LeRobot 0.6.1's reader checks it.
#
# Usage: scripts/make_lerobot_fixtures.sh [install|fixtures|all]   (default all)
#   PY312=/path/to/python3.12  PY311=/path/to/python3.11  VENV_ROOT=/tmp
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
stage="${1:-all}"
VENV_ROOT="${VENV_ROOT:-/tmp}"
PY312="${PY312:-/root/.pyenv/versions/3.12.1/bin/python3.12}"  # any Python >= 3.12
PY311="${PY311:-/usr/bin/python3.11}"  # 3.10 or 3.11 (lerobot 0.3.3)
V6="$VENV_ROOT/lerobot-venv-0.6.1"
V3="$VENV_ROOT/lerobot-venv-0.3.3"
out="$here/tests/data/fixtures/lerobot"

make_venv() {  # python, venv dir, lerobot requirement
  if [ ! -x "$2/bin/python" ]; then "$1" -m venv "$2"; fi
  # The machine's pip constraints (torch caps) do not apply to this throwaway venv.
  PIP_CONSTRAINT= "$2/bin/python" -m pip install --quiet "$3"
  "$2/bin/python" -c "import lerobot, torch, av; print('lerobot', lerobot.__version__, 'torch', torch.__version__, 'av', av.__version__)"
}

if [ "$stage" = install ] || [ "$stage" = all ]; then
  make_venv "$PY312" "$V6" "lerobot[dataset]==0.6.1"  # 0.6 moved pyarrow/av/datasets to this extra
  make_venv "$PY311" "$V3" "lerobot==0.3.3"
fi

if [ "$stage" = fixtures ] || [ "$stage" = all ]; then
  mkdir -p "$out"
  # Each writer runs in its own venv; HF_LEROBOT_HOME keeps LeRobot off ~/.cache.
  HF_HUB_OFFLINE=1 HF_LEROBOT_HOME="$VENV_ROOT/lerobot-home" \
    "$V6/bin/python" "$here/scripts/lerobot_fixture_writer.py" write --out="$out/v30" --fps=10
  HF_HUB_OFFLINE=1 HF_LEROBOT_HOME="$VENV_ROOT/lerobot-home" \
    "$V3/bin/python" "$here/scripts/lerobot_fixture_writer.py" write --out="$out/v21" --fps=10
  # Our exporter (this repo's env), then LeRobot's reader on its output.
  tmp="$(mktemp -d)"
  PYTHONPATH="$here" python -c "
from evla_jax.data.testing import make_fake_libero
make_fake_libero('$tmp/rlds', name='evla_sim_export', episodes=2, steps=10, image_size=32)"
  PYTHONPATH="$here" python -m evla_jax.data.export_lerobot --rlds="$tmp/rlds/evla_sim_export/1.0.0" \
      --out="$tmp/exported"
  HF_HUB_OFFLINE=1 HF_LEROBOT_HOME="$VENV_ROOT/lerobot-home" \
    "$V6/bin/python" "$here/scripts/lerobot_fixture_writer.py" record --root="$tmp/exported" \
      --record="$out/exported_read_by_lerobot.json"
  PYTHONPATH="$here" python "$here/scripts/lerobot_fixture_writer.py" compare-export \
      --root="$tmp/exported" --record="$out/exported_read_by_lerobot.json"
  rm -rf "$tmp"
  du -sh "$out"/*
fi
