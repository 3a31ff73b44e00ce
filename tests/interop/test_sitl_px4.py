"""piflowd against PX4 v1.15.2 SITL (SIH quadrotor, parked): piflowd on an
onboard MAVLink instance, EKF2 told to fuse optical flow and to take its
range from MAVLink DISTANCE_SENSOR. What PX4 made of our messages is read
from its own log (.ulg, every update of the topics below) and compared,
message by message, with what piflowd sent (a second link of piflowd to the
test): EKF2 fuses every flow sample with the rig still (also without image
noise, where consecutive frames are identical) and moving, rejects no
innovation, `vehicle_optical_flow_vel` equals piflowd's metric velocity, and
each sonar reading reaches PX4 once.

Runs when the PX4 archive is at ../shared/sitl/ or PX4_SITL= names it (the
.tar.gz, or a directory holding its px4_sitl/ contents); skipped otherwise."""

import statistics
import time
from collections import Counter

import numpy as np
import pytest

from sitl import PX4_ARCHIVE, SIZE, Px4, SensorListener, free_udp_port, piflowd, sitl_file, slope_and_corr

# Flow from MAVLink, range from MAVLink DISTANCE_SENSOR (SIH's own rangefinder
# off), the log running from boot. The vehicle is parked with the sensor 1 m
# above the ground: EKF2_MIN_RNG is the range it expects on the ground, so
# EKF2's height above ground starts where the sonar says. GPS off: the
# flow is EKF2's only horizontal aid, as on a vehicle that flies on it.
PARAMS = {
    "EKF2_OF_CTRL": 1,
    "EKF2_GPS_CTRL": 0,
    "EKF2_MIN_RNG": 1.0,
    "SYS_HAS_NUM_DIST": 1,
    "SIH_DISTSNSR_OVR": 10000,
    "SENS_FLOW_ROT": 0,
    "SENS_FLOW_MINHGT": 0.3,
    "SENS_FLOW_MAXHGT": 5.0,
    "SENS_FLOW_MAXR": 3.6,
    "SDLOG_MODE": 1,
}
TOPICS = [
    "sensor_optical_flow", "vehicle_optical_flow_vel", "distance_sensor",
    "estimator_status_flags", "estimator_aid_src_optical_flow", "estimator_aid_src_rng_hgt",
]
ALTITUDE = 1.0
# name: (piflowd source, seconds), one piflowd after the other on the same
# udpin port, so PX4 keeps its peer. Without image noise a still rig gives
# identical frames.
RUNS = {
    "still-noiseless": (f"sim:squares,altitude={ALTITUDE},rest=60,noise=none,size={SIZE}", 10),
    "still": (f"sim:squares,altitude={ALTITUDE},rest=60,size={SIZE}", 12),
    "moving": (f"sim:squares,altitude={ALTITUDE},rest=0,size={SIZE}", 25),
}
# PX4 hears piflowd only after its first HEARTBEAT reached piflowd (udpin):
# the first second of each run is lead-in.
LEAD_IN_S = 1.0
MAVLINK_BUS = 6  # device_id bus type of a MAVLink sensor (DeviceBusType_MAVLINK)
LOOK_AHEAD = 5  # samples searched for a message's pair


class Run:
    """One piflowd run: what it sent (with our receive times) and its
    OPTICAL_FLOW_RAD paired with PX4's sensor_optical_flow samples."""

    def __init__(self, name, messages, start, end):
        self.name = name
        self.msgs = [(t, m) for t, m in messages if start <= t <= end]
        self.rad = [(t, m) for t, m in self.msgs if m.get_type() == "OPTICAL_FLOW_RAD"]
        self.flow = {m.time_usec: m for t, m in self.msgs if m.get_type() == "OPTICAL_FLOW"}
        self.pairs = []  # (index into sensor_optical_flow, our rx time, OPTICAL_FLOW_RAD)
        self.window = None  # PX4 time span (µs) of the run, lead-in left out


def px4_windows(log, runs):
    """Each run's PX4 time span (µs), from its first paired sample plus the
    lead-in to its last (PX4 stamps on arrival)."""
    ts = log["sensor_optical_flow"]["timestamp"]
    for r in runs:
        r.window = (float(ts[r.pairs[0][0]]) + LEAD_IN_S * 1e6, float(ts[r.pairs[-1][0]]))


def clock_map(log, runs):
    """PX4 time (µs) as a function of our monotonic time (s), within the
    runs whose samples are all different (not a still rig without noise,
    whose identical messages cannot be told apart): PX4 stamps each
    message on arrival, as we do, so the pairs map one clock onto the other,
    linearly between neighbours (SIH's lockstep clock runs at about wall
    speed, in 4 ms steps, not on a straight line)."""
    s = log["sensor_optical_flow"]
    keys = list(zip(s["pixel_flow[0]"], s["pixel_flow[1]"], s["integration_timespan_us"]))
    once = {k for k, n in Counter(keys).items() if n == 1}
    pts = sorted((t, float(s["timestamp"][i])) for r in runs for i, t, _ in r.pairs if keys[i] in once)
    assert len(pts) > 100, len(pts)
    xs, ys = [t for t, _ in pts], [p for _, p in pts]
    b, a = np.polyfit(xs, ys, 1)
    worst = max(abs(p - (a + b * t)) for t, p in pts)
    print(f"PX4 clock: {b / 1e6:.4f} s per s of ours, {worst / 1000:.1f} ms at most off a straight line "
          f"({len(pts)} messages)")
    return lambda t: float(np.interp(t, xs, ys))


def read_log(path):
    from pyulog import ULog

    ulog = ULog(str(path), TOPICS)
    return {d.name: d.data for d in ulog.data_list if d.multi_id == 0}


def pair_samples(log, runs):
    """Each sensor_optical_flow sample with the OPTICAL_FLOW_RAD it came
    from: same angles and interval (bit-exact float32), in order. A message
    PX4 did not log (the first ones of a run, before PX4's HEARTBEAT reached
    piflowd) is skipped; the search looks a few samples ahead only, so that
    repeated values (a still rig) cannot pair across runs."""
    s = log["sensor_optical_flow"]
    keys = list(zip(s["pixel_flow[0]"], s["pixel_flow[1]"], s["integration_timespan_us"]))
    i = 0
    for run in runs:
        for t, m in run.rad:
            key = (np.float32(m.integrated_x), np.float32(m.integrated_y), m.integration_time_us)
            j = next((j for j in range(i, min(i + LOOK_AHEAD, len(keys))) if keys[j] == key), None)
            if j is not None:
                run.pairs.append((j, t, m))
                i = j + 1
        assert len(run.pairs) > 0.8 * len(run.rad), (
            f"{run.name}: PX4 logged {len(run.pairs)} of the {len(run.rad)} OPTICAL_FLOW_RAD sent")


@pytest.fixture(scope="module")
def px4(tmp_path_factory):
    """PX4 SITL fed by piflowd through RUNS; yields (log, runs) after PX4
    stopped (the log closed)."""
    archive = sitl_file("PX4_SITL", PX4_ARCHIVE)
    pytest.importorskip("pyulog", reason="pyulog (tests/interop/requirements.txt) reads PX4's log")
    work = tmp_path_factory.mktemp("px4")
    sensor_port, peer_port, our_port = free_udp_port(), free_udp_port(), free_udp_port()
    sitl = Px4(archive, work, sensor_port, peer_port, PARAMS, TOPICS)
    rec = None
    spans = []
    try:
        sitl.wait_aligned()
        rec = SensorListener(our_port)
        for name, (source, seconds) in RUNS.items():
            start = time.monotonic()
            d = piflowd([f"--source={source}", f"--link=udpin:127.0.0.1:{peer_port}",
                         f"--link=udpout:127.0.0.1:{our_port}"], work / f"piflowd-{name}.log", seconds)
            try:
                assert d.wait(seconds + 20) == 0, d.text()
            finally:
                d.stop()
            spans.append((name, start, time.monotonic()))
    finally:
        if rec is not None:
            rec.stop()
        ulg = sitl.stop()
    assert ulg is not None, f"PX4 wrote no log:\n{sitl.proc.text()[-3000:]}"
    log = read_log(ulg)
    runs = [Run(name, rec.messages, a, b) for name, a, b in spans]
    pair_samples(log, runs)
    px4_windows(log, runs)
    clock = clock_map(log, runs)
    yield log, {r.name: r for r in runs}, clock


def in_window(ts, window):
    return (ts >= window[0]) & (ts <= window[1])


@pytest.mark.parametrize("name", list(RUNS))
def test_ekf2_fuses_every_flow_sample(px4, name):
    """From the first second of a run on, EKF2 aids with our flow
    (cs_opt_flow), takes every sample (one estimator_aid_src_optical_flow
    update each), fuses each and rejects none."""
    log, runs, _ = px4
    run = runs[name]
    s = log["sensor_optical_flow"]
    samples = int(in_window(s["timestamp"], run.window).sum())
    aid = log["estimator_aid_src_optical_flow"]
    # EKF2 stamps a sample at the middle of its interval minus
    # EKF2_OF_DELAY: the first one or two of the window fall before it.
    sel = in_window(aid["timestamp_sample"], run.window)
    updates = int(sel.sum())
    fused = int(aid["fused"][sel].sum())
    rejected = int(aid["innovation_rejected"][sel].sum())
    ratio = aid["test_ratio[0]"][sel].tolist() + aid["test_ratio[1]"][sel].tolist()
    flags = log["estimator_status_flags"]
    # The flags are published on change: the state at the window's start
    # is the last one before it.
    fsel = in_window(flags["timestamp"], run.window)
    before = np.nonzero(flags["timestamp"] < run.window[0])[0]
    if before.size:
        fsel[before[-1]] = True
    aiding = flags["cs_opt_flow"][fsel]
    aiding, states = int(aiding.sum()), int(aiding.size)
    quality = [m.quality for _, _, m in run.pairs]
    print(f"PX4 {name}: {samples} flow samples, {updates} taken by EKF2, {fused} fused, {rejected} innovations "
          f"rejected, test ratio max {max(ratio, default=float('nan')):.2f}, cs_opt_flow "
          f"{aiding}/{states}, quality median {statistics.median(quality)}")
    assert samples >= 10 * (RUNS[name][1] - LEAD_IN_S - 1), "flow messages at 10 Hz or more"
    assert states > 0 and aiding == states, f"EKF2 aiding with our flow in {aiding} of {states} states"
    assert updates >= samples - 2, f"EKF2 took {updates} of {samples} flow samples"
    assert rejected == 0
    assert fused == updates


def test_flow_velocity_matches_piflowd(px4):
    """vehicle_optical_flow_vel (PX4's flow compensated with our gyro
    integrals, times our range) against piflowd's own metric velocity
    (OPTICAL_FLOW flow_comp_m), message by message."""
    log, runs, _ = px4
    run = runs["moving"]
    vel = log["vehicle_optical_flow_vel"]
    by_sample = {int(t): i for i, t in enumerate(vel["timestamp_sample"])}
    sof = log["sensor_optical_flow"]
    ours, theirs = [], []
    for i, _, m in run.pairs:
        f = run.flow.get(m.time_usec)
        j = by_sample.get(int(sof["timestamp_sample"][i]))
        if f is None or j is None or m.quality == 0:
            continue
        ours.append((f.flow_comp_m_x, f.flow_comp_m_y))
        theirs.append((vel["vel_body[0]"][j], vel["vel_body[1]"][j]))
    assert len(ours) > 0.8 * len(run.pairs), (
        f"{len(ours)} of {len(run.pairs)} messages paired with an OPTICAL_FLOW (flow_comp_m) on the test's "
        f"link and a vehicle_optical_flow_vel")
    for axis in (0, 1):
        s, c = slope_and_corr([o[axis] for o in ours], [float(t[axis]) for t in theirs])
        print(f"PX4 vel_body[{axis}] vs piflowd flow_comp_m: slope {s:.4f} corr {c:.5f} (n={len(ours)})")
        assert abs(s - 1) <= 0.02 and c >= 0.99, (axis, s, c)


def test_each_range_reading_reaches_ekf2_once(px4):
    """Every sonar reading piflowd sent (DISTANCE_SENSOR, one time_boot_ms
    per reading) is one distance_sensor update in PX4 and one range sample in
    EKF2, with the same distance; no reading arrives twice."""
    log, runs, clock = px4
    ds = log["distance_sensor"]
    mav = (ds["device_id"] & 0x7) == MAVLINK_BUS
    rng = log["estimator_aid_src_rng_hgt"]
    # A still rig without image noise sends identical flow messages, which
    # cannot be paired with PX4's to map the clocks; range is independent
    # of the image.
    for run in (runs["still"], runs["moving"]):
        readings = {}
        for t, m in run.msgs:
            if m.get_type() == "DISTANCE_SENSOR" and m.signal_quality > 0:
                readings.setdefault(m.time_boot_ms, (clock(t), m.current_distance / 100))
        inside = sorted(v for v in readings.values() if run.window[0] <= v[0] <= run.window[1])
        assert len(inside) > 5 * (run.window[1] - run.window[0]) / 1e6, "sonar readings at 10 Hz"
        # Counted between midpoints of readings (100 ms apart), far from
        # any reading in either clock; a copy of one would come 50 ms later.
        lo = (inside[0][0] + inside[1][0]) / 2
        hi = (inside[-2][0] + inside[-1][0]) / 2
        sent = [d for t, d in inside if lo < t < hi]
        sel = mav & in_window(ds["timestamp"], (lo, hi))
        got = ds["current_distance"][sel].tolist()
        stamps = rng["timestamp_sample"][in_window(rng["timestamp_sample"], (lo, hi))].tolist()
        print(f"PX4 {run.name}: {len(sent)} sonar readings sent, {len(got)} distance_sensor updates, "
              f"{len(stamps)} EKF2 range samples ({len(set(stamps))} different)")
        assert len(got) == len(sent), (len(got), len(sent))
        assert [round(d * 100) for d in got] == [round(d * 100) for d in sent]
        assert len(stamps) == len(set(stamps)) == len(sent), (len(stamps), len(set(stamps)), len(sent))
