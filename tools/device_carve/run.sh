#!/usr/bin/env bash
# Runs ON the GPU machine (device tool, carry=[".device"]; see prepare.sh): replays the recorded carve
# speed case on the GPU through moderngl/EGL and writes $OUT/carve_gpu.json, with the whole output in
# $OUT/log.txt (also when it fails).
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-bench}"
mkdir -p "$OUT"
exec > >(tee "$OUT/log.txt") 2>&1
set -e
nvidia-smi -L || true
# GL loaders: the image's own when it has them; else Debian's GLVND, unpacked aside (not over /)
if ! ldconfig -p | grep -q 'libEGL.so.1'; then
  mkdir -p /tmp/gl
  for f in .device/gl/*.deb; do dpkg -x "$f" /tmp/gl; done
  export LD_LIBRARY_PATH="/tmp/gl/usr/lib/x86_64-linux-gnu:${LD_LIBRARY_PATH:-}"
fi
for d in /usr/local/nvidia/lib64 /usr/local/nvidia/lib; do
  [ -d "$d" ] && export LD_LIBRARY_PATH="$d:${LD_LIBRARY_PATH:-}"
done
# the NVIDIA EGL vendor (GLVND): its file where the driver mount has one, else one written here
vendor=$(find /usr/local/nvidia /usr/share/glvnd /etc/glvnd -name '*nvidia*.json' -path '*egl_vendor.d*' 2>/dev/null | head -1 || true)
if [ -z "$vendor" ]; then
  vendor=/tmp/10_nvidia.json
  echo '{"file_format_version": "1.0.0", "ICD": {"library_path": "libEGL_nvidia.so.0"}}' > "$vendor"
fi
export __EGL_VENDOR_LIBRARY_FILENAMES="$vendor"
echo "EGL vendor: $vendor"; ls /usr/local/nvidia/lib* 2>/dev/null | grep -iE 'egl|glx' || true
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .device/whl/*.whl
export PYTHONPATH="/tmp/site:$PWD" PYTHONUNBUFFERED=1
python3 -m worker.bench_carve_gpu run --case .device/carve_case.npz --out "$OUT/carve_gpu.json" --repeats 3
