#!/usr/bin/env bash
# Build (once) a virtual environment for one Blender line's PyPI bpy module:
#   tools/blender_venv.sh 4.2.23      -> .venv-bpy-4.2.23 (prints its path last)
# bpy 4.2-5.0 run on Python 3.11 with requirements.txt's pins (numpy 1.26); bpy 5.1+ run on
# Python 3.13 with requirements-py313.txt (numpy 2). Versions known: auto3r_addon/compat.py.
set -euo pipefail
cd "$(dirname "$0")/.."
BPY="${1:?usage: tools/blender_venv.sh BPY_VERSION (e.g. 4.2.23, 4.5.17, 5.0.1, 5.3.1)}"
case "$BPY" in
  4.2.*|4.3.*|4.4.*|4.5.*|5.0.*) PYV=3.11; REQ=requirements.txt ;;
  5.*) PYV=3.13; REQ=requirements-py313.txt ;;
  *) echo "error: bpy $BPY is outside Blender 4.2 .. 5.3, which Auto3R supports" >&2; exit 2 ;;
esac
VENV=".venv-bpy-$BPY"
STAMP="$VENV/.installed"
if [ -f "$STAMP" ] && [ "$STAMP" -nt "$REQ" ]; then echo "$VENV"; exit 0; fi
PY=""
for cand in "python$PYV" "$(command -v pyenv >/dev/null 2>&1 && PYENV_VERSION="$(pyenv versions --bare | grep -E "^$PYV" | tail -1)" pyenv which "python$PYV" 2>/dev/null || true)"; do
  if [ -n "$cand" ] && "$cand" -c 'import sys' >/dev/null 2>&1; then PY="$cand"; break; fi
done
[ -n "$PY" ] || { echo "error: Python $PYV not found (bpy $BPY needs it): install it, e.g. pyenv install $PYV" >&2; exit 1; }
rm -rf "$VENV"
"$PY" -m venv "$VENV"
export PYTHONNOUSERSITE=1
"$VENV/bin/python" -m pip install -q --upgrade pip
grep -v '^bpy==' "$REQ" > "$VENV/requirements.txt"
"$VENV/bin/python" -m pip install -q -r "$VENV/requirements.txt" "bpy==$BPY" \
  pytest==9.2.0 iniconfig==2.3.1 pluggy==1.7.0 Pygments==2.21.0 piper_sdk==0.6.2 python-can==4.6.1 wrapt==1.17.3
"$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e . 2>/dev/null \
  || "$VENV/bin/python" -m pip install -q --no-deps -e .
touch "$STAMP"
echo "$VENV"
