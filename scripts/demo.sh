#!/usr/bin/env bash
# The main job on the embedded default: the engine on a scene the project generates itself.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
exec "$REPO/.venv/bin/rmbp" demo "$@"
