#!/usr/bin/env bash
# Idempotent setup for a fresh machine: Vulkan software renderer (when no GPU driver),
# a virtual environment with fvla_rl and its pinned dependencies, then a render check.
# Usage: bash scripts/setup.sh            (venv at .venv, override with FVLA_VENV=...)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${FVLA_VENV:-.venv}
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
log() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"

# --- 1. Vulkan: SAPIEN needs VK_KHR_external_semaphore_fd, which lavapipe has from Mesa 24.3 on.
have_gpu_vulkan() { ls /usr/share/vulkan/icd.d/ 2>/dev/null | grep -qiE 'nvidia|radeon|intel' ; }
mesa_ok() {
  local v; v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 24.3
}
if have_gpu_vulkan; then
  log "GPU Vulkan driver present; skipping software renderer"
elif mesa_ok && dpkg -s libvulkan1 >/dev/null 2>&1; then
  log "Mesa lavapipe $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers) already installed"
else
  if [ -r /etc/os-release ] && grep -q 'VERSION_CODENAME=bookworm' /etc/os-release; then
    src=/etc/apt/sources.list.d/fvla-bookworm-backports.sources
    if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
      log "adding Debian bookworm-backports (Mesa >= 24.3 for lavapipe)"
      uri=$(grep -hm1 '^URIs:' /etc/apt/sources.list.d/debian.sources 2>/dev/null | awk '{print $2}')
      $SUDO tee "$src" >/dev/null <<SRC
Types: deb
URIs: ${uri:-http://deb.debian.org/debian}
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
    fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports \
      mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  mesa_ok || { echo "ERROR: mesa-vulkan-drivers >= 24.3 is required for software rendering (have: $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || echo none))." >&2; exit 1; }
  log "installed Mesa lavapipe $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)"
fi
# ffmpeg is not needed: opencv-python-headless ships its own codecs.

# --- 2. Python environment
if [ ! -x "$VENV/bin/python" ]; then
  log "creating virtual environment $VENV"
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
# torch first and alone: 2.13.0 is the CPU build on this machine's disk; letting another package pull
# an unpinned torch would take a multi-GB CUDA build.
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[test]"
log "python packages installed"

# --- 3. Check: ManiSkill builds a two-camera env and renders both views.
"$VENV/bin/python" -m fvla_rl.envs.check
log "done. Activate with: source $VENV/bin/activate"
