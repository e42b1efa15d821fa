#!/usr/bin/env bash
# One-time (idempotent) set-up on Debian as root: system packages, a virtual environment,
# the pinned Python requirements and hvc itself. Quick when everything is already there.
set -euo pipefail
cd "$(dirname "$0")"

# Mesa EGL/GL/OSMesa for MuJoCo rendering; libusb for open3d's import; Vulkan for open3d's
# offscreen rendering; chromium for the dashboard's browser tests.
APT_PACKAGES="libegl1 libgl1-mesa-dri libegl-mesa0 libgl1 libosmesa6 libglib2.0-0 libusb-1.0-0 mesa-vulkan-drivers libvulkan1 chromium"
missing=""
for p in $APT_PACKAGES; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  echo "setup: apt-get install$missing"
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.hvc-setup
want="$(cat requirements.txt pyproject.toml | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: pip install -r requirements.txt"
  .venv/bin/python -m pip install -q --no-cache-dir --upgrade pip
  .venv/bin/python -m pip install -q --no-cache-dir -r requirements.txt
  # rliable 1.2 pins arch < 8, which does not import beside pandas 3; hvc uses its metrics and
  # stratified bootstrap on arch 8 (analyses/comparison.py), so it is installed without its pins
  .venv/bin/python -m pip install -q --no-cache-dir --no-deps rliable==1.2.0
  .venv/bin/python -m pip install -q --no-cache-dir --no-deps -e .
  echo "$want" > "$stamp"
fi
