#!/usr/bin/env bash
# Downloads (here, where PyPI is reachable) the wheels the GPU image lacks into .wheels/ (ignored
# by git; name it in the device call's `carry`). benchmarks/gpu_setup.sh installs them there.
# The GPU image runs Python 3.12 on x86_64 with jax, flax, optax, orbax and torch already in it.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .wheels
pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 --platform any -d .wheels \
  mujoco==3.17.0 mujoco-mjx==3.17.0 trimesh ml-collections
ls -la .wheels
