#!/usr/bin/env bash
# Installs everything the pipeline and the tests need (idempotent): the system GL
# libraries pyrender renders with headless (EGL; Mesa's llvmpipe without a GPU), then
# the package and its Python dependencies into .venv.
set -euo pipefail
cd "$(dirname "$0")/.."

have_egl() { ldconfig -p | grep -q libEGL_mesa.so.0 && ldconfig -p | grep -q libEGL.so.1 && ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; }
if ! have_egl; then
  if command -v apt-get >/dev/null; then
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 >/dev/null
  else
    echo "install.sh: EGL/Mesa libraries missing (need libEGL.so.1, libEGL_mesa.so.0, swrast_dri.so); install them with your package manager" >&2
    exit 1
  fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev]"
