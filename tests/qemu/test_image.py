"""The SD image itself, inspected offline with independent tools
(unsquashfs, cpio, mtools, readelf, the MBR and ext4 superblock layouts)."""

import gzip
import os
import re
import struct
import subprocess

from conftest import IMAGES, partitions

IMAGE = IMAGES / "piflow-rpi3.img"
#: The Raspberry Pi userland's libraries the card's piflowd links (on the
#: emulated board: the fake libmmal and empty stand-ins under these names).
USERLAND = {"libmmal_core.so", "libmmal_util.so", "libmmal_vc_client.so", "libvcos.so", "libbcm_host.so"}
#: Where the dynamic loader and the C library are (Debian armhf), and the
#: userland (/usr/lib, as Buildroot installs it).
LIB_DIRS = ("lib/arm-linux-gnueabihf", "usr/lib")
LOADER = "/lib/arm-linux-gnueabihf/ld-linux-armhf.so.3"
#: The path piflowd names (a link to LOADER, as in Debian).
LOADER_LINK = "lib/ld-linux-armhf.so.3"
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
    # piflowd is dynamic (the camera's libraries are shared-only): its
    # loader is the one other executable file; with no shell nothing runs it.
    executables = sorted(path for mode, path in entries if mode[0] == "-" and "x" in mode)
    assert executables == [LOADER, "/sbin/piflowd"]
    paths = {path for _, path in entries}
    for mount_point in ("/proc", "/sys", "/dev", "/tmp", "/run", "/boot", "/data"):
        assert mount_point in paths, f"mount point {mount_point} missing"
    assert "/usr/share/piflow/data.ext4" in paths, "no data-partition template"


def elf_needed(path):
    out = subprocess.run(["readelf", "-d", str(path)], check=True, capture_output=True, text=True).stdout
    return re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", out)


def elf_interpreter(path):
    out = subprocess.run(["readelf", "-l", str(path)], check=True, capture_output=True, text=True).stdout
    found = re.search(r"Requesting program interpreter: ([^\]]+)\]", out)
    return found.group(1) if found else None


def check_libraries(root, binary):
    """The tree holds the loader `binary` names and exactly the shared
    libraries it needs, with theirs, among them the userland's five."""
    libs = {p.name: p for d in LIB_DIRS if (root / d).is_dir() for p in (root / d).glob("*.so*")}
    interpreter = elf_interpreter(binary)
    assert interpreter is not None, f"{binary} is not dynamic"
    assert os.path.realpath(root / interpreter.lstrip("/")) == os.path.realpath(root / LOADER.lstrip("/"))
    assert USERLAND <= set(elf_needed(binary)), elf_needed(binary)
    needed, todo = set(), list(elf_needed(binary))
    while todo:
        name = todo.pop()
        if name in needed:
            continue
        assert name in libs, f"{name}, needed by {binary.name}, is not in the image"
        needed.add(name)
        todo.extend(elf_needed(libs[name]))
    assert set(libs) == needed | {os.path.basename(LOADER)}, sorted(set(libs) ^ needed)


def test_root_holds_exactly_the_libraries_piflowd_needs(tmp_path):
    root = tmp_path / "root"
    start = partitions(IMAGE)[1][0]
    subprocess.run(["unsquashfs", "-o", str(start), "-d", str(root), "-no-progress", str(IMAGE)],
                   check=True, capture_output=True)
    check_libraries(root, root / "sbin" / "piflowd")


def test_initramfs_holds_exactly_the_libraries_its_piflowd_needs(tmp_path):
    root = tmp_path / "initramfs"
    root.mkdir()
    data = gzip.decompress((IMAGES / "initramfs.gz").read_bytes())
    subprocess.run(["cpio", "-id", "--quiet", "--no-absolute-filenames"], input=data, cwd=root, check=True)
    check_libraries(root, root / "init")


def test_initramfs_holds_only_piflowd_its_libraries_and_modules():
    data = gzip.decompress((IMAGES / "initramfs.gz").read_bytes())
    out = subprocess.run(["cpio", "-itv", "--quiet"], input=data, check=True,
                         capture_output=True).stdout.decode()
    executables = []
    for line in out.splitlines():
        fields = line.split()
        mode, path = fields[0], fields[-1] if fields[0][0] != "l" else fields[-3]
        if mode[0] == "-" and "x" in mode:
            executables.append(path)
        if mode[0] in "-l":
            assert path == "init" or path.startswith(("lib/modules/", "etc/piflow/")) or \
                path.startswith(LIB_DIRS) or path == LOADER_LINK, path
    assert sorted(executables) == ["init", LOADER.lstrip("/")]
