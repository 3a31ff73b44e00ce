#!/bin/sh
# Unpacks Debian's arm64 kernel (the version linux-image-arm64 depends on)
# into DIR and makes its modules.dep. Prints the kernel release.
#   fetch-kernel.sh DIR
set -eu

dir=${1:?usage: fetch-kernel.sh DIR}
package=$(apt-cache depends linux-image-arm64:arm64 | sed -n 's/^ *Depends: \(linux-image-[^:]*\).*/\1/p' | head -n 1)
[ -n "$package" ] || { echo "fetch-kernel: no linux-image-arm64 in the apt lists (dpkg --add-architecture arm64 && apt-get update)" >&2; exit 1; }
release=${package#linux-image-}

if [ ! -f "$dir/$release.done" ]; then
    rm -rf "$dir"
    mkdir -p "$dir/deb"
    (cd "$dir/deb" && apt-get download "$package:arm64" >&2)
    dpkg-deb -x "$dir"/deb/*.deb "$dir/root"
    depmod -b "$dir/root" "$release"
    touch "$dir/$release.done"
fi
echo "$release"
