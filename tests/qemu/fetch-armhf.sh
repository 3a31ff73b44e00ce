#!/bin/sh
# Unpacks what a dynamic armv7 (armhf) binary needs at run time, the C
# library with its loader and libgcc_s, from Debian's armhf packages (the
# versions the apt lists name) into DIR/root.
#   fetch-armhf.sh DIR
set -eu

dir=${1:?usage: fetch-armhf.sh DIR}
packages="libc6:armhf libgcc-s1:armhf"
versions=$(for p in $packages; do apt-cache policy "$p" | sed -n 's/^ *Candidate: //p'; done | tr '\n' ' ')
case "$versions" in
    *"(none)"* | " " | "") echo "fetch-armhf: $packages not in the apt lists (dpkg --add-architecture armhf && apt-get update)" >&2; exit 1 ;;
esac
stamp="$dir/$(echo "$versions" | tr ' :' '_-').done"

if [ ! -f "$stamp" ]; then
    rm -rf "$dir"
    mkdir -p "$dir/deb"
    # shellcheck disable=SC2086
    (cd "$dir/deb" && apt-get download $packages >&2)
    for deb in "$dir"/deb/*.deb; do
        dpkg-deb -x "$deb" "$dir/root"
    done
    touch "$stamp"
fi
