"""The SD image itself, inspected offline with independent tools
(unsquashfs, cpio, mtools, the MBR and ext4 superblock layouts)."""

import gzip
import os
import struct
import subprocess

from conftest import IMAGES, partitions

IMAGE = IMAGES / "piflow-rpi3.img"
SHELLS = {"sh", "ash", "bash", "dash", "busybox", "getty", "agetty", "login", "su", "sulogin", "init"}


def squashfs_listing():
    start = partitions(IMAGE)[1][0]
    out = subprocess.run(["unsquashfs", "-o", str(start), "-lls", str(IMAGE)],
                         check=True, capture_output=True, text=True).stdout
    entries = []
    for line in out.splitlines():
        fields = line.split()
        if len(fields) >= 6 and fields[5].startswith("squashfs-root"):
            entries.append((fields[0], fields[5][len("squashfs-root"):] or "/"))
    return entries


def test_partition_layout_is_boot_vfat_root_squashfs_data_ext4():
    parts = partitions(IMAGE)
    assert [kind for _, _, kind in parts] == [0x0C, 0x83, 0x83]
    with open(IMAGE, "rb") as f:
        f.seek(parts[1][0])
        assert f.read(4) == b"hsqs", "partition 2 is not squashfs"
        f.seek(parts[2][0] + 1024 + 56)
        assert struct.unpack("<H", f.read(2))[0] == 0xEF53, "partition 3 is not ext2/3/4"
    size = os.path.getsize(IMAGE)
    assert size & (size - 1) == 0, "QEMU needs a power-of-two SD card"


def test_boot_partition_holds_the_user_files():
    start = partitions(IMAGE)[0][0]
    out = subprocess.run(["mdir", "-b", "-i", f"{IMAGE}@@{start}", "::"], check=True,
                         capture_output=True, text=True,
                         env={**os.environ, "MTOOLS_SKIP_CHECK": "1"}).stdout
    names = {line.rsplit("/", 1)[-1].lower() for line in out.split()}
    for expected in ("config.txt", "cmdline.txt", "piflow.toml", "bcm2837-rpi-3-b.dtb"):
        assert expected in names, f"{expected} missing from the boot partition: {sorted(names)}"


def test_root_has_no_shell_and_piflowd_is_the_only_program():
    entries = squashfs_listing()
    names = {path.rsplit("/", 1)[-1] for _, path in entries}
    assert not names & SHELLS, f"shell-like programs in the root: {names & SHELLS}"
    executables = sorted(path for mode, path in entries if mode[0] == "-" and "x" in mode)
    assert executables == ["/sbin/piflowd"]
    paths = {path for _, path in entries}
    for mount_point in ("/proc", "/sys", "/dev", "/tmp", "/run", "/boot", "/data"):
        assert mount_point in paths, f"mount point {mount_point} missing"
    assert "/usr/share/piflow/data.ext4" in paths, "no data-partition template"


def test_initramfs_holds_only_piflowd_and_modules():
    data = gzip.decompress((IMAGES / "initramfs.gz").read_bytes())
    out = subprocess.run(["cpio", "-itv", "--quiet"], input=data, check=True,
                         capture_output=True).stdout.decode()
    executables = []
    for line in out.splitlines():
        fields = line.split()
        mode, path = fields[0], fields[-1]
        if mode[0] == "-" and "x" in mode:
            executables.append(path)
        if mode[0] == "-":
            assert path == "init" or path.startswith(("lib/modules/", "etc/piflow/")), path
    assert executables == ["init"]
