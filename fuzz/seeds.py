#!/usr/bin/env python3
"""Writes the seed inputs of the fuzz targets (fuzz/src/lib.rs has their
input formats) from real files.

    .venv/bin/python fuzz/seeds.py target/release fuzz/corpus [h264]

- mavlink_in/gcs-v2, gcs-v1: what a ground station sends (pymavlink frames:
  an independent encoder), MAVLink 2 and 1;
- mavlink_in/junk: the same frames with garbage between them, a torn frame
  and a stray `FE FF` (read as they are);
- mavlink_in/piflowd-out: what piflowd itself sent over UDP in a simulated
  flight (telemetry and parameter echoes), its first whole frames;
- params_store/piflowd: the params.txt piflowd wrote after two PARAM_SETs,
  and piflowd-edited: the same edited by hand (checksum repaired);
- dataset/sim-*, imv/sim-*: two short datasets of `piflow sim`;
- config/board-rpi3: the board's piflow.toml, and two more;
- sonar/*: HRLV-EZ4 frames, garbage between them;
- h264/*: four 64x48 frames encoded with libx264 (tests/interop/
  h264_streams.py): Baseline, several slices, intra refresh, four
  reference frames with 4x4 partitions, High profile with CAVLC and 8x8
  transforms, and a CABAC stream (refused).

Each mavlink_in and params_store file starts with the target's mode byte
(1: the target repairs CRCs / the checksum, 0: bytes as they are). The
committed corpora are these seeds, grown by the campaign and minimised
(`make fuzz`).
"""

import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time

from pymavlink.dialects.v10 import common as v1
from pymavlink.dialects.v20 import common as v2


def gcs_messages(m):
    real = m.MAV_PARAM_TYPE_REAL32
    int32 = m.MAV_PARAM_TYPE_INT32
    cmd = m.MAVLink_command_long_message
    return [
        m.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        m.MAVLink_param_request_list_message(81, 50),
        m.MAVLink_param_request_read_message(81, 50, b"", 2),
        m.MAVLink_param_request_read_message(81, 0, b"BFLOW_RATE", -1),
        m.MAVLink_param_set_message(81, 50, b"BFLOW_RATE", 25.0, real),
        m.MAVLink_param_set_message(81, 50, b"SYS_ID", 82.0, int32),
        m.MAVLink_param_set_message(82, 50, b"SYS_SW_VER", 5.0, int32),
        cmd(82, 50, 245, 0, 1, 0, 0, 0, 0, 0, 0),  # PREFLIGHT_STORAGE save
        cmd(82, 50, 246, 0, 0, 0, 0, 0, 0, 0, 0),  # REBOOT_SHUTDOWN, nothing
        cmd(82, 50, 512, 0, 148, 0, 0, 0, 0, 0, 0),  # REQUEST_MESSAGE
        cmd(82, 0, 512, 0, 22, 3, 0, 0, 0, 0, 0),
        cmd(0, 0, 520, 0, 1, 0, 0, 0, 0, 0, 0),  # AUTOPILOT_CAPABILITIES
        cmd(82, 50, 22, 0, 0, 0, 0, 0, 0, 0, 0),  # NAV_TAKEOFF: unsupported
    ]


def encode(m, messages):
    link = m.MAVLink(None, srcSystem=255, srcComponent=190)
    return [msg.pack(link) for msg in messages]


def command_int(m):
    link = m.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = m.MAVLink_command_int_message(81, 50, 0, 300, 0, 0, 1, 0, 0, 0, 0, 0, 0)
    return msg.pack(link)


def write(path, data):
    with open(path, "wb") as f:
        f.write(data)


def capture_daemon(piflowd, corpus):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    port = sock.getsockname()[1]
    with tempfile.TemporaryDirectory() as data_dir:
        daemon = subprocess.Popen(
            [piflowd, "--source", "sim:squares,size=64x48,fps=30",
             "--link", f"udpout:127.0.0.1:{port}", "--data-dir", data_dir,
             "--duration", "3"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        link = v2.MAVLink(None, srcSystem=255, srcComponent=190)
        received = b""
        peer = None
        deadline = time.time() + 2.5
        sets = [(b"BFLOW_RATE", 25.0, v2.MAV_PARAM_TYPE_REAL32),
                (b"SONAR_TIMEOUT", 700.0, v2.MAV_PARAM_TYPE_INT32)]
        while time.time() < deadline:
            try:
                data, peer = sock.recvfrom(4096)
                received += data
            except socket.timeout:
                continue
            if sets and peer:
                name, value, kind = sets.pop(0)
                msg = v2.MAVLink_param_set_message(81, 50, name, value, kind)
                sock.sendto(msg.pack(link), peer)
        daemon.wait(timeout=10)
        write(os.path.join(corpus, "mavlink_in", "piflowd-out"), b"\x01" + whole_frames(received, 700))
        with open(os.path.join(data_dir, "params.txt"), "rb") as f:
            stored = f.read()
        write(os.path.join(corpus, "params_store", "piflowd"), b"\x00" + stored)
        edited = stored.replace(b"BFLOW_RATE 25\n", b"BFLOW_RATE 400\nNOPE 3\nSYS_SW_VER 7\n")
        write(os.path.join(corpus, "params_store", "piflowd-edited"), b"\x01" + edited)


def whole_frames(stream, limit):
    """The MAVLink 2 frames at the start of `stream`, up to `limit` bytes."""
    out, at = b"", 0
    while at + 1 < len(stream) and len(out) < limit:
        if stream[at] == 0xFD:
            n = 12 + stream[at + 1]
            out += stream[at:at + n]
            at += n
        else:
            at += 1
    return out


SEPARATOR = b"\n%%\n"  # fuzz/src/lib.rs: SEPARATOR


def simulated(piflow, corpus):
    runs = [
        ("sim-0", ["--trajectory", "squares", "--texture", "grass", "--duration", "0.3",
                   "--rest", "0", "--width", "64", "--height", "48"], True),
        ("sim-1", ["--trajectory", "circles", "--texture", "gravel", "--duration", "0.2",
                   "--rest", "0.1", "--fps", "20", "--width", "96", "--height", "80",
                   "--seed", "3"], False),
    ]
    for name, args, truth in runs:
        with tempfile.TemporaryDirectory() as out:
            subprocess.run([piflow, "sim", *args, "--out", out], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

            def read(f):
                with open(os.path.join(out, f), "rb") as fh:
                    return fh.read()

            gyro = b"\n".join(read("gyro.csv").split(b"\n")[:40]) + b"\n"
            files = [read("meta.json"), read("frames.csv"), gyro, read("range.csv"),
                     read("truth.csv") if truth else b"", read("vectors.imv")]
            write(os.path.join(corpus, "dataset", name), SEPARATOR.join(files))
            meta = json.loads(read("meta.json"))
            header = struct.pack("<HHH", meta["width"], meta["height"], 6000)
            write(os.path.join(corpus, "imv", name), header + read("vectors.imv"))


def text_seeds(corpus):
    sonar = {
        "frames": b"\x04R0300\rR1234\rR4999\rR5000\r",
        "garbage": b"\x29\x00\xffR12R0456\rR12x4\rR0299\rR6000\rR07890\rR0800\r",
        "median-ab": b"\x0aR1000\rR1010\rR3000\rR1020\rR1030\rR5000\rR1040\r",
    }
    for name, data in sonar.items():
        write(os.path.join(corpus, "sonar", name), data)
    with open("board/raspberrypi3/piflow.toml", "rb") as f:
        write(os.path.join(corpus, "config", "board-rpi3"), f.read())
    write(os.path.join(corpus, "config", "links-source"), (
        b'source = "sim:squares,texture=grass,noise=harsh,seed=3,size=64x48,fps=30,rest=1,altitude=0.5"\n'
        b'links = ["udpout:127.0.0.1:14550", "udpin:0.0.0.0:14555", "serial:/dev/ttySC0:115200",'
        b' "sc16is752:/dev/spidev1.0:57600:B:24"]\n'
        b'data_dir = "/data"\nsonar = "/dev/ttyAMA0"\ngyro = "i2c:1:24"\n'
        b"[params]\nBFLOW_RATE = 25.5\nGYRO_ENABLE = false\nCAM_FX = 600.25\nSONAR_BAUD = 9600\n"))
    write(os.path.join(corpus, "config", "replay"),
          b'source = "replay:/data/dataset"\nlinks = ["serial:/dev/ttyAMA0"]\n')


def h264_seeds(corpus):
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "interop"))
    from h264_streams import CABAC_STREAM, STREAMS, encode, frames

    os.makedirs(os.path.join(corpus, "h264"), exist_ok=True)
    picks = ["translate", "slices", "intra_refresh", "multiref_p4x4", "high_cavlc"]
    streams = [(name, STREAMS[name]) for name in picks] + [("cabac", CABAC_STREAM)]
    for name, (scene, options) in streams:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "s.h264")
            options = dict(options)
            if name == "slices":
                options["x264-params"] = "slices=2"
            encode(path, frames(scene, 4, 64, 48), 64, 48, options)
            with open(path, "rb") as f:
                write(os.path.join(corpus, "h264", name), f.read())


def main():
    bin_dir, corpus = sys.argv[1], sys.argv[2]
    if sys.argv[3:] == ["h264"]:
        h264_seeds(corpus)
        return
    piflowd = os.path.join(bin_dir, "piflowd")
    frames2 = encode(v2, gcs_messages(v2)) + [command_int(v2)]
    frames1 = encode(v1, gcs_messages(v1)) + [command_int(v1)]
    write(os.path.join(corpus, "mavlink_in", "gcs-v2"), b"\x01" + b"".join(frames2))
    write(os.path.join(corpus, "mavlink_in", "gcs-v1"), b"\x01" + b"".join(frames1))
    junk = b"\x00" + b"\xfe\xff" + frames2[1] + b"\x55\xfd\x09" + frames2[3][:7]
    junk += frames1[4] + b"\xfd" * 3 + frames2[4] + frames2[9][:-1] + b"\xff" + frames2[10]
    write(os.path.join(corpus, "mavlink_in", "junk"), junk)
    capture_daemon(piflowd, corpus)
    simulated(os.path.join(bin_dir, "piflow"), corpus)
    text_seeds(corpus)
    h264_seeds(corpus)


if __name__ == "__main__":
    main()
