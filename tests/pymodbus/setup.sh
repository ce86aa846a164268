#!/usr/bin/env bash
# Creates (or reuses) a virtual environment with PyPI's pymodbus (pinned), an independent Modbus
# implementation the UR bridge is tested against, under target/ (so `cargo clean` removes it).
# Prints the environment's python last. tests/tests/integration/ur_standin.rs runs it when needed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
venv="$root/target/pymodbus-venv"
want="pymodbus==3.16.1"
if ! "$venv/bin/python" -c "import pymodbus, sys; sys.exit(pymodbus.__version__ != '${want#*==}')" 2>/dev/null; then
    python3 -m venv "$venv" >&2
    "$venv/bin/pip" install --quiet --disable-pip-version-check "$want" >&2
fi
echo "$venv/bin/python"
