#!/usr/bin/env bash
# The viewer `perfcap view` writes into its pages: three.js bundled by esbuild (tools/viewer, npm), and the
# headless Chromium its tests open the pages in (Debian chromium, driven by Playwright from .venv).
# Idempotent: builds only when tools/viewer/dist/viewer.js is missing or older than its source.
set -euo pipefail
cd "$(dirname "$0")/../.."
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
need=()
command -v npm >/dev/null || need+=(nodejs npm)
[ -x /usr/bin/chromium ] || need+=(chromium)
if [ ${#need[@]} -gt 0 ]; then
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
cd tools/viewer
if [ ! -f dist/viewer.js ] || [ ! -f dist/video.js ] || [ src/viewer.js -nt dist/viewer.js ] || [ src/video.js -nt dist/video.js ] || [ package.json -nt dist/viewer.js ]; then
  [ -d node_modules/three ] || npm install --no-audit --no-fund --silent
  npm run build --silent >/dev/null
fi
