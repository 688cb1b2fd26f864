#!/usr/bin/env bash
# Builds a side virtual environment with LeRobot (and its dataset extra), used only to make the golden LeRobot fixtures
# under tests/artifacts/lerobot/ (tools/make_lerobot_fixtures.py). LeRobot is never a runtime or
# test dependency of Rewind: it needs Python >= 3.12 and its own torch, so it lives apart from .venv.
#
#   tools/lerobot_env.sh                 # creates .lerobot-venv
#   .lerobot-venv/bin/python tools/make_lerobot_fixtures.py --out tests/artifacts/lerobot
#
# LEROBOT_PYTHON picks the interpreter (default: pyenv's 3.12.1), LEROBOT_VENV the folder.
set -euo pipefail
cd "$(dirname "$0")/.."
LEROBOT_PIN="${LEROBOT_PIN:-lerobot[dataset]==0.6.1}"
VENV="${LEROBOT_VENV:-.lerobot-venv}"
PY="${LEROBOT_PYTHON:-}"
if [ -z "$PY" ]; then
  for cand in "$HOME/.pyenv/versions/3.12.1/bin/python" python3.13 python3.12; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 12))'; then
      PY="$cand"; break
    fi
  done
fi
if [ -z "$PY" ]; then
  echo "lerobot_env.sh: LeRobot needs Python >= 3.12; set LEROBOT_PYTHON to one" >&2
  exit 1
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "$LEROBOT_PIN"
"$VENV/bin/python" -c "import lerobot, torch; print('lerobot', lerobot.__version__, 'torch', torch.__version__)"
