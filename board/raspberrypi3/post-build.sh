#!/bin/sh
# Finishes the root file system before it is packed into squashfs.
#   post-build.sh TARGET_DIR
# Used by Buildroot (BR2_ROOTFS_POST_BUILD_SCRIPT) and by the emulated-board
# image (tests/qemu/build-image.sh). Needs mkfs.ext4 (e2fsprogs).
set -eu

target=${1:?usage: post-build.sh TARGET_DIR}
data_size=${PIFLOW_DATA_SIZE:-32M}

# Mount points: the root is read-only, so they must exist in the image.
for dir in proc sys dev tmp run boot data; do
    mkdir -p "$target/$dir"
done

# No shell and no login on the image: piflowd is the only program.
rm -f "$target/bin/sh" "$target/bin/bash" "$target/bin/busybox"
rm -f "$target/etc/inittab"

# The pristine data file system: written to the data partition by genimage
# and, by piflowd, whenever that partition is blank or unreadable.
# squashfs stores this mostly-empty image in a few kilobytes.
mkdir -p "$target/usr/share/piflow"
template="$target/usr/share/piflow/data.ext4"
rm -f "$template"
mkfs.ext4 -q -F -L piflow-data -E lazy_itable_init=1,lazy_journal_init=1,root_owner=0:0 \
    -U clear "$template" "$data_size"
