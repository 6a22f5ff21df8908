#!/usr/bin/env bash
# Create (or reuse) the project venv .venv with Python >= 3.12 and install the three distributions into it, editable:
# the timing (timing/: chunk_timing) both others depend on, the env (envs/: the distribution lerobot_env_intercept,
# package gym_intercept), then the policy plugin with its sim extra (the env) and the test tools.
# Idempotent: a second run with both pyproject.toml files unchanged only checks that the venv imports.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}

is_py312() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; }

find_python() {
  for cand in python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null 2>&1 && is_py312 "$(command -v "$cand")"; then
      command -v "$cand"; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.(1[2-9])(\.[0-9]+)?$' | sort -V); do
      local py; py="$(pyenv prefix "$v")/bin/python"
      if is_py312 "$py"; then echo "$py"; return 0; fi
    done
  fi
  return 1
}

stamp="$VENV/.tidal-install-stamp"
want="$(cat timing/pyproject.toml envs/pyproject.toml pyproject.toml | sha256sum | cut -d' ' -f1)"
if [ -x "$VENV/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] \
   && "$VENV/bin/python" -c 'import chunk_timing, gym_intercept, lerobot_env_intercept, lerobot_policy_tidal' 2>/dev/null; then
  echo "setup: reusing $VENV ($("$VENV/bin/python" --version))"
  exit 0
fi

if [ ! -x "$VENV/bin/python" ]; then
  PY=$(find_python) || { echo "setup: no Python >= 3.12 found on PATH or through pyenv; install one (e.g. 'pyenv install 3.12')" >&2; exit 1; }
  echo "setup: creating $VENV with $PY ($("$PY" --version))"
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"$VENV/bin/python" -m pip install --quiet -e ./timing
"$VENV/bin/python" -m pip install --quiet -e ./envs
"$VENV/bin/python" -m pip install --quiet -e '.[test,hf]'
echo "$want" > "$stamp"
echo "setup: done ($("$VENV/bin/python" -c 'import lerobot, torch, mujoco; print("lerobot", lerobot.__version__, "torch", torch.__version__, "mujoco", mujoco.__version__)'))"
