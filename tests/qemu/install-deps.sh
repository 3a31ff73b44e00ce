#!/bin/sh
# Installs the Debian packages that the cross builds and the emulated-board
# image need, and adds the armhf and arm64 architectures to apt, whose lists
# fetch-kernel.sh and fetch-armhf.sh download the board's kernel and C
# library from. Idempotent: does nothing when everything is already present.
#   tests/qemu/install-deps.sh cross   # cross Rust + linkers
#   tests/qemu/install-deps.sh image   # cross + genimage, filesystems, kmod
#   tests/qemu/install-deps.sh qemu    # image + qemu-system-arm
#   tests/qemu/install-deps.sh host    # what the host tool needs (plot fonts)
set -eu

what=${1:-qemu}

cross_pkgs="rustc-web libstd-rust-web-dev:armhf libstd-rust-web-dev:arm64 \
gcc-arm-linux-gnueabihf gcc-aarch64-linux-gnu libc6-dev-armhf-cross libc6-dev-arm64-cross file binutils"
image_pkgs="genimage mtools dosfstools squashfs-tools e2fsprogs kmod cpio device-tree-compiler binutils"
qemu_pkgs="qemu-system-arm"
host_pkgs="fonts-dejavu-core"

case "$what" in
    cross) pkgs="$cross_pkgs" ;;
    image) pkgs="$cross_pkgs $image_pkgs" ;;
    qemu) pkgs="$cross_pkgs $image_pkgs $qemu_pkgs" ;;
    host) pkgs="$host_pkgs" ;;
    *) echo "usage: $0 cross|image|qemu|host" >&2; exit 2 ;;
esac

missing=""
for p in $pkgs; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed'; then
        missing="$missing $p"
    fi
done
[ -z "$missing" ] && exit 0

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO=sudo
for arch in armhf arm64; do
    if ! dpkg --print-foreign-architectures | grep -qx "$arch"; then
        $SUDO dpkg --add-architecture "$arch"
    fi
done
echo "installing:$missing"
$SUDO apt-get update -q
# shellcheck disable=SC2086
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends $missing
