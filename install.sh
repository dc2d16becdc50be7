#!/usr/bin/env bash
# Sets up liverfsm on a fresh machine: the system library pyrealsense2 needs, the viewer's
# packages for the real-viewer test, a virtual
# environment in .venv, the CPU build of torch pinned for this machine, and the package
# (editable) with every layer's extra (`all`: vision, sim, hardware, eval), its test tools and
# Ray (the `cluster` extra, for `--executor ray`). Idempotent:
# a second run only checks and returns.
set -euo pipefail
cd "$(dirname "$0")"

PY=${PYTHON:-python3}
VENV=.venv
STAMP=$VENV/.liverfsm-install

# pyrealsense2 imports only with libusb-1.0 present.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "install: adding the system library libusb-1.0-0 (for pyrealsense2)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "install: warning: libusb-1.0-0 is missing and this is not root; 'import pyrealsense2' will fail" >&2
  fi
fi

# The real-viewer test (tests/recording) renders a recording in rerun's viewer on software
# Vulkan under a virtual X server: Xvfb, Mesa's lavapipe and the Vulkan loader.
viewer_missing=()
command -v Xvfb >/dev/null || viewer_missing+=(xvfb)
ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || viewer_missing+=(mesa-vulkan-drivers)
ldconfig -p 2>/dev/null | grep -q 'libvulkan.so.1' || viewer_missing+=(libvulkan1)
if [ ${#viewer_missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "install: adding ${viewer_missing[*]} (the real-viewer test)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${viewer_missing[@]}" >/dev/null
  else
    echo "install: note: ${viewer_missing[*]} missing and this is not root; the real-viewer test will skip" >&2
  fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"

want=$(cat pyproject.toml install.sh | sha256sum | cut -d' ' -f1)
if [ "$(cat "$STAMP" 2>/dev/null)" = "$want" ] && "$VENV/bin/python" -c "import liverfsm, torch" 2>/dev/null; then
  exit 0
fi
echo "install: installing into $VENV (torch CPU build, then liverfsm)"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip setuptools 2>&1 | grep -v "^WARNING: Location" || true
# torch 2.13.0 is the CPU build this machine provides; a looser pin pulls a multi-GB CUDA build.
"$VENV/bin/python" -m pip install -q --disable-pip-version-check "torch==2.13.0" 2>&1 | grep -v "^WARNING: Location" || true
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -e ".[all,test,cluster,xsim,peer]" 2>&1 | grep -v "^WARNING: Location" || true
"$VENV/bin/python" -c "import liverfsm, torch, pyrealsense2, rtde_control, SimpleITK, rerun, cv2, scipy, matplotlib, transitions, ray, pymust"
"$VENV/bin/rerun" analytics disable >/dev/null 2>&1 || true
echo "$want" > "$STAMP"
echo "install: done"
