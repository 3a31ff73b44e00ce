"""piflowd as PID 1 on the emulated board: mounts, data partition, log,
the watchdog."""

import re
import subprocess
import time

from conftest import HANG_FILE, WATCHDOG_TIMEOUT_S

PID1 = r"piflowd info: running as PID 1"
MOUNTS = r"piflowd info: mounts: ([^\r\n]*)"


def mount_table(board):
    line = board.wait_console(MOUNTS).group(1)
    table = {}
    for entry in line.split():
        point, rest = entry.split("=", 1)
        fstype, mode = rest.rsplit(":", 1)
        table[point] = (fstype, mode)
    return table


def test_piflowd_is_pid1_and_mounts_everything(board):
    board.boot()
    board.wait_console(PID1)
    table = mount_table(board)
    assert table["/"] == ("squashfs", "ro"), "root must be the read-only squashfs"
    assert table["/boot"] == ("vfat", "ro")
    assert table["/data"] == ("ext4", "rw")
    assert table["/proc"][0] == "proc"
    assert table["/sys"][0] == "sysfs"
    assert table["/dev"][0] == "devtmpfs"
    assert table["/tmp"] == ("tmpfs", "rw")
    assert table["/run"] == ("tmpfs", "rw")
    console = board.console()
    assert "first stage: /dev/mmcblk0p2 mounted read-only" in console
    assert "Kernel panic" not in console


def read_data_file(board, name):
    """A file from the data partition (ext4) after a power cut, read offline:
    a copy of the partition is checked with e2fsck (which replays the
    journal, as the kernel would at the next mount) and read with debugfs."""
    start, size = board.partition(3)
    part = board.workdir / "data.ext4"
    with open(board.sd, "rb") as src, open(part, "wb") as dst:
        src.seek(start)
        dst.write(src.read(size))
    check = subprocess.run(["e2fsck", "-fy", str(part)], capture_output=True, text=True)
    # 0: clean; 1: journal replayed or trivia fixed. Anything else is damage.
    assert check.returncode in (0, 1), check.stdout + check.stderr
    out = subprocess.run(["debugfs", "-R", f"cat /{name}", str(part)],
                         capture_output=True, check=True)
    return out.stdout.decode("utf-8", "replace")


def test_blank_data_partition_is_recreated_and_then_persists(board):
    board.blank_partition(3)
    board.boot()
    board.wait_console(r"data partition RECREATED: .*")
    assert mount_table(board)["/data"] == ("ext4", "rw")
    # The log reaches the recreated partition within the log flush period.
    time.sleep(8)
    board.power_cut()
    log = read_data_file(board, "piflowd.log")
    assert re.search(r"data partition RECREATED", log), log[-2000:]
    board.boot()
    board.wait_console(r"data partition /dev/mmcblk0p3 mounted read-write on /data")
    assert "RECREATED" not in board.console()
    time.sleep(8)
    board.power_cut()
    log = read_data_file(board, "piflowd.log")
    assert len(re.findall(r"running as PID 1", log)) == 2, "the log spans both boots"


def test_commanded_reboot_and_power_off_flush_the_log_and_reset_the_board(board):
    """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: the daemon hands the request to
    PID 1, which stops the daemon, flushes the log, unmounts /data and resets
    the board (QEMU runs with -no-reboot, so a reset ends it)."""
    from pymavlink import mavutil

    for action, said in ((1, "rebooting"), (2, "powering off")):
        board.boot()
        board.recv("HEARTBEAT")
        board.mav.mav.command_long_send(
            81, 50, mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, action, 0, 0, 0, 0, 0, 0)
        ack = board.recv("COMMAND_ACK", timeout=10)
        assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert board.wait_exit(timeout=60) == 0
        assert f"piflowd info: {said}" in board.console()
    log = read_data_file(board, "piflowd.log")
    assert "piflowd info: rebooting" in log and "piflowd info: powering off" in log, log[-1500:]


def test_missing_sonar_is_in_the_data_log_and_sent_as_statustext(board):
    """A sonar configured on a UART the board does not have (/dev/ttyAMA1:
    no second PL011 is enabled) is reported once it has not appeared 3 s
    after the daemon started: one STATUSTEXT, one line in /data/piflowd.log
    (read after a power cut), while the flow goes on."""
    board.write_boot_file("piflow.toml", 'source = "replay:/usr/share/piflow/dataset"\n'
                                         'sonar = "/dev/ttyAMA1"\n'
                                         "[params]\nSYS_ID = 81\nSYS_COMP_ID = 50\n")
    board.boot()
    first = board.recv("STATUSTEXT", condition=lambda m: m.text.startswith("sonar missing"))
    assert first.text.startswith("sonar missing: /dev/ttyAMA1"), first.text
    board.recv("OPTICAL_FLOW_RAD", timeout=10)
    # The log reaches the data partition within the log flush period (5 s);
    # meanwhile no second report.
    deadline = time.monotonic() + 8
    while time.monotonic() < deadline:
        board.next_message()
    texts = [m.text for m in board.received if m.get_type() == "STATUSTEXT"]
    assert sum(t.startswith("sonar missing") for t in texts) == 1, texts
    board.power_cut()
    log = read_data_file(board, "piflowd.log")
    lines = re.findall(r"\[\s*[\d.]+\] piflowd warn: sonar missing: /dev/ttyAMA1: [^\n]*", log)
    assert len(lines) == 1, log[-2000:]
    assert "No such file or directory" in lines[0], lines



def test_a_stopped_main_loop_gets_the_board_reset_by_the_watchdog(board):
    """What PID 1 feeds the watchdog for is its main loop turning (reaping,
    signals, worker restarts). The fault: with the test's file on the boot
    partition ([watchdog] test_hang_file, set in the emulated image's
    system.toml only) the loop stops right after a last feed, while the
    daemon's threads go on sending MAVLink. The softdog resets the board
    one timeout later (QEMU runs with -no-reboot: the reset ends it)."""
    board.write_boot_file(HANG_FILE, "")
    board.boot()
    board.recv("HEARTBEAT")
    board.wait_console(r"piflowd warn: watchdog test: \S+ exists: the main loop stops now")
    # PID 1's log and the kernel's messages have different clocks: time
    # it here (the console file is polled every 0.2 s)
    hung = time.monotonic()
    # the daemon's threads still run: MAVLink goes on after the hang
    board.recv("HEARTBEAT", timeout=5)
    assert board.wait_exit(timeout=WATCHDOG_TIMEOUT_S + 30) == 0
    after = time.monotonic() - hung
    assert "softdog: Initiating system reboot" in board.console(), board.console()[-2000:]
    print(f"\nwatchdog reset {after:.1f} s (wall) after the main loop stopped; timeout {WATCHDOG_TIMEOUT_S} s")
    assert WATCHDOG_TIMEOUT_S - 1 <= after <= WATCHDOG_TIMEOUT_S + 5
