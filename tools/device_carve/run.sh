#!/usr/bin/env bash
# Runs ON the GPU machine (device tool, carry=[".device"]; see prepare.sh): replays the recorded carve
# speed case on the GPU through moderngl/EGL and writes $OUT/carve_gpu.json.
set -euo pipefail
for f in .device/gl/*.deb; do dpkg -x "$f" /; done
ldconfig
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .device/whl/*.whl
export PYTHONPATH="/tmp/site:$PWD" PYTHONUNBUFFERED=1
vendor=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
[ -f "$vendor" ] && export __EGL_VENDOR_LIBRARY_FILENAMES="$vendor"
nvidia-smi -L || true
python3 -m worker.bench_carve_gpu run --case .device/carve_case.npz --out "${OUT:-bench}/carve_gpu.json" --repeats 3
