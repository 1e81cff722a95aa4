#!/usr/bin/env bash
# The main job on the built-in defaults, on a fresh machine or an old one: sets up whatever is missing
# first (scripts/setup.sh, idempotent), then solves the built-in take (no ../shared needed).
#     bash scripts/demo.sh [OUT_FOLDER]      (default out/demo)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh >&2
exec .venv/bin/perfcap body demo -o "${1:-out/demo}"
