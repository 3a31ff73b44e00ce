#!/bin/sh
# Assembles the boot partition and writes piflow-rpi3.img with genimage.
#   post-image.sh BINARIES_DIR
# Environment (set by Buildroot, or by tests/qemu/build-image.sh):
#   TARGET_DIR  the root file system tree (for the data template)
#   BOOT_EXTRA  optional: more files for the boot partition (space-separated)
#   CMDLINE     optional: a cmdline.txt to use instead of the board's
#   PIFLOW_TOML optional: a piflow.toml to use instead of the board's
set -eu

binaries=${1:?usage: post-image.sh BINARIES_DIR}
board_dir=$(cd "$(dirname "$0")" && pwd)
target=${TARGET_DIR:?TARGET_DIR must name the root file system tree}

boot="$binaries/bootfs"
rm -rf "$boot"
mkdir -p "$boot"

# Firmware (Buildroot's rpi-firmware package), kernel and device trees.
if [ -d "$binaries/rpi-firmware" ]; then
    for f in bootcode.bin start_x.elf fixup_x.dat overlays; do
        cp -r "$binaries/rpi-firmware/$f" "$boot/"
    done
fi
for f in "$binaries"/zImage "$binaries"/Image "$binaries"/*.dtb ${BOOT_EXTRA:-}; do
    [ -e "$f" ] && cp "$f" "$boot/"
done
cp "$board_dir/config.txt" "$boot/"
cp "${PIFLOW_TOML:-$board_dir/piflow.toml}" "$boot/piflow.toml"
cp "${CMDLINE:-$board_dir/cmdline.txt}" "$boot/cmdline.txt"

cp "$target/usr/share/piflow/data.ext4" "$binaries/data.ext4"

files=$(cd "$boot" && for f in *; do printf '"bootfs/%s", ' "$f"; done | sed 's/, $//')
sed "s|@BOOT_FILES@|$files|" "$board_dir/genimage.cfg.in" > "$binaries/genimage.cfg"

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/root" "$tmp/work"
genimage --rootpath "$tmp/root" --tmppath "$tmp/work" \
    --inputpath "$binaries" --outputpath "$binaries" --config "$binaries/genimage.cfg"
echo "post-image: $binaries/piflow-rpi3.img"
