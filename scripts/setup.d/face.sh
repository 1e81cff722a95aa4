#!/usr/bin/env bash
# Face stage setup. Tracking, training and the tests need nothing beyond perfcap's own .venv (the
# franck labels ship in models/face/). The *labeller* (mediapipe 0.10.21, which pins numpy<2) lives in
# its own environment, .venv-labeller, made only on request:
#     PERFCAP_FACE_LABELLER=1 bash scripts/setup.d/face.sh
# Idempotent: does nothing when the environment already imports mediapipe.
set -euo pipefail
cd "$(dirname "$0")/../.."
[ "${PERFCAP_FACE_LABELLER:-0}" = "1" ] || exit 0
VENV=.venv-labeller
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "import mediapipe, cv2; mediapipe.solutions.face_mesh" 2>/dev/null; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || python3.11 -m venv "$VENV" 2>/dev/null || python3 -m venv "$VENV"
# mediapipe's declared deps pull jax, sounddevice, ...; face mesh needs only these (see shared field notes)
"$VENV/bin/pip" install -q --no-deps mediapipe==0.10.21
"$VENV/bin/pip" install -q absl-py attrs flatbuffers "numpy<2" "protobuf>=4.25.3,<5" opencv-contrib-python-headless matplotlib
"$VENV/bin/python" -c "import mediapipe; mediapipe.solutions.face_mesh" && echo "face labeller environment ready: $VENV"
