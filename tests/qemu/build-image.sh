#!/bin/sh
# Builds the emulated-board SD image, target/qemu/images/piflow-rpi3.img,
# with the production layout (boot vfat, squashfs root, ext4 data) from the
# cross-built piflowd, the board files and overlays, and Debian's arm64
# kernel (its drivers are modules, loaded by piflowd; the SD card and
# squashfs drivers by piflowd's first stage in a tiny initramfs).
#   build-image.sh PIFLOWD [DATASET_DIR]
# A dynamic piflowd (the card's, with the camera) gets the libraries it
# needs: the userland's from $USERLAND (default: the fake libmmal of
# `cross-build.sh card`) in /usr/lib, where Buildroot installs the real
# ones, and the C library from Debian's armhf packages in /lib.
set -eu

piflowd=${1:?usage: build-image.sh PIFLOWD [DATASET_DIR]}
dataset=${2:-}
repo=$(cd "$(dirname "$0")/../.." && pwd)
out=${QEMU_OUT:-$repo/target/qemu}
here="$repo/tests/qemu"
board="$repo/board/raspberrypi3"
USERLAND=${USERLAND:-$repo/target/cross-card/userland}
armhf="$out/armhf/root"

release=$("$here/fetch-kernel.sh" "$out/kernel")
kroot="$out/kernel/root"
images="$out/images"
rootfs="$out/rootfs"
initramfs="$out/initramfs"
rm -rf "$rootfs" "$initramfs" "$images"
mkdir -p "$images"

# copy_modules DEST NAME...: NAME and its dependencies, then modules.dep.
copy_modules() {
    dest=$1
    shift
    for name in "$@"; do
        modprobe -d "$kroot" -S "$release" --show-depends "$name" | while read -r kind path _; do
            [ "$kind" = insmod ] || continue
            rel=${path#"$kroot"/}
            mkdir -p "$dest/$(dirname "$rel")"
            cp "$path" "$dest/$rel"
        done
    done
    for index in modules.builtin modules.builtin.modinfo modules.order; do
        cp "$kroot/lib/modules/$release/$index" "$dest/lib/modules/$release/"
    done
    depmod -b "$dest" "$release"
}

# needed ELF: its DT_NEEDED entries, one a line.
needed() {
    readelf -d "$1" | sed -n 's/.*(NEEDED).*\[\(.*\)\]/\1/p'
}

# install_needed DEST BINARY: the loader BINARY names and the shared
# libraries it needs, with theirs; nothing for a static binary. Libraries
# are not executable (mode 0644); the loader is (the kernel executes it).
install_needed() {
    dest=$1
    interp=$(readelf -l "$2" | sed -n 's/.*Requesting program interpreter: \(.*\)\]$/\1/p')
    [ -n "$interp" ] || return 0
    "$here/fetch-armhf.sh" "$out/armhf"
    todo=$(needed "$2")
    seen=" "
    while [ -n "$todo" ]; do
        # shellcheck disable=SC2086
        set -- $todo
        name=$1
        shift
        todo="$*"
        case "$seen" in *" $name "*) continue ;; esac
        seen="$seen$name "
        if [ -f "$USERLAND/$name" ]; then
            src="$USERLAND/$name" dir=/usr/lib
        elif [ -f "$armhf/lib/arm-linux-gnueabihf/$name" ]; then
            src="$armhf/lib/arm-linux-gnueabihf/$name" dir=/lib/arm-linux-gnueabihf
        else
            echo "build-image: $name (needed by piflowd) is neither in $USERLAND nor in Debian's armhf C library" >&2
            exit 1
        fi
        install -D -m 0644 "$src" "$dest$dir/$name"
        todo="$todo $(needed "$src")"
    done
    loader=$(basename "$interp")
    install -D -m 0755 "$armhf/lib/arm-linux-gnueabihf/$loader" "$dest/lib/arm-linux-gnueabihf/$loader"
    [ "$interp" = "/lib/arm-linux-gnueabihf/$loader" ] || ln -sf "arm-linux-gnueabihf/$loader" "$dest$interp"
}

# toml_list FILE KEY: the strings of a one-line TOML array.
toml_list() {
    sed -n "s/^$2 *= *\[\(.*\)\].*/\1/p" "$1" | tr -d '",'
}

# The root file system.
mkdir -p "$rootfs"
cp -a "$repo/overlays/rootfs/." "$rootfs/"
install -D -m 0755 "$piflowd" "$rootfs/sbin/piflowd"
case "$(file -b "$piflowd")" in
    *ARM,*) arm-linux-gnueabihf-strip "$rootfs/sbin/piflowd" ;;
    *aarch64*) aarch64-linux-gnu-strip "$rootfs/sbin/piflowd" ;;
esac
install_needed "$rootfs" "$piflowd"
cp "$here/system.toml" "$rootfs/etc/piflow/system.toml"
# Besides the modules PID 1 loads at every boot, the image carries those it
# loads only when the kernel command line asks for them (modules-load=):
# vivid, the kernel's virtual V4L2 camera, for the V4L2 boot test.
on_demand_modules="vivid"
# shellcheck disable=SC2046
copy_modules "$rootfs" $(toml_list "$here/system.toml" modules) $on_demand_modules
if [ -n "$dataset" ]; then
    mkdir -p "$rootfs/usr/share/piflow"
    cp -r "$dataset" "$rootfs/usr/share/piflow/dataset"
fi
"$board/post-build.sh" "$rootfs" >/dev/null
mksquashfs "$rootfs" "$images/rootfs.squashfs" -noappend -all-root -comp xz -quiet >/dev/null

# The first stage: piflowd as /init plus the SD-card and squashfs drivers.
mkdir -p "$initramfs/etc/piflow" "$initramfs/dev" "$initramfs/proc" "$initramfs/sys" "$initramfs/newroot"
cp "$rootfs/sbin/piflowd" "$initramfs/init"
install_needed "$initramfs" "$piflowd"
cp "$here/stage1.toml" "$initramfs/etc/piflow/stage1.toml"
# shellcheck disable=SC2046
copy_modules "$initramfs" $(toml_list "$here/stage1.toml" modules)
mknod -m 600 "$initramfs/dev/console" c 5 1
(cd "$initramfs" && find . | LC_ALL=C sort | cpio -o -H newc --quiet -R 0:0) | gzip -9 > "$images/initramfs.gz"

# Kernel (gzip-compressed arm64 Image) and the device tree QEMU's raspi3b
# matches, with Bluetooth disabled as config.txt's dtoverlay=disable-bt does
# on the real board: the PL011 is then a plain tty, /dev/ttyAMA0.
cp "$kroot/boot/vmlinuz-$release" "$images/Image.gz"
dtb="$images/bcm2837-rpi-3-b.dtb"
cp "$kroot/usr/lib/linux-image-$release/broadcom/bcm2837-rpi-3-b.dtb" "$dtb"
fdtput -t s "$dtb" /soc/serial@7e201000/bluetooth status disabled

TARGET_DIR="$rootfs" CMDLINE="$here/cmdline.txt" PIFLOW_TOML="$here/piflow.toml" BOOT_EXTRA="$images/Image.gz $images/initramfs.gz" \
    "$board/post-image.sh" "$images" > "$out/post-image.log" 2>&1 || { cat "$out/post-image.log" >&2; exit 1; }

# QEMU wants an SD card whose size is a power of two.
img="$images/piflow-rpi3.img"
size=$(stat -c %s "$img")
card=1048576
while [ "$card" -lt "$size" ]; do card=$((card * 2)); done
truncate -s "$card" "$img"
echo "$img ($((card / 1048576)) MiB, kernel $release)"
