"""The sensor runs the path that is measured: one dataset through piflowd
(replay source, OPTICAL_FLOW_RAD read back with pymavlink) and through
`piflow replay` (the per-frame estimates `piflow eval` scores). Every
message must carry exactly the sum of the replayed frames it covers."""

import csv
import math
import subprocess

from conftest import PIFLOW, collect, free_udp_port, gcs

SECONDS = 5.0


def replayed_frames(dataset, out):
    subprocess.run([str(PIFLOW), "replay", str(dataset), "--out", str(out)], check=True,
                   capture_output=True)
    with open(out) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def expected_window(frames):
    """What the daemon's accumulator makes of `frames` (FLOW_MIN_QUAL 1)."""
    used = [f for f in frames if f["quality"] >= 1]
    gyro = [sum(f[f"gyro_{a}"] for f in used) for a in "xyz"]
    return {
        "integration_time_us": sum(int(f["dt_us"]) for f in used),
        "integrated_x": sum(f["flow_x"] for f in used),
        "integrated_y": sum(f["flow_y"] for f in used),
        "gyro": gyro,
        "quality": int(sum(f["quality"] for f in frames) // len(frames)),
        "distance": frames[-1]["range_m"],
    }


def test_every_message_is_the_sum_of_the_evaluated_frames(daemon_factory, datasets, tmp_path):
    dataset = datasets["squares"]
    frames = replayed_frames(dataset, tmp_path / "replay.csv")
    by_time = {int(f["t_us"]): i for i, f in enumerate(frames)}

    port = free_udp_port()
    conn = gcs(port)
    d = daemon_factory([f"--source=replay:{dataset}", f"--link=udpout:127.0.0.1:{port}"],
                       duration=SECONDS)
    msgs = [m for m in collect(conn, SECONDS + 0.5) if m.get_type() == "OPTICAL_FLOW_RAD"]
    assert d.wait() == 0, d.stderr
    conn.close()

    anchors = d.time_offsets()
    assert len(anchors) == 1, f"the replay was re-anchored: {anchors}"
    source_us, monotonic_us = anchors[0]
    offset = monotonic_us - source_us

    compared = 0
    first = 0  # index of the first frame not yet covered by a message
    for m in msgs:
        last = by_time.get(m.time_usec - offset)
        if last is None:
            # A window without frames carries the send time and nothing else.
            assert m.integration_time_us == 0 and m.quality == 0, m
            continue
        window = frames[first:last + 1]
        first = last + 1
        assert window, m
        want = expected_window(window)
        assert m.integration_time_us == want["integration_time_us"], (m, window)
        assert m.quality == want["quality"], (m, window)
        for field in ("integrated_x", "integrated_y"):
            assert math.isclose(getattr(m, field), want[field], rel_tol=1e-5, abs_tol=1e-7), field
        got_gyro = (m.integrated_xgyro, m.integrated_ygyro, m.integrated_zgyro)
        for got, expect in zip(got_gyro, want["gyro"]):
            assert math.isclose(got, expect, rel_tol=1e-5, abs_tol=1e-7), (got_gyro, want["gyro"])
        assert math.isclose(m.distance, want["distance"], rel_tol=1e-6), (m.distance, window[-1])
        compared += 1
    # 5 s at 20 Hz, minus start-up: most messages carry frames.
    assert compared >= 60, f"only {compared} messages compared"
    # The replay covered the frames the daemon sent, in the same order.
    assert first > 100
