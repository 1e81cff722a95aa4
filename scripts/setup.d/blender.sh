#!/usr/bin/env bash
# Blender as a Python module (PyPI bpy 5.0.1, Python 3.11), the real client the interchange tests open
# perfcap's files in (tests/anim/test_gltf.py). It lives in its own environment, .venv-blender: bpy pins
# numpy<2, which perfcap's own .venv (opencv, numpy 2) cannot share. Idempotent: nothing to do when the
# environment already imports bpy.
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=.venv-blender
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "import bpy" 2>/dev/null; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || python3.11 -m venv "$VENV" 2>/dev/null || python3 -m venv "$VENV"
"$VENV/bin/pip" install -q bpy==5.0.1
"$VENV/bin/python" -c "import bpy; print('Blender', bpy.app.version_string, 'ready in', '$VENV')"
