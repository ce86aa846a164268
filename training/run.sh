#!/usr/bin/env bash
# `python -m plyfollow_train "$@"` in the training venv (set up first by setup.sh), from anywhere.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
python="$("$here/setup.sh")"
export PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}"
exec "$python" -m plyfollow_train "$@"
