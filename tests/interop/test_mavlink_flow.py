"""piflowd's outgoing messages, decoded by pymavlink and checked against the
simulator's ground truth: every message type, fields, units, signs, rates,
and the latency from a frame's timestamp to the message carrying it."""

import bisect
import math

from conftest import collect, free_udp_port, gcs, read_truth

# BFLOW_RATE 20 at 30 fps: one message per 2 frames.
FLOW_RATE_HZ = 15.0


def run_replay(daemon_factory, dataset, seconds=4.0, extra=()):
    port = free_udp_port()
    conn = gcs(port)
    d = daemon_factory(
        [f"--source=replay:{dataset}", f"--link=udpout:127.0.0.1:{port}", *extra],
        duration=seconds,
    )
    msgs = collect(conn, seconds + 0.5)
    assert d.wait() == 0, d.stderr
    conn.close()
    return d, msgs


def of_type(msgs, name):
    return [m for m in msgs if m.get_type() == name]


def test_every_message_decodes_with_wire_conventions(daemon_factory, datasets):
    d, msgs = run_replay(daemon_factory, datasets["squares"])
    types = {m.get_type() for m in msgs}
    for t in ("HEARTBEAT", "OPTICAL_FLOW_RAD", "OPTICAL_FLOW", "DISTANCE_SENSOR"):
        assert t in types, f"no {t}; got {types}"
    for m in msgs:
        assert (m.get_srcSystem(), m.get_srcComponent()) == (81, 50)
    hb = of_type(msgs, "HEARTBEAT")
    assert 3 <= len(hb) <= 5, "HEARTBEAT at 1 Hz"
    assert all(h.autopilot == 8 for h in hb), "MAV_AUTOPILOT_INVALID"
    assert all(h.type == 18 for h in hb), "MAV_TYPE_ONBOARD_CONTROLLER"

    rad = of_type(msgs, "OPTICAL_FLOW_RAD")
    flow = of_type(msgs, "OPTICAL_FLOW")
    dist = of_type(msgs, "DISTANCE_SENSOR")
    span = (rad[-1]._rx_us - rad[0]._rx_us) / 1e6
    rate = (len(rad) - 1) / span
    assert abs(rate - FLOW_RATE_HZ) < 1.5, f"OPTICAL_FLOW_RAD at {rate:.1f} Hz"
    assert abs(len(flow) - len(rad)) <= 1
    # DISTANCE_SENSOR once per sonar reading (10 Hz, minus dropouts), so an
    # autopilot fuses each reading once.
    valid = [m for m in dist if m.signal_quality == 100]
    stamps = [m.time_boot_ms for m in valid]
    assert len(stamps) == len(set(stamps)), "a reading was sent twice"
    assert 0.6 * 10 * span <= len(valid) <= 10 * span + 2, (len(valid), span)

    good = [m for m in rad if m.quality > 0]
    assert len(good) > 0.8 * len(rad), "squares on grass at nominal noise tracks"
    for m in rad:
        assert m.sensor_id == 77
        # 30 fps at BFLOW_RATE 20: two frames per message (the first may
        # carry one; a frame under FLOW_MIN_QUAL is not integrated).
        if m.quality > 0:
            assert 30_000 <= m.integration_time_us <= 70_000, m.integration_time_us
            assert all(math.isfinite(v) for v in (m.integrated_xgyro, m.integrated_ygyro, m.integrated_zgyro))
            # Sonar dropouts and no-target readings (5 m) are sent as unknown.
            assert m.distance == -1 or 0.30 <= m.distance <= 0.60, m.distance
            assert m.distance == -1 or m.time_delta_distance_us < 500_000
    for m in flow:
        assert m.sensor_id == 77
        if m.quality > 0:
            assert m.ground_distance == -1 or 0.30 <= m.ground_distance <= 0.60
    known = [m for m in rad if m.distance > 0]
    assert len(known) > 0.8 * len(rad)
    for m in dist:
        assert (m.orientation, m.type) == (25, 1), "downward ultrasound"
        assert (m.min_distance, m.max_distance) == (30, 500)
        assert m.id == 77
        if m.signal_quality == 100:
            assert 30 <= m.current_distance <= 60
        else:
            assert (m.signal_quality, m.current_distance) == (1, 0)


def window_truth(truth, times, t_start, t_end):
    """Mean truth over the frames in (t_start, t_end]."""
    i = bisect.bisect_right(times, t_start)
    j = bisect.bisect_right(times, t_end)
    rows = truth[i:j]
    if not rows:
        return None
    return {k: sum(r[k] for r in rows) / len(rows) for k in ("vx", "vy", "altitude", "yaw_rate")}


def slope_and_corr(xs, ys):
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    syy = sum((y - my) ** 2 for y in ys)
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys))
    return sxy / sxx, sxy / math.sqrt(sxx * syy)


def paired(daemon_factory, dataset, seconds=6.0):
    """(message, truth over its window) for every integrated OPTICAL_FLOW_RAD
    and the OPTICAL_FLOW sent with it."""
    d, msgs = run_replay(daemon_factory, dataset, seconds)
    anchors = d.time_offsets()
    assert len(anchors) == 1, f"source re-anchored: {anchors}"
    src0, mono0 = anchors[0]
    truth = read_truth(dataset)
    times = [r["t_us"] for r in truth]
    flows = {m.time_usec: m for m in of_type(msgs, "OPTICAL_FLOW")}
    out = []
    for m in of_type(msgs, "OPTICAL_FLOW_RAD"):
        if m.quality == 0 or m.integration_time_us == 0:
            continue
        t_end = m.time_usec - mono0 + src0
        w = window_truth(truth, times, t_end - m.integration_time_us, t_end)
        if w is not None:
            out.append((m, flows.get(m.time_usec), w))
    assert len(out) > 40
    return out


def test_translation_signs_and_scale_against_truth(daemon_factory, datasets):
    """MAVLink: motion along +x gives positive integrated_y, motion along +y
    negative integrated_x; angle = v·T/h after removing the rotation measured
    by the gyro (flight: the table trajectories never move sideways in the
    sensor frame within a few seconds)."""
    pairs = paired(daemon_factory, datasets["flight"])
    T = [m.integration_time_us * 1e-6 for m, _, _ in pairs]
    exp_y = [w["vx"] * t / w["altitude"] for (_, _, w), t in zip(pairs, T)]
    exp_x = [-w["vy"] * t / w["altitude"] for (_, _, w), t in zip(pairs, T)]
    got_x = [m.integrated_x - m.integrated_xgyro for m, _, _ in pairs]
    got_y = [m.integrated_y - m.integrated_ygyro for m, _, _ in pairs]
    sx, cx = slope_and_corr(exp_x, got_x)
    sy, cy = slope_and_corr(exp_y, got_y)
    print(f"integrated_x: slope {sx:.3f} corr {cx:.3f}; integrated_y: slope {sy:.3f} corr {cy:.3f}")
    assert 0.85 < sx < 1.15 and cx > 0.9
    assert 0.85 < sy < 1.15 and cy > 0.9

    # OPTICAL_FLOW: the same (uncompensated) angles as rates in rad/s, and
    # the metric velocity in m/s.
    both = [(m, f, w) for m, f, w in pairs if f is not None and f.quality > 0]
    for axis, gyro, key, sign in (("x", "integrated_xgyro", "vy", -1), ("y", "integrated_ygyro", "vx", 1)):
        got = [getattr(f, "flow_rate_" + axis) - getattr(m, gyro) / (m.integration_time_us * 1e-6) for m, f, _ in both]
        exp = [sign * w[key] / w["altitude"] for _, _, w in both]
        s, c = slope_and_corr(exp, got)
        print(f"flow_rate_{axis}: slope {s:.3f} corr {c:.3f}")
        assert 0.85 < s < 1.15 and c > 0.9, (axis, s, c)
    flow = [(f, w) for _, f, w in both]
    for axis, key in (("flow_comp_m_x", "vx"), ("flow_comp_m_y", "vy")):
        s, c = slope_and_corr([w[key] for _, w in flow], [getattr(f, axis) for f, _ in flow])
        print(f"{axis}: slope {s:.3f} corr {c:.3f}")
        # Metric velocity also carries the sonar's noise at 1-3 m: looser.
        assert 0.8 < s < 1.2 and c > 0.8, (axis, s, c)


def test_rotation_matches_gyro(daemon_factory, datasets):
    """Flight with roll/pitch wobble: flow minus the translational part equals
    the gyro angle (pure rotation gives integrated_x ≈ integrated_xgyro), and
    integrated_zgyro follows the true yaw rate (hover-yaw)."""
    pairs = paired(daemon_factory, datasets["flight"])
    rot_x = [m.integrated_x + w["vy"] * m.integration_time_us * 1e-6 / w["altitude"] for m, _, w in pairs]
    rot_y = [m.integrated_y - w["vx"] * m.integration_time_us * 1e-6 / w["altitude"] for m, _, w in pairs]
    sx, cx = slope_and_corr([m.integrated_xgyro for m, _, _ in pairs], rot_x)
    sy, cy = slope_and_corr([m.integrated_ygyro for m, _, _ in pairs], rot_y)
    print(f"rotation x: slope {sx:.3f} corr {cx:.3f}; y: slope {sy:.3f} corr {cy:.3f}")
    assert 0.7 < sx < 1.3 and cx > 0.7
    assert 0.7 < sy < 1.3 and cy > 0.7

    pairs = paired(daemon_factory, datasets["hover-yaw"])
    s, c = slope_and_corr(
        [w["yaw_rate"] * m.integration_time_us * 1e-6 for m, _, w in pairs],
        [m.integrated_zgyro for m, _, _ in pairs],
    )
    print(f"zgyro vs true yaw: slope {s:.3f} corr {c:.3f}")
    assert 0.9 < s < 1.1 and c > 0.95


def test_gyro_off_sends_nan_and_steady_rate(daemon_factory, datasets):
    d, msgs = run_replay(daemon_factory, datasets["squares"], 3.0, ["--set=GYRO_ENABLE=0", "--set=BFLOW_RATE=10"])
    rad = of_type(msgs, "OPTICAL_FLOW_RAD")
    rate = (len(rad) - 1) / ((rad[-1]._rx_us - rad[0]._rx_us) / 1e6)
    assert abs(rate - 10.0) < 1.0, rate
    assert all(math.isnan(m.integrated_xgyro) and math.isnan(m.integrated_zgyro) for m in rad)


def test_no_camera_keeps_heartbeat_and_unknown_distance(daemon_factory):
    port = free_udp_port()
    conn = gcs(port)
    d = daemon_factory([f"--link=udpout:127.0.0.1:{port}"], duration=2.5)
    msgs = collect(conn, 3.0)
    d.wait()
    assert len(of_type(msgs, "HEARTBEAT")) >= 2
    rad = of_type(msgs, "OPTICAL_FLOW_RAD")
    assert len(rad) >= 40, "flow messages keep their rate without a camera"
    assert all(m.quality == 0 and m.integration_time_us == 0 and m.distance == -1 for m in rad)
    assert all(m.current_distance == 0 and m.signal_quality == 1 for m in of_type(msgs, "DISTANCE_SENSOR"))
    assert any(m.get_type() == "STATUSTEXT" and "camera" in m.text for m in msgs)


def test_latency_frame_to_message(daemon_factory, datasets):
    """Time from a frame's timestamp (time_usec, CLOCK_MONOTONIC) to the
    arrival of the message carrying it, measured on the receiving side.
    Messages are frame-synchronous: each covers the same whole number of
    frames (30 fps at BFLOW_RATE 20: 2 frames, 15 Hz, reported) and leaves
    when its last frame is processed."""
    _, msgs = run_replay(daemon_factory, datasets["squares"], 4.0)
    rad = [m for m in of_type(msgs, "OPTICAL_FLOW_RAD") if m.integration_time_us > 0]
    lat = sorted(m._rx_us - m.time_usec for m in rad)
    pct = lambda q: lat[min(len(lat) - 1, int(q * len(lat)))]
    print(f"LATENCY frame->OPTICAL_FLOW_RAD over UDP: p50 {pct(0.5) / 1000:.2f} ms, "
          f"p99 {pct(0.99) / 1000:.2f} ms, max {lat[-1] / 1000:.2f} ms (n={len(lat)})")
    assert all(v >= 0 for v in lat), "message older than its frame timestamp"
    # Processing time only (no waiting for an output tick, which gave a
    # median of 17 ms at 30 fps), with margin for a loaded machine.
    assert pct(0.5) < 8_000, pct(0.5)
    frames = [round(m.integration_time_us / 33_333) for m in rad if m.quality > 0]
    assert frames.count(2) >= len(frames) - 1, frames
    assert any(m.get_type() == "STATUSTEXT" and "1 message per 2 frames, 15.0 Hz at 30.0 fps" in m.text
               for m in msgs), "the output rate is reported"


def test_simulated_rig_in_real_time(daemon_factory):
    """--source sim: renders, emulates the CME and runs the pipeline live."""
    port = free_udp_port()
    conn = gcs(port)
    d = daemon_factory(
        ["--source=sim:hover-yaw,noise=none,size=240x240,fps=20,rest=0", f"--link=udpout:127.0.0.1:{port}"],
        duration=3,
    )
    msgs = collect(conn, 3.5)
    assert d.wait() == 0, d.stderr
    rad = of_type(msgs, "OPTICAL_FLOW_RAD")
    good = [m for m in rad if m.quality > 0]
    assert len(rad) >= 50 and len(good) > 0.7 * len(rad), (len(rad), len(good))
    # Turning in place: gyro z integral follows the turn, flow stays small.
    assert all(math.isfinite(m.integrated_zgyro) for m in good)
    assert max(abs(m.integrated_zgyro) for m in good) > 0.005
    assert all(abs(m.integrated_x - m.integrated_xgyro) < 0.02 for m in good)


def test_sensor_loss_is_flagged_and_rate_holds(daemon_factory, datasets, tmp_path):
    """A dataset whose gyro falls silent for 1 s and whose sonar stops: the
    daemon says so once per change, sends NaN gyro integrals and distance −1,
    and keeps its output rate."""
    import shutil

    src = datasets["squares"]
    broken = tmp_path / "broken"
    shutil.copytree(src, broken)
    gap = (3_000_000, 4_000_000)
    sonar_end = 2_500_000
    for name, keep in (("gyro.csv", lambda t: not gap[0] < t <= gap[1]), ("range.csv", lambda t: t <= sonar_end)):
        lines = (src / name).read_text().splitlines()
        kept = [lines[0]] + [l for l in lines[1:] if keep(int(l.split(",")[0]))]
        (broken / name).write_text("\n".join(kept) + "\n")
    d, msgs = run_replay(daemon_factory, broken, 5.0)
    src0, mono0 = d.time_offsets()[0]
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert [t for t in texts if "gyro" in t] == ["gyro lost: gyro integrals sent as NaN", "gyro back"], texts
    assert [t for t in texts if "sonar" in t] == ["sonar lost: distance unknown (-1)"], texts
    rad = of_type(msgs, "OPTICAL_FLOW_RAD")
    rate = (len(rad) - 1) / ((rad[-1]._rx_us - rad[0]._rx_us) / 1e6)
    assert abs(rate - FLOW_RATE_HZ) < 1.5, rate

    def source_t(m):
        return m.time_usec - mono0 + src0

    in_gap = [m for m in rad if gap[0] + 100_000 < source_t(m) < gap[1] - 100_000]
    assert in_gap and all(math.isnan(m.integrated_xgyro) for m in in_gap)
    after = [m for m in rad if source_t(m) > gap[1] + 200_000]
    assert after and all(math.isfinite(m.integrated_xgyro) for m in after if m.quality > 0)
    late = [m for m in rad if source_t(m) > sonar_end + 600_000]
    assert late and all(m.distance == -1 for m in late)
