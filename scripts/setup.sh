#!/usr/bin/env bash
# Set-up shared by the README's two commands (scripts/demo.sh, scripts/test.sh): everything a
# fresh machine of this kind (Debian, rustup, CPython >= 3.11) needs, idempotent, fast on reuse.
#   - Debian packages Open3D's wheel needs at import time (libusb, libGL, libgomp);
#   - a virtual environment at .venv with the Python tools and libraries;
#   - rmbp_rs itself, installed into .venv the way users install it (`pip install .`).
# Sourced, not executed: it leaves REPO and PY set for the caller.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
PY="$REPO/.venv/bin/python"
export CARGO_TARGET_DIR="$REPO/target"
export PIP_DISABLE_PIP_VERSION_CHECK=1

say() { printf '[setup] %s\n' "$*" >&2; }

missing=()
for package in libusb-1.0-0 libgl1 libgomp1; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "ok installed" || missing+=("$package")
done
if [ ${#missing[@]} -gt 0 ]; then
    say "installing Debian packages: ${missing[*]}"
    sudo_cmd=()
    [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
    "${sudo_cmd[@]}" apt-get update -qq
    DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq "${missing[@]}" >/dev/null
fi

command -v cargo >/dev/null || { say "cargo not found: install Rust with rustup first"; exit 1; }

if [ ! -x "$PY" ]; then
    say "creating .venv"
    python3 -m venv .venv
fi
# Pinned lower bounds only; pip's cache keeps reinstalls cheap.
stamp=".venv/.rmbp-requirements"
# The harness's peers (kiss-matcher, ray) are installed too: `rmbp bench` runs every peer that
# installs, and the test suite checks the Ray backend against the process pool. torch (MVDesc;
# PyPI's build is the CUDA one, about 3 GB, and runs on the CPU) and Pillow (reading RGB-D frames).
requirements="numpy>=2 pytest>=8 mypy>=1.10 maturin>=1.7,<2 faiss-cpu>=1.8 open3d-cpu>=0.18 matplotlib>=3.7 kiss-matcher>=1.0 ray>=2.9 hypothesis>=6 torch>=2 pillow>=10"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$requirements" ]; then
    say "installing Python packages into .venv"
    "$PY" -m pip install -q --upgrade pip
    # shellcheck disable=SC2086
    "$PY" -m pip install -q $requirements
    echo "$requirements" > "$stamp"
fi

say "building and installing rmbp_rs into .venv (pip install .)"
"$PY" -m pip install -q --no-deps --force-reinstall --no-build-isolation .
