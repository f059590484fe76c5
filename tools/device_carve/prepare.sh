#!/usr/bin/env bash
# Prepare the GPU carve benchmark (issue 4) on THIS machine, for the device tool's `run`:
#   .device/carve_case.npz  the speed case as the carve stage built it (python -m worker.bench_carve_gpu export)
#   .device/whl/            moderngl + glcontext wheels for the GPU machine's Python 3.12 (it has numpy)
#   .device/gl/             the GL loader packages (EGL, GLVND) of Debian amd64, unpacked there
# Then, with the device tool:  run(command="bash tools/device_carve/run.sh", carry=[".device"], timeout_s=300)
# (.device/ is ignored by git; the three together are about 9 MB of the 64 MiB a call may carry.)
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
mkdir -p .device/whl .device/gl
$PY -m worker.bench_carve_gpu export --out .device/carve_case.npz  # always: it must be today's carve
version() { grep -i "^$1==" requirements.lock | cut -d= -f3; }
$PY -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform manylinux1_x86_64 --platform manylinux_2_5_x86_64 -d .device/whl \
  "moderngl==$(version moderngl)" "glcontext==$(version glcontext)"
o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
mkdir -p /tmp/amd64/partial
# shellcheck disable=SC2086
apt-get $o update -qq
# shellcheck disable=SC2086
(cd .device/gl && apt-get $o download -qq libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
du -sh .device
