#!/usr/bin/env bash
# The Khronos glTF validator (npm gltf-validator), which the tests run on every glTF perfcap writes
# (tests/anim/test_gltf.py). Node and npm from Debian where missing; the package into tools/gltf/.
# Idempotent: nothing to do when tools/gltf/node_modules holds the validator.
set -euo pipefail
cd "$(dirname "$0")/../.."
[ -f tools/gltf/node_modules/gltf-validator/package.json ] && exit 0
if ! command -v npm >/dev/null; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends nodejs npm >/dev/null
fi
(cd tools/gltf && npm install --no-audit --no-fund --silent)
