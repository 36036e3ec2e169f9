#!/usr/bin/env bash
# Set up a fresh machine for stdr: a Python 3.12 virtual environment in .venv with the package
# installed, and FFmpeg's shared libraries (torchcodec decodes LeRobot's videos with them).
# Re-running is a no-op when nothing changed (the install is stamped with pyproject.toml's hash).
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv
STAMP=$VENV/.stdr-installed
EXTRAS=${STDR_EXTRAS:-dev,maniskill,kitchen}

find_python312() {
  local candidates=(python3.12)
  if command -v pyenv >/dev/null 2>&1; then
    candidates+=("$(pyenv root)"/versions/3.12*/bin/python3.12)
  fi
  candidates+=(/usr/bin/python3.12 /usr/local/bin/python3.12 "$HOME"/.pyenv/versions/3.12*/bin/python3.12)
  for py in "${candidates[@]}"; do
    if "$py" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; then
      echo "$py"; return 0
    fi
  done
  return 1
}

ensure_ffmpeg() {
  if ldconfig -p 2>/dev/null | grep -q 'libavcodec\.so'; then return 0; fi
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing FFmpeg's shared libraries (apt-get install -y ffmpeg)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg >/dev/null \
      || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq ffmpeg >/dev/null; }
  else
    echo "setup: error: FFmpeg's shared libraries (libavcodec) are missing; torchcodec needs them to decode" >&2
    echo "       LeRobot videos. Install them as root: sudo apt-get install -y ffmpeg" >&2
    exit 1
  fi
}

# ManiSkill (SAPIEN) renders with Vulkan: without a GPU that is Mesa's lavapipe, and SAPIEN rejects
# Mesa < 25 (Debian 12 ships 22). Debian 12's backports have Mesa 25.
ensure_vulkan() {
  if ls /usr/share/vulkan/icd.d/nvidia*.json /etc/vulkan/icd.d/nvidia*.json >/dev/null 2>&1; then return 0; fi
  local mesa
  mesa=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed 's/^[0-9]*://; s/\..*//') || mesa=""
  if [ -n "$mesa" ] && [ "$mesa" -ge 25 ]; then return 0; fi
  local codename
  codename=$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-}")
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && [ "$codename" = bookworm ]; then
    echo "setup: installing Mesa >= 25 lavapipe from bookworm-backports (ManiSkill renders with Vulkan)"
    echo "deb http://deb.debian.org/debian bookworm-backports main" > /etc/apt/sources.list.d/stdr-backports.list
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers >/dev/null
  else
    echo "setup: warning: ManiSkill needs a Vulkan driver SAPIEN accepts (Mesa >= 25 lavapipe or a GPU's);" >&2
    echo "       found mesa-vulkan-drivers ${mesa:-none}. On Debian 12, as root:" >&2
    echo "       apt-get install -t bookworm-backports mesa-vulkan-drivers. ManiSkill tests skip until then." >&2
  fi
}

ensure_ffmpeg
case ",$EXTRAS," in *,maniskill,*) ensure_vulkan ;; esac

want="$(sha256sum pyproject.toml | cut -d' ' -f1) extras=$EXTRAS"
if [ -x "$VENV/bin/python" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ]; then
  exit 0  # already set up
fi

if [ ! -x "$VENV/bin/python" ]; then
  PY=$(find_python312) || {
    echo "setup: error: Python 3.12 not found (tried python3.12 on PATH and pyenv's versions)." >&2
    echo "       Install it (e.g. 'pyenv install 3.12') and re-run." >&2
    exit 1
  }
  echo "setup: creating $VENV with $PY"
  "$PY" -m venv "$VENV"
fi
free_mb=$(df -Pm . | awk 'NR==2 {print $4}')
if [ -n "$free_mb" ] && [ "$free_mb" -lt 9000 ]; then
  echo "setup: warning: ${free_mb} MB free here; the install needs about 8 GB (torch's CUDA build)" >&2
fi
echo "setup: installing stdr[$EXTRAS] into $VENV (first time: a few minutes, ~8 GB with torch)"
# --no-cache-dir: pip's wheel cache would hold a second copy of torch's CUDA build (several GB), and
# a CI disk that runs out mid-install fails the whole run.
"$VENV/bin/python" -m pip install -q --no-cache-dir --upgrade pip
"$VENV/bin/python" -m pip install -q --no-cache-dir -e ".[$EXTRAS]"
echo "$want" > "$STAMP"
echo "setup: done"
