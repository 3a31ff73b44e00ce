"""Shared fixtures for the interop tests: the release binaries, simulated
datasets, a running piflowd and a pymavlink peer on 127.0.0.1."""

import os
import re
import socket
import subprocess
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "common")

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PIFLOWD = ROOT / "target" / "release" / "piflowd"
PIFLOW = ROOT / "target" / "release" / "piflow"

# Our ground-station identity in the tests.
GCS_SYSTEM = 255
GCS_COMPONENT = 190


def free_udp_port():
    """An ephemeral UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def monotonic_us():
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000


class Daemon:
    """A piflowd process with its output captured."""

    def __init__(self, args, duration):
        self.args = [str(PIFLOWD), "--duration", str(duration)] + [str(a) for a in args]
        self.proc = subprocess.Popen(
            self.args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.stdout = ""
        self.stderr = ""

    def wait(self, timeout=30):
        self.stdout, self.stderr = self.proc.communicate(timeout=timeout)
        return self.proc.returncode

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
        return self.wait()

    def time_offsets(self):
        """(source µs, monotonic µs) anchors logged by the frame thread."""
        pairs = re.findall(r"source time (\d+) us = monotonic (\d+) us", self.stderr)
        return [(int(a), int(b)) for a, b in pairs]


@pytest.fixture
def daemon_factory():
    started = []

    def start(args, duration=4):
        d = Daemon(args, duration)
        started.append(d)
        return d

    yield start
    for d in started:
        if d.proc.poll() is None:
            d.proc.kill()
            d.proc.communicate()


def gcs(port):
    """A pymavlink peer listening on 127.0.0.1:port (the daemon sends there)."""
    return mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}",
        source_system=GCS_SYSTEM,
        source_component=GCS_COMPONENT,
        dialect="common",
    )


def collect(conn, seconds, types=None):
    """Every message received for `seconds` (optionally only `types`),
    each tagged with the monotonic receive time in `_rx_us`."""
    out = []
    end = time.time() + seconds
    while time.time() < end:
        m = conn.recv_match(type=types, blocking=True, timeout=0.1)
        if m is None or m.get_type() == "BAD_DATA":
            continue
        m._rx_us = monotonic_us()
        out.append(m)
    return out


def wait_for(conn, type_, timeout=5.0, cond=None):
    end = time.time() + timeout
    while time.time() < end:
        m = conn.recv_match(type=type_, blocking=True, timeout=0.1)
        if m is not None and (cond is None or cond(m)):
            return m
    return None


def make_dataset(out, trajectory, duration, seed=1, noise="none", texture="grass", extra=()):
    """A simulated dataset written by `piflow sim` (reused when present),
    moving from the first frame (no still period)."""
    out = Path(out)
    if not (out / "meta.json").exists():
        subprocess.run(
            [str(PIFLOW), "sim", "--trajectory", trajectory, "--texture", texture,
             "--duration", str(duration), "--noise", noise, "--seed", str(seed),
             "--rest", "0", "--out", str(out), *extra],
            check=True, capture_output=True,
        )
    return out


@pytest.fixture(scope="session")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("datasets")
    return {
        "squares": make_dataset(base / "squares", "squares", 8, noise="nominal"),
        "flight": make_dataset(base / "flight", "flight", 8, noise="nominal", texture="gravel"),
        "hover-yaw": make_dataset(base / "hover-yaw", "hover-yaw", 8, noise="nominal"),
    }


def read_truth(dataset):
    """truth.csv as a list of dicts of floats."""
    lines = (Path(dataset) / "truth.csv").read_text().strip().splitlines()
    header = lines[0].split(",")
    return [dict(zip(header, map(float, line.split(",")))) for line in lines[1:]]
