#!/usr/bin/env bash
# Every test: the Rust unit tests, then the Python suite (which also checks the stub against the
# built module and that the abi3 wheel installs into a fresh virtual environment).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"

echo "== cargo test (engine, no Python) =="
cargo test --release --lib

echo "== maturin build --release (the abi3 wheel) =="
rm -rf "$REPO/dist"
"$PY" -m maturin build --release --quiet -o "$REPO/dist" >/dev/null
RMBP_WHEEL="$(ls "$REPO"/dist/rmbp_rs-*-abi3-*.whl)"
export RMBP_WHEEL

echo "== pytest =="
exec "$PY" -m pytest -q "$@"
