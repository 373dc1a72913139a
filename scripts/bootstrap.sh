#!/usr/bin/env bash
# Set up everything cellctl needs on a fresh Debian 12 machine: apt packages (when root and
# missing), a virtualenv in .venv, and the Python packages. Safe to run again; quick when done.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(libusb-1.0-0 gir1.2-aravis-0.8 libaravis-0.8-0 libgirepository1.0-dev libcairo2-dev
              pkg-config socat libopenni2-0 libopenni2-dev iproute2)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = "0" ]; then
    echo "bootstrap: installing apt packages: ${missing[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2 || true
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2
  else
    echo "bootstrap: missing apt packages (run as root to install): ${missing[*]}" >&2
  fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv" >&2
  "$PY" -m venv .venv
fi
stamp=.venv/.cellctl-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "bootstrap: pip install -e .[test,aravis,gentl,openni]" >&2
  .venv/bin/pip install -qq -e ".[test]" >&2
  # Optional device stacks: the project works without them (their tests skip with a reason).
  .venv/bin/pip install -qq -e ".[aravis]" >&2 || echo "bootstrap: PyGObject (Aravis) unavailable" >&2
  .venv/bin/pip install -qq -e ".[gentl]" >&2 || echo "bootstrap: harvesters/genicam unavailable" >&2
  .venv/bin/pip install -qq -e ".[openni]" >&2 || echo "bootstrap: openni unavailable" >&2
  touch "$stamp"
fi
