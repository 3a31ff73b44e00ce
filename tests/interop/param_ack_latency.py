"""PARAM_SET → PARAM_VALUE latency of piflowd, measured by a pymavlink peer
over UDP on 127.0.0.1: one set at a time (each waits for its echo), then
bursts of sets sent back to back (each echo timed from its own set).

    cargo build --release && .venv/bin/python tests/interop/param_ack_latency.py

The data directory is a fresh temporary directory under --dir (default:
the system's temporary directory); its file system decides the fsync time.
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import PIFLOWD, free_udp_port, gcs, wait_for  # noqa: E402
from pymavlink import mavutil  # noqa: E402

REAL32 = mavutil.mavlink.MAV_PARAM_TYPE_REAL32


def percentile(values, p):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(p / 100 * (len(ordered) - 1))))]


def one_at_a_time(conn, count):
    latencies = []
    for i in range(count):
        rate = 21.0 + i % 79
        t0 = time.perf_counter()
        conn.mav.param_set_send(81, 50, b"BFLOW_RATE", rate, REAL32)
        m = wait_for(conn, "PARAM_VALUE", 2.0, lambda m, r=rate: m.param_value == r)
        if m is None:
            raise SystemExit(f"no echo for set {i}")
        latencies.append(time.perf_counter() - t0)
    return latencies


def bursts(conn, count, size):
    latencies = []
    names = [b"CAM_FX", b"CAM_FY", b"CAM_CX", b"CAM_CY"]
    for i in range(count):
        sent = {}
        for k in range(size):
            value = 100.0 + (i * size + k) % 500
            name = names[k % len(names)]
            sent[(name.decode(), value)] = time.perf_counter()
            conn.mav.param_set_send(81, 50, name, value, REAL32)
        end = time.time() + 2.0
        while sent and time.time() < end:
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
            if m is None:
                continue
            t0 = sent.pop((m.param_id, m.param_value), None)
            if t0 is not None:
                latencies.append(time.perf_counter() - t0)
        if sent:
            raise SystemExit(f"burst {i}: no echo for {sorted(sent)}")
    return latencies


def summary(name, latencies):
    ms = [x * 1e3 for x in latencies]
    print(f"{name}: n {len(ms)}, p50 {percentile(ms, 50):.2f} ms, p99 {percentile(ms, 99):.2f} ms, "
          f"max {max(ms):.2f} ms, mean {statistics.mean(ms):.2f} ms")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=500, help="single sets (and bursts / 5)")
    parser.add_argument("--burst", type=int, default=5, help="sets per burst")
    parser.add_argument("--dir", default=None, help="where the data directory is made")
    parser.add_argument("--piflowd", default=str(PIFLOWD))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir) as data:
        port = free_udp_port()
        conn = gcs(port)
        d = subprocess.Popen([args.piflowd, "--duration", "600", f"--link=udpout:127.0.0.1:{port}",
                              f"--data-dir={data}"], stderr=subprocess.PIPE, text=True)
        try:
            if wait_for(conn, "HEARTBEAT", 5) is None:
                raise SystemExit("no HEARTBEAT")
            print(f"data directory on {os.path.realpath(data)}")
            summary("one at a time", one_at_a_time(conn, args.count))
            summary(f"bursts of {args.burst}", bursts(conn, max(1, args.count // 5), args.burst))
        finally:
            d.terminate()
            _, log = d.communicate()
        print("".join(line.split(": ", 1)[-1] for line in log.splitlines(True) if "parameter store:" in line), end="")


if __name__ == "__main__":
    main()
