"""MAVLink from the emulated board's UART, read with pymavlink: flow against
the dataset's ground truth (the production camera configuration with the
fake libmmal, and the replay source), parameters across power cuts, bad
input."""

import bisect
import json
import math
import os
import random
import re
import threading
import time
from pathlib import Path

from conftest import REPO, WATCHDOG, WATCHDOG_TIMEOUT_S

from pymavlink import mavutil

DATASET = Path(os.environ.get("PIFLOW_QEMU_DATASET", REPO / "target" / "qemu" / "dataset"))
SYS, COMP = 81, 50
INT32 = mavutil.mavlink.MAV_PARAM_TYPE_INT32
#: A parameter no other behaviour depends on, set over and over below.
PARAM = "RANSAC_SEED"
PARAM_DEFAULT = 1


def read_truth():
    lines = (DATASET / "truth.csv").read_text().strip().splitlines()
    header = lines[0].split(",")
    return [dict(zip(header, map(float, line.split(",")))) for line in lines[1:]]


def slope_and_corr(xs, ys):
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    syy = sum((y - my) ** 2 for y in ys)
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys))
    return sxy / sxx, sxy / math.sqrt(sxx * syy)


def read_param(board, name, timeout=10):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        board.mav.mav.param_request_read_send(SYS, COMP, name.encode(), -1)
        try:
            return board.recv("PARAM_VALUE", timeout=1.5, condition=lambda m: m.param_id == name)
        except AssertionError:
            continue
    raise AssertionError(f"no PARAM_VALUE for {name}")


def statustexts(board):
    """Every STATUSTEXT since the boot."""
    return [m.text for m in board.received if m.get_type() == "STATUSTEXT"]


#: How long the production configuration runs in the healthy-sensor test,
#: s: many watchdog timeouts.
HEALTHY_S = float(os.environ.get("PIFLOW_HEALTHY_S", "150"))
REPLAY_TOML = 'source = "replay:/usr/share/piflow/dataset"\n'


def flow_pairs(messages, anchors, with_gyro):
    """(message, truth over its window) for the integrated OPTICAL_FLOW_RAD
    messages whose window lies inside the dataset. `anchors` are (dataset
    time, monotonic time) pairs, µs; a message belongs to the latest anchor
    before it. Without a gyro the messages' gyro integrals are NaN."""
    truth = read_truth()
    times = [r["t_us"] for r in truth]
    meta = json.loads((DATASET / "meta.json").read_text())
    period = times[-1] - times[0] + 1e6 / meta.get("fps", 30)
    pairs = []
    for m in messages:
        if m.get_type() != "OPTICAL_FLOW_RAD" or m.quality == 0 or m.integration_time_us == 0:
            continue
        if with_gyro == math.isnan(m.integrated_xgyro):  # gyro in the window or not
            continue
        earlier = [a for a in anchors if a[1] <= m.time_usec]
        if not earlier:
            continue
        src0, mono0 = earlier[-1]
        t_end = times[0] + (m.time_usec - mono0 + src0 - times[0]) % period
        t_start = t_end - m.integration_time_us
        i, j = bisect.bisect_right(times, t_start), bisect.bisect_right(times, t_end)
        if i < 1 or j <= i:
            continue
        rows = truth[i:j]
        w = {k: sum(r[k] for r in rows) / len(rows) for k in ("vx", "vy", "altitude")}
        # rotation over the window (small angles: body rates are the
        # Euler angles' rates), from the frame before it to its last
        for k in ("roll", "pitch"):
            w["d" + k] = truth[j - 1][k] - truth[i - 1][k]
        pairs.append((m, w))
    return pairs


def flow_fit(pairs, derotated):
    """Slope and correlation of the flow angles against the truth, x and y.
    Derotated: flow minus the message's gyro integrals against translation;
    otherwise the flow itself against translation plus rotation."""
    T = [m.integration_time_us * 1e-6 for m, _ in pairs]
    exp_y = [w["vx"] * t / w["altitude"] for (_, w), t in zip(pairs, T)]
    exp_x = [-w["vy"] * t / w["altitude"] for (_, w), t in zip(pairs, T)]
    if derotated:
        got_x = [m.integrated_x - m.integrated_xgyro for m, _ in pairs]
        got_y = [m.integrated_y - m.integrated_ygyro for m, _ in pairs]
    else:
        exp_x = [e + w["droll"] for e, (_, w) in zip(exp_x, pairs)]
        exp_y = [e + w["dpitch"] for e, (_, w) in zip(exp_y, pairs)]
        got_x = [m.integrated_x for m, _ in pairs]
        got_y = [m.integrated_y for m, _ in pairs]
    return slope_and_corr(exp_x, got_x) + slope_and_corr(exp_y, got_y)


def test_production_camera_flow_matches_the_dataset_and_the_watchdog_never_fires(board):
    """The card's configuration (piflowd with the camera, source = "mmal")
    with the fake libmmal serving the dataset: flow against the dataset's
    truth, over many passes of it (the fake's feed ends with the dataset;
    the camera is restarted as after a stall), while PID 1 keeps the
    softdog fed: no reset over many watchdog timeouts."""
    board.boot()
    first = board.recv("HEARTBEAT")
    boot_s = time.monotonic() - board.started
    pid1_at = float(board.wait_console(r"\[\s*([\d.]+)\] piflowd info: running as PID 1").group(1))
    print(f"\nboot time, kernel start to first MAVLink message: {boot_s:.1f} s wall "
          f"(PID 1 started at {pid1_at:.2f} s kernel time; emulated, 2 shared cores)")
    assert first.get_srcSystem() == SYS and first.get_srcComponent() == COMP
    assert first.autopilot == mavutil.mavlink.MAV_AUTOPILOT_INVALID
    board.wait_console(rf"watchdog {WATCHDOG['device']} armed, timeout {WATCHDOG_TIMEOUT_S} s")

    messages = board.collect(HEALTHY_S)
    assert board.qemu.poll() is None, "the board reset"
    console = board.console()
    assert console.count("Booting Linux") == 1 and "Initiating system reboot" not in console
    beats = [m for m in messages if m.get_type() == "HEARTBEAT"]
    assert abs(len(beats) - HEALTHY_S) <= 0.1 * HEALTHY_S, f"{len(beats)} HEARTBEATs in {HEALTHY_S} s"
    print(f"healthy sensor: {HEALTHY_S:.0f} s = {HEALTHY_S / WATCHDOG_TIMEOUT_S:.0f} watchdog "
          f"timeouts without a reset, {len(beats)} HEARTBEATs")

    anchors = [(read_truth()[0]["t_us"], int(mono)) for mono in
               re.findall(r"fake-mmal: serving \S+: \d+ frames, frame 0 at monotonic (\d+) us", console)]
    assert anchors, "the fake camera never started"
    pairs = flow_pairs(messages, anchors, with_gyro=False)
    assert len(pairs) > 1000, f"only {len(pairs)} integrated OPTICAL_FLOW_RAD"
    sx, cx, sy, cy = flow_fit(pairs, derotated=False)
    print(f"camera (mmal, fake libmmal) on the emulated board, {len(anchors)} passes of the dataset, "
          f"{len(pairs)} messages: integrated_x slope {sx:.3f} corr {cx:.3f}; "
          f"integrated_y slope {sy:.3f} corr {cy:.3f}")
    assert 0.8 < sx < 1.2 and cx > 0.9
    assert 0.8 < sy < 1.2 and cy > 0.9
    for m, _ in pairs:
        assert m.sensor_id == 77
        assert m.distance == -1, "no sonar on the emulated board"


def test_replayed_dataset_with_its_gyro_derotates_on_the_board(board):
    """The replay source brings the dataset's gyro and range, which the
    emulated board has no device for: the derotated flow (flow minus the
    gyro integrals beside it) against the translation, and the distance."""
    board.write_boot_file("piflow.toml", REPLAY_TOML)
    board.boot()
    board.recv("HEARTBEAT")
    messages = board.collect(20)
    kinds = {m.get_type() for m in messages}
    assert {"HEARTBEAT", "OPTICAL_FLOW_RAD", "OPTICAL_FLOW", "DISTANCE_SENSOR"} <= kinds, kinds
    heartbeats = [m for m in messages if m.get_type() == "HEARTBEAT"]
    assert 15 <= len(heartbeats) <= 25, "HEARTBEAT at 1 Hz"

    anchors = [(int(a), int(b)) for a, b in
               re.findall(r"source time (\d+) us = monotonic (\d+) us", board.console())]
    assert anchors, "the replay source printed no time anchor"
    pairs = flow_pairs(messages, anchors, with_gyro=True)
    assert len(pairs) > 100, f"only {len(pairs)} integrated OPTICAL_FLOW_RAD"
    sx, cx, sy, cy = flow_fit(pairs, derotated=True)
    print(f"\nreplay on the emulated board, {len(pairs)} messages: integrated_x slope {sx:.3f} corr {cx:.3f}; "
          f"integrated_y slope {sy:.3f} corr {cy:.3f}")
    assert 0.8 < sx < 1.2 and cx > 0.9
    assert 0.8 < sy < 1.2 and cy > 0.9
    for m, _ in pairs:
        assert m.sensor_id == 77
        assert m.distance == -1 or 0.3 <= m.distance <= 0.6


def test_param_set_survives_a_power_cut(board):
    board.boot()
    board.recv("HEARTBEAT")
    assert read_param(board, PARAM).param_value == PARAM_DEFAULT
    board.mav.mav.param_set_send(SYS, COMP, PARAM.encode(), 4242.0, INT32)
    echo = board.recv("PARAM_VALUE", timeout=10, condition=lambda m: m.param_id == PARAM)
    assert echo.param_value == 4242
    time.sleep(1.0)  # the store is written and synced right after the echo
    board.power_cut()
    board.boot()
    board.recv("HEARTBEAT")
    assert read_param(board, PARAM).param_value == 4242


def test_power_cut_while_saving_leaves_the_old_or_the_new_value(board):
    """QEMU is killed at random instants while a stream of PARAM_SETs is
    being saved; every following boot must read back the value before the
    stream or one of the values sent, never a default from a corrupt store."""
    rng = random.Random(int(os.environ.get("PIFLOW_KILL_SEED", "20261213")))
    next_value = 1000
    board.boot()
    board.recv("HEARTBEAT")
    current = read_param(board, PARAM).param_value
    outcomes = []
    for cut in range(10):
        sent = []
        stop = threading.Event()

        def send_stream():
            nonlocal next_value
            while not stop.is_set():
                board.mav.mav.param_set_send(SYS, COMP, PARAM.encode(), float(next_value), INT32)
                sent.append(next_value)
                next_value += 1
                time.sleep(0.02)

        sender = threading.Thread(target=send_stream)
        sender.start()
        time.sleep(rng.uniform(0.0, 1.5))
        board.power_cut()
        stop.set()
        sender.join()

        board.boot()
        board.recv("HEARTBEAT")
        after = read_param(board, PARAM).param_value
        assert after == current or after in sent, (
            f"cut {cut}: read {after}, before {current}, sent {sent[0]}..{sent[-1]}")
        console = board.console()
        assert "parameter store corrupt" not in console
        assert "unknown version" not in console
        outcomes.append("new" if after != current else "old")
        current = after
    print(f"\nafter 10 power cuts while saving: {outcomes.count('new')} new, {outcomes.count('old')} old")


def test_malformed_piflow_toml_boots_with_defaults_and_says_which_line(board):
    board.write_boot_file("piflow.toml", 'source = "mmal"\n'
                                         "[params]\nSYS_ID = 81\nBFLOW_RATE = = 5\n")
    board.boot()
    board.recv("HEARTBEAT")
    messages = board.collect(8)
    texts = statustexts(board)
    console = board.console()
    complaint = [t for t in texts if "piflow.toml" in t and "line 4" in t]
    assert complaint or re.search(r"piflow\.toml.*line 4", console), (texts, console[-2000:])
    # the file is ignored as a whole: defaults, so no camera source either,
    # and the daemon says so while its HEARTBEAT goes on
    assert sum(m.get_type() == "HEARTBEAT" for m in messages) >= 5
    assert read_param(board, "BFLOW_RATE").param_value == 20


def test_missing_camera_is_reported_and_heartbeat_continues(board):
    """The production configuration without a camera (the fake libmmal's
    no-camera fault: the camera component cannot be created)."""
    board.boot(cmdline_extra="FAKE_MMAL_FAULT=no-camera")
    board.recv("HEARTBEAT")
    messages = board.collect(8)
    texts = statustexts(board)
    console = board.console()
    assert any("camera" in t for t in texts), (texts, console[-2000:])
    assert sum(m.get_type() == "HEARTBEAT" for m in messages) >= 5
    rad = [m for m in messages if m.get_type() == "OPTICAL_FLOW_RAD"]
    assert all(m.quality == 0 for m in rad), "no camera, no flow quality"
