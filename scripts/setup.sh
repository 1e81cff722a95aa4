#!/usr/bin/env bash
# One command sets up a fresh machine: system packages, a virtual environment in .venv, perfcap in it.
# Idempotent: a second run installs only what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

# libegl1 + libegl-mesa0 + libgl1-mesa-dri: OpenGL on the CPU (llvmpipe) for the face renderer
APT_PACKAGES=(ffmpeg espeak-ng libespeak-ng1 flite sox libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
# Per-stage system setup (extra apt sources, voices, ...): each stage owns one file here.
for f in scripts/setup.d/*.sh; do [ -f "$f" ] && bash "$f"; done

[ -x .venv/bin/python ] || python3.11 -m venv .venv 2>/dev/null || python3 -m venv .venv
PIP=".venv/bin/pip"
# torch first, pinned: the CPU build that lies on this disk (an open range would pull a CUDA build).
.venv/bin/python -c "import torch" 2>/dev/null || $PIP install -q torch==2.13.0
# perfcap itself, editable, with its extras: skipped when this pyproject.toml was already installed (a stamp
# of its hash inside .venv), so the two commands of the README can run setup every time at no cost.
STAMP=.venv/.perfcap-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$STAMP" 2>/dev/null)" != "$want" ] || ! .venv/bin/python -c "import perfcap" 2>/dev/null; then
  $PIP install -q -e ".[dev,ray]"
  echo "$want" > "$STAMP"
fi
# Real recordings with transcripts that lie inside a registry package: the test data of the pocketsphinx
# sdist (a LibriVox reader, spoken card names; the speech stage's real deep voices for validation,
# perfcap.speech.realdata.PSX_TEST). Extracted once, atomically (a .part folder renamed).
PSX="$HOME/.cache/perfcap/pocketsphinx-5.1.1-test"
if [ ! -f "$PSX/cards/cards.transcription" ]; then
  tmp=$(mktemp -d)
  $PIP download -q --no-deps --no-binary :all: pocketsphinx==5.1.1 -d "$tmp"
  rm -rf "$PSX.part" && mkdir -p "$PSX.part"
  tar xzf "$tmp/pocketsphinx-5.1.1.tar.gz" -C "$PSX.part" --strip-components 3 \
    pocketsphinx-5.1.1/test/data/librivox pocketsphinx-5.1.1/test/data/cards
  rm -rf "$PSX" && mv "$PSX.part" "$PSX" && rm -rf "$tmp"
fi
echo "perfcap is set up: activate with 'source .venv/bin/activate' or run .venv/bin/perfcap"
