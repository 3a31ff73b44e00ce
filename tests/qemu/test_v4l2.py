"""The V4L2 source on the emulated board against a real kernel driver: the
kernel's virtual camera, vivid, loaded by PID 1 because the kernel command
line asks for it (`modules-load=vivid`; the image carries the module, the
production configuration does not load it). The card's armv7 piflowd runs
`source = "v4l2:/dev/video0,..."` with a CPU flow estimator on the arm64
kernel, so every ioctl goes through the kernel's 32-bit compatibility path.

vivid moves its test pattern by a known number of pixels per frame
(drivers/media/common/v4l2-tpg: "Move Right" is ceil(width / 640) * 4 px,
"Move Left Slow" 2 px, whatever the rate). With no gyro the flow angle is
the image motion over the focal length the sensor uses for a V4L2 camera
(CAM_FX: the camera has no model of its own): a horizontal image motion
of +u px per frame is integrated_y = -atan(u / CAM_FX) per frame."""

import math
import re

import pytest

#: vivid's smallest webcam size, at 30 fps (at 640x480 it offers 25 fps):
#: the emulated board processes most of its frames.
WIDTH, HEIGHT, FPS = 320, 180, 30
#: The focal length of the default parameters (CAM_FX), px.
FX = 531.97
#: vivid's menus (vivid-ctrls.c, v4l2-tpg-core.c): the test pattern
#: "100% Color Squares" (squares of 8 luma levels in 8 rows: texture in x
#: and y and no period within the estimator's reach), no text overlay.
COLOR_SQUARES, OSD_NONE = 4, 2
#: Runs: the estimator, vivid's Horizontal Movement menu index and the
#: pattern's motion, px per frame ("Move Right", "Move Left Slow"). Block
#: matching reads "Move Left Slow" on this pattern as 1.6 px per frame (see
#: the README), so each estimator gets the motion it reads right.
RUNS = {"sad-move_right": ("sad", 5, 4.0), "lk-move_left_slow": ("lk", 2, -2.0)}
SECONDS = 20
SYS, COMP = 81, 50


def toml(flow, movement):
    source = (f"v4l2:/dev/video0,width={WIDTH},height={HEIGHT},fps={FPS},format=GREY,"
              f"ctrl.test_pattern={COLOR_SQUARES},ctrl.osd_text_mode={OSD_NONE},"
              f"ctrl.horizontal_movement={movement}")
    return (f'source = "{source}"\nflow = "{flow}"\n\n[params]\nSYS_ID = {SYS}\nSYS_COMP_ID = {COMP}\n'
            f"BFLOW_RATE = {FPS}\nCAM_CX = {(WIDTH - 1) / 2}\nCAM_CY = {(HEIGHT - 1) / 2}\n")


def statustexts(messages):
    """The texts, MAVLink 2 chunks (same non-zero id) joined."""
    texts, chunks = [], {}
    for m in messages:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id == 0:
            texts.append(m.text)
            continue
        if m.id not in chunks:
            chunks[m.id] = len(texts)
            texts.append("")
        texts[chunks[m.id]] += m.text
    return texts


@pytest.mark.parametrize("name", RUNS)
def test_vivid_pattern_motion_is_the_flow(board, name):
    """Boots with vivid and its pattern moving; the camera found is told,
    its timestamps are CLOCK_MONOTONIC by the driver's flag, and
    OPTICAL_FLOW_RAD's integrated flow is the pattern's motion."""
    flow, index, px = RUNS[name]
    board.write_boot_file("piflow.toml", toml(flow, index))
    board.boot(cmdline_extra="modules-load=vivid")
    board.recv("HEARTBEAT")
    loaded = board.wait_console(r"modules loaded: .*\bvivid\b")
    assert "error" not in loaded.group(0)
    messages = board.collect(SECONDS)
    texts = statustexts(board.received)
    found = [t for t in texts if t.startswith("camera: v4l2 /dev/video0: vivid")]
    assert found, texts
    assert found[0].endswith(f"{WIDTH}x{HEIGHT} GREY at {FPS:.1f} fps, CLOCK_MONOTONIC timestamps"), found
    assert not [t for t in texts if "not CLOCK_MONOTONIC" in t], texts

    rad = [m for m in messages if m.get_type() == "OPTICAL_FLOW_RAD"]
    stamps = [m.time_usec for m in rad]
    assert all(b > a for a, b in zip(stamps, stamps[1:])), "time_usec not increasing"
    flowing = [m for m in rad if m.quality > 0 and m.integration_time_us > 0]
    assert len(flowing) > 0.9 * len(rad) and len(flowing) > 10 * SECONDS, (len(flowing), len(rad))

    # The whole run: flow rate against the pattern's, rad/s (the frame
    # times jitter by a scheduler tick of the board, the sum does not).
    span = sum(m.integration_time_us for m in flowing) * 1e-6
    rate_y = sum(m.integrated_y for m in flowing) / span
    rate_x = sum(m.integrated_x for m in flowing) / span
    expected = -math.atan(px / FX) * FPS
    # Per message: frames covered (nominal period), flow per frame in px.
    period_us = 1e6 / FPS
    frames = [max(1, round(m.integration_time_us / period_us)) for m in flowing]
    per_frame = [math.tan(-m.integrated_y / n) * FX for m, n in zip(flowing, frames)]
    close = sum(abs(p - px) <= 0.1 * abs(px) for p in per_frame) / len(per_frame)
    median = sorted(per_frame)[len(per_frame) // 2]
    # BFLOW_RATE is the frame rate: every message covers one frame.
    single = sorted(m.integration_time_us for m, n in zip(flowing, frames) if n == 1)
    assert len(single) > 0.9 * len(flowing), "messages of more than one frame at BFLOW_RATE = fps"
    # Messages off by more than 10 %, and how many of them span a gap.
    off = [n for p, n in zip(per_frame, frames) if abs(p - px) > 0.1 * abs(px)]
    beats = sum(m.get_type() == "HEARTBEAT" for m in messages)
    drops = [m for m in messages if m.get_type() == "NAMED_VALUE_INT" and m.name == "CAM_DROP"]
    restarts = [m.value for m in messages if m.get_type() == "NAMED_VALUE_INT" and m.name == "CAM_RESTRT"]
    assert len(drops) >= 2 and restarts, "no camera counters (NAMED_VALUE_INT CAM_DROP, CAM_RESTRT)"
    # Frames the driver dropped between the first and the last report.
    dropped = drops[-1].value - drops[0].value
    dropped_share = dropped / ((drops[-1].time_boot_ms - drops[0].time_boot_ms) * 1e-3 * FPS)
    delivered = sum(frames)
    print(f"\nvivid {name} ({px:+.0f} px/frame) on the emulated board, {WIDTH}x{HEIGHT} GREY, "
          f"{len(flowing)} messages over {span:.1f} s ({delivered / span:.1f} frames/s integrated): "
          f"integrated_y rate {rate_y:.4f} rad/s (expected {expected:.4f}, ratio {rate_y / expected:.4f}), "
          f"integrated_x rate {rate_x:.5f} rad/s; median {median:+.2f} px/frame, "
          f"{100 * close:.1f} % of messages within 10 % of {px:+.0f} px/frame "
          f"({sum(n > 1 for n in off)} of the {len(off)} others span dropped frames); "
          f"{100 * dropped_share:.1f} % of the frames dropped by the driver "
          f"(CAM_DROP +{dropped}), CAM_RESTRT {restarts[-1]}; one-frame messages span "
          f"{single[0] / 1e3:.1f}-{single[-1] / 1e3:.1f} ms")
    # Per frame the flow is the pattern's motion; over the run the few
    # messages that miss (most of them across frames the driver dropped,
    # more motion than a frame's) may take up to 10 % off the sum.
    assert abs(median / px - 1) < 0.02, "flow per frame off the pattern's motion"
    assert close > 0.9, "messages off the pattern's motion"
    assert abs(rate_y / expected - 1) < 0.1, "flow rate off the pattern's by more than 10 %"
    assert abs(rate_x) < 0.1 * abs(expected), "flow across the motion"
    assert abs(beats - SECONDS) <= 3, f"{beats} HEARTBEATs in {SECONDS} s"
    # What the operator sees of the camera: no drop storm, no restarts
    # beyond one stall (the emulator shares two cores with other jobs).
    assert dropped_share < 0.3, "a drop storm"
    assert restarts[-1] <= 1
    sensor = [m for m in flowing if m.sensor_id != 77 or m.distance != -1]
    assert not sensor, "sensor_id 77, no distance (no sonar)"
    assert math.isnan(flowing[0].integrated_xgyro), "no gyro on the emulated board"
    assert re.search(r"flow: 1 message per \d+ frames", "\n".join(texts))
