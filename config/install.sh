#!/bin/sh
# Installs plyfollow on an edge PC, or stages it into a folder for packaging (config/make-deb.sh):
#
#   sudo config/install.sh                                    # onto this machine (/, /usr)
#   config/install.sh --destdir /tmp/stage                    # stage only, as any user
#   DESTDIR=/tmp/stage PREFIX=/usr/local config/install.sh --binary target/debug/plyfollow
#
# What goes where (PREFIX defaults to /usr, DESTDIR to /):
#   PREFIX/bin/plyfollow                         the binary (--binary, default target/release/plyfollow)
#   PREFIX/lib/systemd/system/plyfollow*.{service,target}  the units (config/systemd/)
#   PREFIX/share/plyfollow/models/NAME/          the model config/plyfollow.toml names
#   PREFIX/share/plyfollow/urscript/plyfollow_follower.script  the follower program for the controller
#   PREFIX/share/plyfollow/foxglove/plyfollow.json      the live view's Foxglove layout
#   PREFIX/share/doc/plyfollow/README.md         config/systemd/README.md
#   /etc/plyfollow/plyfollow.toml                config/plyfollow.toml, perception.model made absolute
#   /etc/plyfollow/zenoh/*.json5                 config/zenoh/*.json5, where the repository has them
#   /etc/plyfollow/certs/                        empty, for the cell's Zenoh TLS keys (0750, group plyfollow)
#
# Files under /etc are the integrator's: one that exists and differs is never overwritten; the
# new version goes beside it as FILE.new, and the script says so. The system user `plyfollow`
# (the units' User=) is created only when installing onto this machine's root, never into a
# DESTDIR (the package's postinst creates it there). Run from anywhere; paths are from the
# repository root.
set -eu

usage() {
    sed -n '2,7p' "$0" | sed 's/^# \{0,1\}//'
    echo "options: --binary PATH  --destdir DIR  --prefix DIR  (or DESTDIR=, PREFIX= in the environment)"
}

repo=$(cd "$(dirname "$0")/.." && pwd)
binary=$repo/target/release/plyfollow
destdir=${DESTDIR:-/}
prefix=${PREFIX:-/usr}
while [ $# -gt 0 ]; do
    case $1 in
        --binary) binary=$2; shift 2 ;;
        --binary=*) binary=${1#*=}; shift ;;
        --destdir) destdir=$2; shift 2 ;;
        --destdir=*) destdir=${1#*=}; shift ;;
        --prefix) prefix=$2; shift 2 ;;
        --prefix=*) prefix=${1#*=}; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown argument $1" >&2; usage >&2; exit 2 ;;
    esac
done

fail() { echo "install.sh: $*" >&2; exit 1; }
case $prefix in /*) ;; *) fail "--prefix must be absolute: $prefix" ;; esac
[ -f "$binary" ] && [ -x "$binary" ] || fail "no executable at $binary (build it: cargo build --release -p plyfollow-io --bin plyfollow, or give --binary PATH)"
# DESTDIR without its trailing slash, so "$root$prefix" never holds "//" ("/" itself becomes "").
root=${destdir%/}
real_root=no
[ -z "$root" ] && real_root=yes
if [ "$real_root" = yes ] && [ "$(id -u)" -ne 0 ]; then
    fail "installing onto / needs root (or stage into a folder: --destdir DIR)"
fi

# The model is the one config/plyfollow.toml names (../models/NAME): that file owns the choice.
model_name=$(sed -n 's|^model = "\.\./models/\([A-Za-z0-9._-]*\)".*$|\1|p' "$repo/config/plyfollow.toml")
[ -n "$model_name" ] && [ "$(printf '%s\n' "$model_name" | wc -l)" -eq 1 ] \
    || fail "config/plyfollow.toml: no single 'model = \"../models/NAME\"' line naming a shipped model"
[ -f "$repo/models/$model_name/model.toml" ] || fail "config/plyfollow.toml names models/$model_name, which has no model.toml"
share=$prefix/share/plyfollow
unitdir=$prefix/lib/systemd/system

# install_etc SRC DEST MODE: an /etc file that the integrator may have edited.
install_etc() {
    if [ -e "$2" ] && ! cmp -s "$1" "$2"; then
        install -m "$3" "$1" "$2.new"
        echo "install.sh: kept $2 (it differs from this version: the new one is $2.new)"
    else
        install -m "$3" "$1" "$2"
    fi
}

# The binary, and the units with the binary's path for this PREFIX.
install -d "$root$prefix/bin" "$root$unitdir"
install -m 0755 "$binary" "$root$prefix/bin/plyfollow"
for unit in "$repo"/config/systemd/plyfollow*.service "$repo"/config/systemd/plyfollow.target; do
    sed "s|/usr/bin/plyfollow |$prefix/bin/plyfollow |" "$unit" > "$root$unitdir/$(basename "$unit")"
    chmod 0644 "$root$unitdir/$(basename "$unit")"
done

# Read-only data: the model (copied whole: the card, the ONNX members and the evaluation that
# documents them), the URScript follower, the installation notes.
rm -rf "$root$share/models/$model_name"
install -d "$root$share/models" "$root$share/urscript" "$root$share/foxglove" "$root$prefix/share/doc/plyfollow"
cp -R "$repo/models/$model_name" "$root$share/models/$model_name"
chmod -R u=rwX,go=rX "$root$share/models/$model_name"
install -m 0644 "$repo/config/urscript/plyfollow_follower.script" "$root$share/urscript/"
install -m 0644 "$repo/config/foxglove/plyfollow.json" "$root$share/foxglove/"
install -m 0644 "$repo/config/systemd/README.md" "$root$prefix/share/doc/plyfollow/README.md"

# The configuration. perception.model in the repository is relative to the TOML file
# (../models/…); the installed file lives in /etc, so it names the installed model absolutely.
install -d -m 0755 "$root/etc/plyfollow" "$root/etc/plyfollow/zenoh"
tmp=$(mktemp)
trap 'rm -f "$tmp"' EXIT
sed "s|^model = \"[^\"]*\"\(.*\)$|model = \"$share/models/$model_name\"   # the installed model (install.sh)|" \
    "$repo/config/plyfollow.toml" > "$tmp"
[ "$(grep -c "^model = \"$share/models/$model_name\"" "$tmp")" -eq 1 ] \
    || fail "config/plyfollow.toml: no single 'model = \"…\"' line to point at the installed model"
install_etc "$tmp" "$root/etc/plyfollow/plyfollow.toml" 0644
for f in "$repo"/config/zenoh/*.json5; do
    [ -e "$f" ] || continue # no Zenoh configurations in this checkout: the integrator writes them
    install_etc "$f" "$root/etc/plyfollow/zenoh/$(basename "$f")" 0644
done
# The keys: readable by the nodes' group, nobody else (mode 0640 for the files put there).
install -d -m 0750 "$root/etc/plyfollow/certs"

if [ "$real_root" = yes ]; then
    if ! getent passwd plyfollow > /dev/null; then
        useradd --system --user-group --no-create-home --home-dir /nonexistent \
            --shell /usr/sbin/nologin --comment "plyfollow cell nodes" plyfollow
    fi
    chgrp plyfollow /etc/plyfollow/certs
    if [ -d /run/systemd/system ]; then
        systemctl daemon-reload
    fi
    echo "install.sh: installed; check the configuration with: $prefix/bin/plyfollow config check /etc/plyfollow/plyfollow.toml"
fi
