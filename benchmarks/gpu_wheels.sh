#!/usr/bin/env bash
# Downloads the wheels the GPU device lacks (it has Python 3.12 and JAX, no mujoco, no network)
# into .wheels/ (git-ignored), to carry with a device run. There:
#   python -m pip install -q --no-index --no-deps --target /tmp/pylib .wheels/*.whl
#   export PYTHONPATH=$PWD:/tmp/pylib MUJOCO_GL=disable
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux2014_x86_64 --platform manylinux_2_28_x86_64 -d .wheels \
  mujoco==4.0.1 mujoco-core==4.0.1 mujoco-studio==4.0.1 mujoco-mjx==3.17.0 trimesh etils absl-py glfw tqdm
ls -l .wheels
