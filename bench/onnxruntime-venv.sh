#!/usr/bin/env bash
# Makes (once) and names the Python environment with onnxruntime 1.32 and numpy that the
# tract-vs-onnxruntime scripts use: target/onnxruntime-venv (about 60 MB from PyPI). Prints its
# python's path. Usage: py=$(bench/onnxruntime-venv.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/onnxruntime-venv
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import onnxruntime, numpy' 2>/dev/null; then
    echo "installing onnxruntime 1.32 and numpy into $venv" >&2
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q onnxruntime==1.32.0 numpy >&2
fi
echo "$venv/bin/python"
