#!/usr/bin/env bash
# Creates (or reuses) the training virtual environment outside the repository and installs
# requirements.txt into it. Idempotent: a hash of requirements.txt is kept in the venv, and
# nothing is installed when it matches. Prints the venv's python path last.
#
#   PLYFOLLOW_TRAINING_VENV   where the venv lives (default ~/.cache/plyfollow/training-venv)
#   PYTHON                    the interpreter to build it from (default python3; needs >= 3.10)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${PLYFOLLOW_TRAINING_VENV:-$HOME/.cache/plyfollow/training-venv}"
python="${PYTHON:-python3}"
req="$here/requirements.txt"
stamp="$venv/.plyfollow-requirements.sha256"

want="$(sha256sum "$req" | cut -d' ' -f1)"
if [[ -x "$venv/bin/python" && -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
    echo "setup.sh: $venv is up to date with requirements.txt" >&2
    echo "$venv/bin/python"
    exit 0
fi

if ! "$python" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)'; then
    echo "setup.sh: $python is $("$python" --version 2>&1); Python >= 3.10 is needed" >&2
    exit 1
fi
if [[ ! -x "$venv/bin/python" ]]; then
    echo "setup.sh: creating $venv" >&2
    mkdir -p "$(dirname "$venv")"
    "$python" -m venv "$venv"
fi
echo "setup.sh: installing requirements.txt into $venv (torch with CUDA wheels: ~5.6 GB, a few minutes)" >&2
start=$(date +%s)
"$venv/bin/python" -m pip install --disable-pip-version-check -q --upgrade pip >&2
"$venv/bin/python" -m pip install --disable-pip-version-check -q -r "$req" >&2
echo "$want" > "$stamp"
echo "setup.sh: installed in $(( $(date +%s) - start )) s; $(du -sh "$venv" | cut -f1) in $venv" >&2
echo "$venv/bin/python"
