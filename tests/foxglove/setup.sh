#!/usr/bin/env bash
# Installs (or reuses) Foxglove's own WebSocket client, @foxglove/ws-protocol, pinned by
# tests/foxglove/package-lock.json, under target/foxglove-client (so `cargo clean` removes it).
# Prints the folder last. Needs node and npm.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
dir="$root/target/foxglove-client"
mkdir -p "$dir"
if ! cmp -s "$here/package-lock.json" "$dir/package-lock.json" || [[ ! -d "$dir/node_modules/@foxglove/ws-protocol" ]]; then
    echo "setup.sh: installing @foxglove/ws-protocol into $dir" >&2
    cp "$here/package.json" "$here/package-lock.json" "$dir/"
    (cd "$dir" && npm ci --no-audit --no-fund --loglevel=error >&2)
fi
cp "$here/client.js" "$dir/client.js"
echo "$dir"
