#!/usr/bin/env bash
# Depth preprocessing, ours (plyfollow-core, release) against the same steps in NumPy/OpenCV, in
# one run on the same frame. Installs numpy and opencv-python-headless into target/bench-venv.
# Usage: bench/preprocess-compare.sh [REPEATS]
set -euo pipefail
cd "$(dirname "$0")/.."
repeats="${1:-300}"
venv=target/bench-venv
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q numpy==2.* opencv-python-headless==4.*
fi
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
# The benchmark frame: a sloping surface 600-1400 mm with sprinkled dropouts (as core/benches).
"$venv/bin/python" - "$tmp/frame.u16" <<'PY'
import sys
import numpy as np
v, u = np.mgrid[0:512, 0:512].astype(np.uint32)
d = (600 + v * 3 // 2 + u // 4).astype(np.uint16)
d[(u * 7 + v * 13) % 29 == 0] = 0
d.astype("<u2").tofile(sys.argv[1])
PY
cargo build --release -q -p plyfollow-core --example preprocess_raw
./target/release/examples/preprocess_raw "$tmp/frame.u16" 512 512 "$tmp/rust.f32" "$repeats"
"$venv/bin/python" bench/preprocess_numpy.py "$tmp/frame.u16" 512 512 "$tmp/rust.f32" "$repeats"
