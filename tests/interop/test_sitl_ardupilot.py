"""piflowd against ArduCopter SITL (master 90700977, whose MAVLink flow
driver is the one of every 4.6.x release): piflowd on SERIAL2 (udpin; the
SITL's udpclient talks to it), FLOW_TYPE 5 and RNGFND1_TYPE 10 (MAVLink),
EKF3 on flow for horizontal velocity. A second link of piflowd sends the
same messages to the test, which compares them with what ArduPilot reports
on its GCS link: its own flow rate (OPTICAL_FLOW flow_rate_x/y), SYS_STATUS,
prearm results and EKF3's velocity.

That driver keeps `rate = mean(flow_x of the messages since its last
update) × (arrival of the newest − arrival of the newest before)` and
reports that rate unchanged (FLOW_ORIENT_YAW 0, FLOW_FXSCALER 0) as
flow_rate_x/y: same axes and signs as flow_x/y, whose axes and signs are
OPTICAL_FLOW_RAD's. The tests take no convention for granted: a sign or
axis swap shows as a negative or zero slope.

Runs when the ArduCopter binary is at ../shared/sitl/ or ARDUPILOT_SITL=
names it (gzipped or not; copter.parm beside it or in ../shared/sitl/);
skipped otherwise."""

import bisect
import re
import time

import pytest
from pymavlink import mavutil

from sitl import ARDUPILOT_ARCHIVE, SIZE, ArduCopter, SensorListener, free_udp_port, piflowd, sitl_file, slope_and_corr

MAV = mavutil.mavlink
FLOW_BIT = MAV.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW  # 0x40
RANGE_BIT = MAV.MAV_SYS_STATUS_SENSOR_LASER_POSITION  # 0x100: downward rangefinder
# Set, then reboot (they create the drivers and the parameters below).
BEFORE_REBOOT = {
    "SERIAL2_PROTOCOL": 2,
    "FLOW_TYPE": 5,
    "RNGFND1_TYPE": 10,
    # Flow-only navigation: no horizontal position source, velocity from
    # flow, height from the barometer.
    "EK3_SRC1_POSXY": 0,
    "EK3_SRC1_VELXY": 5,
    "EK3_SRC1_POSZ": 1,
    "EK3_SRC1_VELZ": 0,
}
AFTER_REBOOT = {"RNGFND1_ORIENT": 25, "RNGFND1_MIN": 0.3, "RNGFND1_MAX": 5}
# Messages of ArduPilot's GCS stream, Hz.
STREAMS = {
    MAV.MAVLINK_MSG_ID_OPTICAL_FLOW: 200,
    MAV.MAVLINK_MSG_ID_SYS_STATUS: 5,
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10,
}
# EKF3 ignores flow below 0.5 m above ground.
ALTITUDE = 1.0
STILL = f"sim:squares,altitude={ALTITUDE},rest=60,size={SIZE}"
MOVING = f"sim:squares,altitude={ALTITUDE},rest=0,size={SIZE}"
# Messages per comparison (0.5 s at 20 Hz).
GROUP = 10
FLOW_WORDS = re.compile(r"flow|rangefinder|rngfnd", re.IGNORECASE)


@pytest.fixture(scope="module")
def copter(tmp_path_factory):
    """ArduCopter SITL set up for a MAVLink flow sensor and rangefinder."""
    archive = sitl_file("ARDUPILOT_SITL", ARDUPILOT_ARCHIVE)
    work = tmp_path_factory.mktemp("arducopter")
    sitl = ArduCopter(archive, work, free_udp_port())
    try:
        sitl.connect()
        for name, value in BEFORE_REBOOT.items():
            sitl.set_param(name, value)
        sitl.reboot()
        for name, value in AFTER_REBOOT.items():
            sitl.set_param(name, value)
        for msg, hz in STREAMS.items():
            sitl.stream(msg, hz)
        yield sitl
    finally:
        sitl.stop()


class Flight:
    """piflowd wired to the copter's SERIAL2 for `seconds`, with a second
    link to the test; `at(s)` waits until s seconds after its start."""

    def __init__(self, copter, log, source, seconds):
        self.copter = copter
        self.port = free_udp_port()
        self.sensor = SensorListener(self.port)
        self.start = time.monotonic()
        self.seconds = seconds
        self.daemon = piflowd([f"--source={source}", f"--link=udpin:127.0.0.1:{copter.sensor_port}",
                               f"--link=udpout:127.0.0.1:{self.port}"], log, seconds)

    def at(self, s):
        time.sleep(max(0.0, self.start + s - time.monotonic()))

    def finish(self):
        try:
            assert self.daemon.wait(self.seconds + 20) == 0, self.daemon.text()
        finally:
            self.daemon.stop()
            self.sensor.stop()
        self.end = time.monotonic()

    def own(self, name, since):
        """ArduPilot's own `name` messages (not the ones it forwards from
        piflowd) received from `since` s after the start."""
        sysid = self.copter.sysid
        return [(t, m) for t, m in self.copter.rec.of_type(name, self.start + since)
                if m.get_srcSystem() == sysid and t <= self.end]


def prearm_failures(copter, flight):
    """MAV_CMD_RUN_PREARM_CHECKS; the flow- or rangefinder-related
    'PreArm:' texts that follow (and any that came during the flight)."""
    since = time.monotonic() - flight.start
    result = copter.command(MAV.MAV_CMD_RUN_PREARM_CHECKS)
    assert result == MAV.MAV_RESULT_ACCEPTED, result
    time.sleep(2.0)
    texts = [m.text for _, m in copter.rec.of_type("STATUSTEXT", flight.start)
             if m.get_srcSystem() == copter.sysid]
    failures = [t for t in texts if t.startswith("PreArm") and FLOW_WORDS.search(t)]
    return failures and f"{failures} (checks run at {since:.0f} s; all STATUSTEXT: {texts})"


def assert_sensors_healthy(flight, since):
    status = flight.own("SYS_STATUS", since)
    assert len(status) > 5, "no SYS_STATUS from ArduPilot"
    for bit, what in ((FLOW_BIT, "optical flow"), (RANGE_BIT, "downward rangefinder")):
        bad = [m for _, m in status
               if not (m.onboard_control_sensors_present & m.onboard_control_sensors_enabled
                       & m.onboard_control_sensors_health & bit)]
        assert not bad, f"{what} not present+enabled+healthy in {len(bad)} of {len(status)} SYS_STATUS"


def assert_flow_measured(flight):
    rad = [m for _, m in flight.sensor.of_type("OPTICAL_FLOW_RAD")]
    assert rad, "piflowd sent no OPTICAL_FLOW_RAD on the test's link (a link that sent no HEARTBEAT)"
    good = [m for m in rad if m.quality > 0]
    assert len(good) > 0.8 * len(rad) > 0, f"piflowd tracked {len(good)} of {len(rad)} messages"


def test_still_scene_keeps_ekf3_still(copter, tmp_path):
    """A still scene at 1 m (image noise only): EKF3, with flow as its only
    horizontal velocity source, keeps the velocity below 0.1 m/s."""
    f = Flight(copter, tmp_path / "piflowd.log", STILL, 30)
    try:
        f.at(20)
        failures = prearm_failures(copter, f)
    finally:
        f.finish()
    assert_flow_measured(f)
    # EKF3 re-acquires the flow within a few seconds of the sensor's start.
    assert_sensors_healthy(f, since=5)
    assert not failures, failures
    vel = [(t - f.start, m.vx, m.vy) for t, m in f.own("LOCAL_POSITION_NED", 5)]
    assert len(vel) > 100, len(vel)
    worst = max(max(abs(vx), abs(vy)) for _, vx, vy in vel)
    print(f"ArduPilot still scene at {ALTITUDE} m: EKF3 |vx|,|vy| max {worst:.3f} m/s over {len(vel)} samples")
    texts = [m.text for _, m in f.own("STATUSTEXT", 0)]
    assert not [t for t in texts if "stopped aiding" in t], texts
    assert worst < 0.1


def on_our_clock(echo):
    """ArduPilot's OPTICAL_FLOW stamped with its own send time: time_usec
    holds its milliseconds since boot (GCS_MAVLINK::send_opticalflow),
    mapped onto our clock by the lower envelope of (receive − send), which
    follows the TCP link's fastest deliveries and the small rate difference
    of the two clocks."""
    sent = [m.time_usec * 1e-3 for _, m in echo]
    delay = [r - s for (r, _), s in zip(echo, sent)]
    chunks = 10
    n = len(echo)
    low = [min(range(k * n // chunks, (k + 1) * n // chunks), key=delay.__getitem__) for k in range(chunks)]
    slope, _ = slope_and_corr([sent[i] for i in low], [delay[i] for i in low])
    base = sum(delay[i] - slope * sent[i] for i in low) / chunks
    return [(s + base + slope * s, m) for s, (_, m) in zip(sent, echo)]


def updates(echo):
    """ArduPilot's flow updates: its echoed state changes when a message
    came in, and holds until the next (a repeated value is one update).
    [(time the update was first seen, flow_rate_x, flow_rate_y)]."""
    out = []
    for t, m in echo:
        if not out or (m.flow_rate_x, m.flow_rate_y) != out[-1][1:]:
            out.append((t, m.flow_rate_x, m.flow_rate_y))
    return out


def groups(sensor, echo, size):
    """Per `size` consecutive OPTICAL_FLOW_RAD of piflowd: its rate (Σ
    integrated ÷ Σ integration_time) and ArduPilot's for the same messages:
    the mean of its updates (one per message it consumed, a few ms after
    the arrival) seen from halfway between the group's first message and
    the one before to halfway between the last and the one after, which
    leaves room for ArduPilot's clock jitter (its send times on our clock
    scatter by some 10 ms), x and y. The mean over updates, not over time,
    is what EKF3 gets: one sample per update."""
    seen = updates(echo)
    st = [t for t, _, _ in seen]
    rx = [t for t, _ in sensor]
    out = []
    for i in range(1, len(sensor) - size, size):
        ours = [m for _, m in sensor[i:i + size]]
        a, b = (rx[i - 1] + rx[i]) / 2, (rx[i + size - 1] + rx[i + size]) / 2
        theirs = seen[bisect.bisect_left(st, a):bisect.bisect_left(st, b)]
        span = sum(m.integration_time_us for m in ours) * 1e-6
        if theirs and span > 0:
            out.append((
                sum(m.integrated_x for m in ours) / span, sum(m.integrated_y for m in ours) / span,
                sum(u[1] for u in theirs) / len(theirs), sum(u[2] for u in theirs) / len(theirs),
            ))
    return out


def test_echoed_flow_rate_matches_piflowd(copter, tmp_path):
    """A moving rig at 1 m: the flow rate ArduPilot computed from our
    OPTICAL_FLOW equals piflowd's own (slope 1 ± 0.05, correlation ≥ 0.95,
    both axes), flow and rangefinder healthy, no flow prearm failure."""
    f = Flight(copter, tmp_path / "piflowd.log", MOVING, 30)
    try:
        f.at(20)
        failures = prearm_failures(copter, f)
    finally:
        f.finish()
    assert_flow_measured(f)
    assert_sensors_healthy(f, since=5)
    assert not failures, failures
    sensor = f.sensor.of_type("OPTICAL_FLOW_RAD")
    echo = f.own("OPTICAL_FLOW", 0)
    assert len(echo) > 500, f"ArduPilot echoed {len(echo)} OPTICAL_FLOW"
    echo = on_our_clock(echo)
    # Leave out the first 2 s (ArduPilot takes the new sensor) and the last.
    sensor = [(t, m) for t, m in sensor if sensor[0][0] + 2 <= t <= sensor[-1][0] - 1]
    rows = groups(sensor, echo, GROUP)
    print(f"ArduPilot: {len(echo)} OPTICAL_FLOW echoed, {len(updates(echo))} flow updates seen, "
          f"{len(sensor)} OPTICAL_FLOW_RAD from piflowd")
    xs, ys = ([r[a] for r in rows] for a in (0, 1))
    ex, ey = ([r[a] for r in rows] for a in (2, 3))
    (sx, cx), (sy, cy) = slope_and_corr(xs, ex), slope_and_corr(ys, ey)
    print(f"ArduPilot echoed flow_rate vs piflowd rate at {ALTITUDE} m ({len(rows)} groups of {GROUP} messages): "
          f"x slope {sx:.3f} corr {cx:.4f}, y slope {sy:.3f} corr {cy:.4f}; "
          f"piflowd |rate| up to {max(map(abs, xs + ys)):.2f} rad/s")
    assert abs(sx - 1) <= 0.05 and cx >= 0.95, ("x", sx, cx)
    assert abs(sy - 1) <= 0.05 and cy >= 0.95, ("y", sy, cy)
