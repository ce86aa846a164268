#!/usr/bin/env bash
# Creates (or reuses) a virtual environment with the independent implementations the tests use
# (tests/python/requirements.txt: PyPI's eclipse-zenoh, rosbags, mcap), under target/ (so
# `cargo clean` removes it). Prints its python path last.
#
#   PLYFOLLOW_ZENOH_VENV   where it lives (default target/zenoh-python-venv)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
venv="${PLYFOLLOW_ZENOH_VENV:-$root/target/zenoh-python-venv}"
req="$root/tests/python/requirements.txt"
stamp="$venv/.requirements"
if [[ -x "$venv/bin/python" ]] && cmp -s "$req" "$stamp"; then
    echo "setup.sh: $venv has tests/python/requirements.txt" >&2
else
    echo "setup.sh: installing tests/python/requirements.txt into $venv (about a minute)" >&2
    python3 -m venv "$venv"
    "$venv/bin/python" -m pip install --disable-pip-version-check -q -r "$req" >&2
    cp "$req" "$stamp"
fi
echo "$venv/bin/python"
