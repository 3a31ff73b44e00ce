"""Real autopilots for the interop tests: the ArduCopter and PX4 SITL
binaries of ../shared/sitl/ (or ARDUPILOT_SITL= / PX4_SITL=), each started in
a fresh temporary directory, wired to piflowd over UDP on 127.0.0.1, and
always stopped: every process runs in its own process group, which the
fixture kills on teardown, and dies with the test process if that is killed
(PR_SET_PDEATHSIG)."""

import ctypes
import fcntl
import gzip
import math
import os
import random
import shutil
import signal
import socket
import struct
import subprocess
import tarfile
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from conftest import GCS_COMPONENT, GCS_SYSTEM, PIFLOWD, ROOT

SHARED_SITL = ROOT.parent / "shared" / "sitl"
ARDUPILOT_ARCHIVE = "arducopter-4.7dev-90700977.gz"
ARDUPILOT_DEFAULTS = "copter.parm"
PX4_ARCHIVE = "px4-sitl-v1.15.2.tar.gz"
# The simulated rig's frame size. It renders every frame in real time: at
# 480x480 that takes about 0.65 of a core beside the autopilot on a 2-core
# machine, and flow messages then came up to 2.8 s late (flow unhealthy in
# ArduPilot); at 320x320 about 0.3 of a core.
SIZE = "320x320"


def sitl_file(env, name):
    """The SITL archive `name`: $env if set, else ../shared/sitl/name; the
    test is skipped, saying what is missing, when it does not exist."""
    if os.environ.get(env):
        path = Path(os.environ[env])
        if not path.exists():
            pytest.skip(f"{env}={path} does not exist")
        return path
    path = SHARED_SITL / name
    if not path.exists():
        pytest.skip(f"{name} not found in {SHARED_SITL} and {env} not set "
                    f"(../shared/sitl/README.md says what it is)")
    return path


_PR_SET_PDEATHSIG = 1
_libc = ctypes.CDLL(None, use_errno=True)


def _child_setup():
    """In the child before exec: its own session (so the whole group can be
    killed) and SIGKILL when the test process dies."""
    os.setsid()
    _libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


class Process:
    """A child process in its own process group, output to a log file."""

    def __init__(self, args, log, cwd=None, env=None):
        self.args = [str(a) for a in args]
        self.log = Path(log)
        self._out = open(self.log, "wb")
        self.proc = subprocess.Popen(
            self.args, cwd=cwd, env=env, stdin=subprocess.DEVNULL,
            stdout=self._out, stderr=subprocess.STDOUT, preexec_fn=_child_setup,
        )

    def running(self):
        return self.proc.poll() is None

    def wait(self, timeout):
        return self.proc.wait(timeout=timeout)

    def stop(self, grace=5.0):
        """SIGTERM to the group, SIGKILL after `grace` s; returns the exit code."""
        for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 10.0)):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=wait)
                break
            except subprocess.TimeoutExpired:
                continue
        # Anything of the group still alive after its leader exited.
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self._out.close()
        return self.proc.returncode

    def text(self):
        return self.log.read_text(errors="replace")


def piflowd(args, log, duration):
    """piflowd with `args`, stopping by itself after `duration` s."""
    return Process([PIFLOWD, "--duration", duration, *args], log)


def port_free(kind, port):
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


_handed_out = set()


def free_udp_port():
    """A UDP port on 127.0.0.1 that is free now and that this process has
    not handed out before (a port given to a process that binds it later
    is free again until then)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port


class Recorder:
    """Every message of a pymavlink connection, read in a thread, as
    (monotonic receive time s, message)."""

    def __init__(self, conn):
        self.conn = conn
        self.messages = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ConnectionError):
                time.sleep(0.05)
                continue
            if m is None or m.get_type() == "BAD_DATA":
                continue
            with self._lock:
                self.messages.append((time.monotonic(), m))

    def of_type(self, name, since=0.0):
        with self._lock:
            return [(t, m) for t, m in self.messages if t >= since and m.get_type() == name]

    def wait_for(self, name, timeout, cond=lambda m: True, since=None):
        since = time.monotonic() if since is None else since
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hits = [m for _, m in self.of_type(name, since) if cond(m)]
            if hits:
                return hits[0]
            time.sleep(0.05)
        return None

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=2)


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; SCM_TIMESTAMPNS is the same


class SensorListener:
    """A UDP listener on 127.0.0.1:`port` for what piflowd sends, each
    message with its arrival time taken by the kernel (SO_TIMESTAMPNS, mapped
    onto CLOCK_MONOTONIC): the test's own scheduling does not move it.
    Same interface as Recorder."""

    def __init__(self, port):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.parser = mavutil.mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.messages = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, anc, _, _ = self.sock.recvmsg(65536, 64)
            except (socket.timeout, OSError):
                continue
            # CLOCK_REALTIME arrival → CLOCK_MONOTONIC via the clocks' offset now.
            offset = time.time_ns() - time.monotonic_ns()
            t = time.monotonic()
            for level, kind, raw in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack("qq", raw[:16])
                    t = (sec * 1_000_000_000 + nsec - offset) * 1e-9
            msgs = self.parser.parse_buffer(data) or []
            with self._lock:
                self.messages.extend((t, m) for m in msgs if m.get_type() != "BAD_DATA")

    def of_type(self, name, since=0.0):
        with self._lock:
            return [(t, m) for t, m in self.messages if t >= since and m.get_type() == name]

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


def slope_and_corr(xs, ys):
    """Least-squares slope of ys on xs and their correlation."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    syy = sum((y - my) ** 2 for y in ys)
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys))
    if sxx == 0 or syy == 0:
        return math.nan, math.nan
    return sxy / sxx, sxy / math.sqrt(sxx * syy)


# --- ArduPilot -------------------------------------------------------------

class ArduCopter:
    """ArduCopter SITL (quad +, real-time) in `workdir`, SERIAL2 sending to
    udp 127.0.0.1:`serial2_port`, SERIAL0 a GCS link on tcp 5760+10·I."""

    def __init__(self, archive, workdir, serial2_port):
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        binary = self.workdir / "arducopter"
        with open(archive, "rb") as f:
            packed = f.read(2) == b"\x1f\x8b"
        with (gzip.open if packed else open)(archive, "rb") as src, open(binary, "wb") as dst:
            shutil.copyfileobj(src, dst)
        binary.chmod(0o755)
        defaults = Path(archive).with_name(ARDUPILOT_DEFAULTS)
        if not defaults.is_file():
            defaults = SHARED_SITL / ARDUPILOT_DEFAULTS
        if not defaults.is_file():
            pytest.skip(f"{ARDUPILOT_DEFAULTS} (ArduPilot's default_params/copter.parm) not found "
                        f"beside {archive} nor in {SHARED_SITL}")
        self.instance = self._free_instance()
        self.gcs_port = 5760 + 10 * self.instance
        run = self.workdir / "run"
        run.mkdir()
        self.proc = Process(
            [binary, "--model", "+", "--speedup", "1", "--defaults", defaults,
             "-I", self.instance, "--serial2", f"udpclient:127.0.0.1:{serial2_port}"],
            self.workdir / "arducopter.log", cwd=run,
        )
        self.sensor_port = serial2_port
        self.sysid = None
        self.conn = None
        self.rec = None

    @staticmethod
    def _free_instance():
        """An instance number whose TCP (5760..5763) and UDP (5501, 9002..9005)
        ports are free, so that runs beside other SITLs do not collide."""
        for i in random.sample(range(20, 90), 70):
            tcp = [5760 + 10 * i + k for k in range(4)]
            udp = [5501 + 10 * i] + [9002 + 10 * i + k for k in range(4)]
            if all(port_free(socket.SOCK_STREAM, p) for p in tcp) and all(
                    port_free(socket.SOCK_DGRAM, p) for p in udp):
                return i
        raise RuntimeError("no free ArduPilot SITL instance ports")

    def connect(self, timeout=30.0):
        """(Re)connect the GCS link; returns the first HEARTBEAT."""
        self.disconnect()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if not self.proc.running():
                raise RuntimeError(f"ArduCopter SITL exited:\n{self.proc.text()[-3000:]}")
            try:
                conn = mavutil.mavlink_connection(
                    f"tcp:127.0.0.1:{self.gcs_port}", source_system=GCS_SYSTEM,
                    source_component=GCS_COMPONENT, autoreconnect=False, retries=0)
            except (OSError, ConnectionError):
                time.sleep(0.5)
                continue
            hb = conn.wait_heartbeat(timeout=max(1.0, end - time.monotonic()))
            if hb is not None:
                self.sysid = hb.get_srcSystem()
                self.conn = conn
                self.rec = Recorder(conn)
                return hb
            conn.close()
        raise RuntimeError(f"no HEARTBEAT from ArduCopter SITL on tcp {self.gcs_port}")

    def disconnect(self):
        if self.rec is not None:
            self.rec.stop()
            self.rec = None
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def set_param(self, name, value, timeout=5.0):
        """PARAM_SET until the echo shows `value`; returns the echoed value."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            since = time.monotonic()
            self.conn.mav.param_set_send(self.conn.target_system, 0, name.encode(), float(value),
                                         mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            echo = self.rec.wait_for("PARAM_VALUE", 1.0, lambda m: m.param_id == name, since)
            if echo is not None and abs(echo.param_value - value) < 1e-4 * max(1.0, abs(value)):
                return echo.param_value
        raise AssertionError(f"ArduPilot did not take {name}={value}")

    def command(self, cmd, *params, timeout=3.0):
        """COMMAND_LONG; returns its COMMAND_ACK result (None if none came)."""
        p = list(params) + [0] * (7 - len(params))
        since = time.monotonic()
        self.conn.mav.command_long_send(self.conn.target_system, 1, cmd, 0, *p)
        ack = self.rec.wait_for("COMMAND_ACK", timeout, lambda m: m.command == cmd, since)
        return None if ack is None else ack.result

    def stream(self, msg_id, hz):
        """MAV_CMD_SET_MESSAGE_INTERVAL for `msg_id` at `hz` on the GCS link."""
        result = self.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
        assert result == mavutil.mavlink.MAV_RESULT_ACCEPTED, (msg_id, result)

    def reboot(self):
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (SITL re-executes itself) and a
        new GCS connection."""
        self.command(mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
        self.disconnect()
        time.sleep(2.0)
        return self.connect()

    def stop(self):
        self.disconnect()
        return self.proc.stop()


# --- PX4 -------------------------------------------------------------------

class Px4:
    """PX4 SITL (SIH quadrotor, real time) in `workdir` as instance N, with
    one MAVLink instance: an onboard link on udp `sensor_port` that sends to
    `peer_port` (piflowd's udpin), `params` set before the estimator starts,
    and a full-rate log of `log_topics`."""

    def __init__(self, archive, workdir, sensor_port, peer_port, params, log_topics):
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        if Path(archive).is_dir():
            shutil.copytree(archive, self.workdir / "px4_sitl", symlinks=True)
        else:
            with tarfile.open(archive) as tar:
                tar.extractall(self.workdir, filter="tar")
        self.bin = self.workdir / "px4_sitl" / "bin"
        etc = self.workdir / "etc"
        shutil.copytree(self.workdir / "px4_sitl" / "etc", etc)
        rc = etc / "init.d-posix"
        for f in (rc / "px4-rc.params", rc / "px4-rc.mavlink"):
            f.chmod(0o644)  # a copy of a read-only tree stays read-only
        with open(rc / "px4-rc.params", "a") as f:
            f.writelines(f"param set {k} {v}\n" for k, v in params.items())
        # Only the sensor's link: no GCS/offboard/gimbal instances sending to
        # the well-known ports of whatever else runs on this machine.
        (rc / "px4-rc.mavlink").write_text(
            f"mavlink start -u {sensor_port} -o {peer_port} -m onboard -r 200000\n")
        # PX4 links its ROMFS as rootfs/etc; the logger reads
        # ./etc/logging/logger_topics.txt from there.
        etc.chmod(0o755)
        (etc / "logging").mkdir(exist_ok=True)
        (etc / "logging" / "logger_topics.txt").write_text("".join(f"{t} 0\n" for t in log_topics))
        rootfs = self.workdir / "rootfs"
        self.rootfs = rootfs
        self.instance = self._free_instance()
        env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim",
                   PX4_SIM_MODEL="sihsim_quadx")
        self.proc = Process([self.bin / "px4", "-d", "-i", self.instance, "-w", rootfs, etc],
                            self.workdir / "px4.log", cwd=self.workdir, env=env)

    @staticmethod
    def _free_instance():
        """An instance number that no running PX4 holds: PX4 itself flocks
        /tmp/px4_lock-N while it runs."""
        for i in random.sample(range(10, 100), 90):
            if os.path.exists(f"/tmp/px4-sock-{i}"):
                continue
            with open(f"/tmp/px4_lock-{i}", "a") as f:
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    continue
                fcntl.flock(f, fcntl.LOCK_UN)
            return i
        raise RuntimeError("no free PX4 SITL instance")

    def client(self, *args, timeout=10.0):
        """A px4 client command (px4-listener, px4-param, px4-logger ...)."""
        name, rest = args[0], [str(a) for a in args[1:]]
        out = subprocess.run([self.bin / f"px4-{name}", "--instance", str(self.instance), *rest],
                             capture_output=True, text=True, timeout=timeout,
                             preexec_fn=_child_setup)
        return out.stdout + out.stderr

    def listen(self, topic):
        """One `px4-listener` sample of `topic` as {field: text}."""
        out = self.client("listener", topic)
        fields = {}
        for line in out.splitlines():
            key, sep, value = line.strip().partition(":")
            if sep:
                fields[key.strip()] = value.strip()
        return fields

    def wait_aligned(self, timeout=90.0):
        """Until EKF2 has aligned tilt and yaw (about 35 s after start)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if not self.proc.running():
                raise RuntimeError(f"PX4 SITL exited:\n{self.proc.text()[-3000:]}")
            f = self.listen("estimator_status_flags")
            if f.get("cs_tilt_align") == "True" and f.get("cs_yaw_align") == "True":
                return
            time.sleep(1.0)
        raise AssertionError(f"EKF2 did not align in {timeout} s")

    def logs(self):
        return sorted(self.rootfs.glob("log/*/*.ulg"))

    def stop(self):
        """Close the log (logger stop), then stop PX4; returns the .ulg."""
        if self.proc.running():
            try:
                self.client("logger", "stop", timeout=5.0)
                time.sleep(0.5)
            except subprocess.TimeoutExpired:
                pass
        self.proc.stop()
        logs = self.logs()
        return logs[-1] if logs else None
