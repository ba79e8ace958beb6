#!/usr/bin/env bash
# Idempotent setup for a fresh machine: Vulkan software renderer (when there is no GPU), a virtual
# environment with fvla_rl and its pinned dependencies, then a render check.
# Usage: bash scripts/setup.sh            (venv at .venv, override with FVLA_VENV=...)
# `source scripts/setup.sh` only defines the functions (tests call vulkan_plan).
log() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }

# --- 1. Vulkan: SAPIEN needs VK_KHR_external_semaphore_fd, which lavapipe has from Mesa 24.3 on.
# A GPU is detected by its device, not by ICD file names: Debian's own mesa-vulkan-drivers ships
# intel_icd/radeon_icd files on machines without any GPU.
gpu_device() {  # prints the GPU found; fails when there is none
  local dev_dir=${FVLA_DEV_DIR:-/dev} line t
  if command -v nvidia-smi >/dev/null 2>&1 && line=$(nvidia-smi -L 2>/dev/null | grep -m1 '^GPU '); then
    echo "$line"; return 0
  fi
  if compgen -G "$dev_dir/nvidia[0-9]*" >/dev/null; then
    echo "NVIDIA device $(compgen -G "$dev_dir/nvidia[0-9]*" | head -1)"; return 0
  fi
  if command -v vulkaninfo >/dev/null 2>&1; then
    t=$(vulkaninfo --summary 2>/dev/null | grep -m1 -oE 'PHYSICAL_DEVICE_TYPE_(DISCRETE|INTEGRATED|VIRTUAL)_GPU' || true)
    [ -n "$t" ] && { echo "Vulkan device of type $t"; return 0; }
  fi
  return 1
}
pkg_version() { dpkg-query -W -f='${Status} ${Version}' "$1" 2>/dev/null | sed -n 's/^install ok installed //p'; }
mesa_ok() {  # the decision is the installed version, whatever ICD files exist
  local v; v=$(pkg_version mesa-vulkan-drivers)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 24.3 && [ -n "$(pkg_version libvulkan1)" ]
}
vulkan_plan() {  # one line: "gpu: ...", "mesa-ok: VERSION" or "install: HAVE"
  local dev
  if dev=$(gpu_device); then echo "gpu: $dev"
  elif mesa_ok; then echo "mesa-ok: $(pkg_version mesa-vulkan-drivers)"
  else echo "install: $(pkg_version mesa-vulkan-drivers | grep . || echo none)"
  fi
}

install_mesa() {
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
  mesa_ok || { echo "ERROR: mesa-vulkan-drivers >= 24.3 is required for software rendering (have: $(pkg_version mesa-vulkan-drivers | grep . || echo none))." >&2; exit 1; }
  log "installed Mesa lavapipe $(pkg_version mesa-vulkan-drivers)"
}

main() {
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
VENV=${FVLA_VENV:-.venv}
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"

plan=$(vulkan_plan)
case "$plan" in
  gpu:*) log "GPU found (${plan#gpu: }); SAPIEN renders on it, no software renderer needed" ;;
  mesa-ok:*) log "Mesa lavapipe ${plan#mesa-ok: } already installed (>= 24.3)" ;;
  *) log "no GPU, and Mesa ${plan#install: } cannot render for SAPIEN (needs >= 24.3): installing it"; install_mesa ;;
esac
# ffmpeg is not needed: opencv-python-headless ships its own codecs (AV1: imageio-ffmpeg's binary).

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
}

if [[ "${BASH_SOURCE[0]}" == "$0" ]]; then main "$@"; fi
