#!/usr/bin/env bash
# Create .venv and install lidar_fg into it (with the dev extra when given --dev).
# Installs the system library libusb-1.0-0 with apt when Open3D cannot import without it.
# Safe to re-run: it reinstalls only when pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "lidar_fg needs Python >= 3.11; $PY is $("$PY" --version 2>&1)" >&2
  exit 1
fi

extra="" stamp=".venv/.installed"
if [ "${1:-}" = "--dev" ]; then extra="[dev]" stamp=".venv/.installed-dev"; fi

if [ ! -x .venv/bin/python ]; then
  echo "[bootstrap] creating .venv with $("$PY" --version)"
  "$PY" -m venv .venv
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "[bootstrap] installing lidar_fg$extra into .venv (first time: about a minute)"
  start=$(date +%s)
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".$extra"
  touch "$stamp"
  echo "[bootstrap] installed in $(( $(date +%s) - start )) s"
fi

if ! err=$(.venv/bin/python -c "import open3d" 2>&1); then
  if grep -q "libusb" <<<"$err"; then
    echo "[bootstrap] Open3D needs libusb-1.0-0; installing it with apt"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  fi
  .venv/bin/python -c "import open3d" || { echo "[bootstrap] Open3D still does not import" >&2; exit 1; }
fi
