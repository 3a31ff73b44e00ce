"""The emulated Raspberry Pi 3 (QEMU raspi3b) with the piflow SD image.

The MAVLink UART (PL011, /dev/ttyAMA0 on the board) is a TCP socket the
tests read with pymavlink; the kernel console (mini UART) goes to a file.
Killing QEMU is a power cut: the SD image keeps whatever was written.
"""

import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import time
import tomllib
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
IMAGES = Path(os.environ.get("PIFLOW_QEMU_IMAGES", REPO / "target" / "qemu" / "images"))
CMDLINE = (REPO / "tests" / "qemu" / "cmdline.txt").read_text().strip()
#: The emulated image's system.toml: its watchdog (the softdog) and the
#: watchdog test's fault file, which the tests put on the boot partition.
WATCHDOG = tomllib.loads((REPO / "tests" / "qemu" / "system.toml").read_text())["watchdog"]
WATCHDOG_TIMEOUT_S = WATCHDOG["timeout_s"]
HANG_FILE = Path(WATCHDOG["test_hang_file"]).name

#: Wall-clock limit for one boot to reach the daemon (2 shared cores).
BOOT_TIMEOUT = float(os.environ.get("PIFLOW_BOOT_TIMEOUT", "120"))


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def partitions(image):
    """(start_byte, size_bytes, type) of the MBR's primary partitions."""
    with open(image, "rb") as f:
        mbr = f.read(512)
    assert mbr[510:512] == b"\x55\xaa", "no MBR signature"
    parts = []
    for i in range(4):
        entry = mbr[446 + 16 * i : 446 + 16 * (i + 1)]
        kind = entry[4]
        start, sectors = struct.unpack("<II", entry[8:16])
        if kind:
            parts.append((start * 512, sectors * 512, kind))
    return parts


class Board:
    """One SD card (a private copy of the built image) and the QEMU that boots it."""

    def __init__(self, workdir):
        self.workdir = Path(workdir)
        self.sd = self.workdir / "sd.img"
        shutil.copyfile(IMAGES / "piflow-rpi3.img", self.sd)
        self.qemu = None
        self.mav = None
        self.boots = 0
        self.console_path = None
        self.started = None
        #: every MAVLink message received since the last boot
        self.received = []

    # --- power -----------------------------------------------------------
    def boot(self, cmdline_extra=""):
        """Powers the board on and connects to its MAVLink UART;
        `cmdline_extra` is appended to the kernel command line (its
        key=value words reach PID 1's environment, e.g. FAKE_MMAL_FAULT)."""
        assert self.qemu is None, "already running"
        self.boots += 1
        port = free_port()
        self.console_path = self.workdir / f"console-{self.boots}.log"
        command = [
            "qemu-system-aarch64", "-M", "raspi3b", "-m", "1G",
            "-kernel", str(IMAGES / "Image.gz"),
            "-dtb", str(IMAGES / "bcm2837-rpi-3-b.dtb"),
            "-initrd", str(IMAGES / "initramfs.gz"),
            "-append", f"{CMDLINE} {cmdline_extra}".strip(),
            "-drive", f"if=sd,file={self.sd},format=raw",
            # first UART: PL011 = ttyAMA0 (MAVLink); QEMU waits for us to connect
            "-serial", f"tcp:127.0.0.1:{port},server=on,wait=on",
            # second UART: mini UART = ttyS1 (kernel console)
            "-serial", f"file:{self.console_path}",
            "-display", "none", "-monitor", "none", "-no-reboot",
        ]
        self.received = []
        self.qemu = subprocess.Popen(command, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 20
        while True:
            try:
                self.mav = mavutil.mavlink_connection(
                    f"tcp:127.0.0.1:{port}", source_system=255, source_component=190,
                    dialect="common", autoreconnect=False)
                break
            except OSError:
                if time.monotonic() > deadline or self.qemu.poll() is not None:
                    raise
                time.sleep(0.1)
        # QEMU loads the kernel itself (no GPU firmware): the VM, and so the
        # kernel, starts when the UART client is connected.
        self.started = time.monotonic()
        return self

    def power_cut(self):
        """Kills QEMU at once, like pulling the power."""
        if self.qemu is not None:
            self.qemu.send_signal(signal.SIGKILL)
            self.qemu.wait()
        self.qemu = None
        if self.mav is not None:
            self.mav.close()
        self.mav = None

    def wait_exit(self, timeout):
        """Waits for the board to reset/power off (QEMU exits with -no-reboot)."""
        try:
            code = self.qemu.wait(timeout)
        except subprocess.TimeoutExpired:
            self.power_cut()
            raise AssertionError(f"the board was still running after {timeout} s")
        self.qemu = None
        self.mav.close()
        self.mav = None
        return code

    # --- console ---------------------------------------------------------
    def console(self):
        """Everything the kernel console (and so PID 1's log) printed so far."""
        if self.console_path is None or not self.console_path.exists():
            return ""
        return self.console_path.read_bytes().decode("utf-8", "replace")

    def wait_console(self, pattern, timeout=BOOT_TIMEOUT):
        """Waits for a console line matching the regex; returns the match."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            text = self.console()
            # only whole lines: the console file may end in the middle of one
            match = regex.search(text[: text.rfind("\n") + 1])
            if match:
                return match
            if self.qemu is not None and self.qemu.poll() is not None:
                break
            time.sleep(0.2)
        tail = "\n".join(self.console().splitlines()[-40:])
        raise AssertionError(f"no console line matching {pattern!r}; console tail:\n{tail}")

    # --- MAVLink ---------------------------------------------------------
    def next_message(self, timeout=0.5):
        """The next valid MAVLink message (kept in `received`), or None."""
        message = self.mav.recv_match(blocking=True, timeout=timeout)
        if message is None or message.get_type() == "BAD_DATA":
            return None
        self.received.append(message)
        return message

    def collect(self, seconds):
        """Every valid message of the next `seconds` s."""
        out = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            m = self.next_message()
            if m is not None:
                out.append(m)
        return out

    def recv(self, kind, timeout=BOOT_TIMEOUT, condition=None):
        """The next message of type `kind` (and satisfying `condition`)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.qemu is None or self.qemu.poll() is not None:
                break
            message = self.next_message()
            if message is not None and message.get_type() == kind and (
                    condition is None or condition(message)):
                return message
        raise AssertionError(f"no {kind} within {timeout} s; console tail:\n"
                             + "\n".join(self.console().splitlines()[-30:]))

    # --- the SD card, while powered off -----------------------------------
    def partition(self, number):
        start, size, _ = partitions(self.sd)[number - 1]
        return start, size

    def write_boot_file(self, name, text):
        """Replaces a file on the boot (vfat) partition, as a user's computer would."""
        assert self.qemu is None
        start, _ = self.partition(1)
        local = self.workdir / name
        local.write_text(text)
        subprocess.run(["mcopy", "-o", "-i", f"{self.sd}@@{start}", str(local), f"::{name}"],
                       check=True, env={**os.environ, "MTOOLS_SKIP_CHECK": "1"})

    def blank_partition(self, number, length=4 << 20):
        """Zeroes the start of a partition (a blank or wiped data partition)."""
        assert self.qemu is None
        start, size = self.partition(number)
        with open(self.sd, "r+b") as f:
            f.seek(start)
            f.write(bytes(min(length, size)))

    def close(self):
        self.power_cut()


@pytest.fixture
def board(tmp_path):
    if not (IMAGES / "piflow-rpi3.img").exists():
        pytest.fail(f"{IMAGES}/piflow-rpi3.img missing: run `make qemu-image`")
    b = Board(tmp_path)
    yield b
    b.close()
