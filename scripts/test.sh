#!/usr/bin/env bash
# The tests, on a fresh machine or an old one: sets up whatever is missing first (scripts/setup.sh,
# idempotent), then runs the whole suite. CI (.ci/run) calls exactly this. Extra arguments go to pytest.
#     bash scripts/test.sh [PYTEST_ARGS...]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh >&2
exec .venv/bin/python -m pytest -q "$@"
