#!/usr/bin/env bash
# Sets up the venv (setup.sh) and runs the training package's tests. Extra arguments go to pytest.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
python="$("$here/setup.sh")"
cd "$here"
OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" exec "$python" -m pytest -q -p no:cacheprovider tests "$@"
