#!/usr/bin/env bash
# Tools the export / viewer tests need (tests/export skips what is missing, saying why):
#   - the Khronos glTF-Validator: npm package gltf-validator in tools/gltf/node_modules (git-ignored),
#   - a headless browser for the viewer test: Debian's chromium (driven by Python playwright).
# Idempotent; apt-get only when something is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
need=()
command -v node >/dev/null && command -v npm >/dev/null || need+=(nodejs npm)
command -v chromium >/dev/null || command -v chromium-browser >/dev/null || need+=(chromium)
if [ "${#need[@]}" -gt 0 ]; then
  echo "[web-tools] apt-get install ${need[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"
fi
if [ ! -d tools/gltf/node_modules/gltf-validator ]; then
  echo "[web-tools] npm ci (gltf-validator) in tools/gltf"
  npm ci --omit=dev --no-audit --no-fund --prefix tools/gltf >/dev/null
fi
echo "[web-tools] ok: node $(node --version), $(chromium --version 2>/dev/null || chromium-browser --version), gltf-validator $(node -p "require('./tools/gltf/node_modules/gltf-validator/package.json').version")"
