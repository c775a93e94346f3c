#!/usr/bin/env bash
# Set up everything vcrl needs on a fresh Debian 12 or 13 machine (run as root):
# the software Vulkan driver SAPIEN renders with, a venv at .venv, and the package.
# Idempotent: a second run only checks and returns.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
STAMP=.venv/.vcrl-setup-stamp

need_vulkan() {
  [ -f /usr/share/vulkan/icd.d/lvp_icd.json ] || return 0
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || echo 0)
  dpkg --compare-versions "$v" ge 24.3 && return 1 || return 0
}

apt_updated=""
apt_install() {
  export DEBIAN_FRONTEND=noninteractive
  [ -n "$apt_updated" ] || { apt-get update -qq; apt_updated=1; }
  apt-get install -y -qq "$@" >/dev/null
}

# A minimal Debian may lack Python's venv module (Debian 12: 3.11, Debian 13: 3.13).
if ! command -v python3 >/dev/null || ! python3 -c "import venv, ensurepip" 2>/dev/null; then
  echo "[setup] installing python3 and its venv module"
  apt_install python3 python3-venv python3-pip ca-certificates
fi

if need_vulkan; then
  echo "[setup] installing the software Vulkan driver (Mesa >= 24.3)"
  . /etc/os-release
  if [ "${VERSION_CODENAME:-}" = "bookworm" ]; then
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" > /etc/apt/sources.list.d/vcrl-backports.list
      apt_updated=""
    fi
    apt_install -t bookworm-backports mesa-vulkan-drivers libvulkan1
  else
    apt_install mesa-vulkan-drivers libvulkan1
  fi
fi

# The venv is rebuilt only when the dependency files change.
want=$(cat pyproject.toml requirements/constraints.txt | sha256sum | cut -c1-16)
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] && [ -x .venv/bin/vcrl ]; then
  exit 0
fi
# A first install peaks at about 8.2 GB on the disk holding the checkout (7.6 GB stay, torch's
# CUDA libraries most of it); pip's unpacked wheels go there too, not to a possibly small /tmp.
need_mb=9000
[ -x .venv/bin/python ] && need_mb=3000
free_mb=$(df -Pm . | awk 'NR==2 {print $4}')
if [ "${free_mb:-0}" -lt "$need_mb" ]; then
  echo "[setup] the disk holding $ROOT has $((free_mb / 1000)).$((free_mb % 1000 / 100)) GB free; installing needs about $((need_mb / 1000)) GB: free some space and run scripts/setup.sh again" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  "${PYTHON:-python3}" -m venv .venv
fi
mkdir -p .venv/.pip-tmp
export TMPDIR=$ROOT/.venv/.pip-tmp
echo "[setup] installing vcrl and its dependencies into .venv (first time: a few minutes)"
# pip's own noise stays out: local wheel folders it skips, setuptools' note on editable installs
pip_install() { .venv/bin/python -m pip install -q "$@" 2>&1 | grep -v -e "is ignored: it is neither" -e "^ *$" \
  -e "BuildBackendWarning" -e "^ *!!" -e "^ *\*\*\*" -e "Please be careful with folders" -e "name as your package" \
  -e "with strategy, WheelFile" || true; }
pip_install --upgrade pip
pip_install -c requirements/constraints.txt -e ".[test]"
.venv/bin/python -c "import vcrl, sapien, torch, stable_baselines3, lightning, rerun" \
  || { echo "[setup] the venv at .venv is incomplete; remove it and run scripts/setup.sh again" >&2; exit 1; }
rm -rf .venv/.pip-tmp
echo "$want" > "$STAMP"
echo "[setup] done: $ROOT/.venv"
