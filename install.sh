#!/usr/bin/env bash
# Set up mi-lego on a fresh Debian machine: the system libLLVM that Dr.Jit's llvm backend
# needs (>= 15; Debian 12's own 14/15 fail, 19 works), a Python 3.11 venv in .venv, the package.
set -euo pipefail
cd "$(dirname "$0")"

SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
if ! ldconfig -p 2>/dev/null | grep -q 'libLLVM.so.19'; then
  echo "[install] installing libllvm19 (Dr.Jit's LLVM backend)"
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq libllvm19
fi

PY=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
  echo "[install] creating .venv with $PY"
  "$PY" -m venv .venv
fi
echo "[install] installing mi-lego and its dependencies into .venv"
.venv/bin/pip install -q --disable-pip-version-check -c constraints.txt -e '.[test,clip,dlib]' 2>&1 | grep -v '^WARNING: Location' || true
.venv/bin/python -c "import mi_lego, torch, mitsuba, drjit; print('[install] ok: mi-lego', mi_lego.__version__, '| torch', torch.__version__, '| mitsuba', mitsuba.__version__)"
