"""What piflowd sends depends on the autopilot it hears: PX4 reads
OPTICAL_FLOW_RAD, ArduPilot OPTICAL_FLOW (its 4.6 driver only flow_x/y,
taken as rate = flow_x × the time between message arrivals), both
DISTANCE_SENSOR. A pymavlink peer plays the autopilot with its HEARTBEAT."""

import threading
import time

from pymavlink.dialects.v20 import common as mav

from conftest import collect, free_udp_port, gcs


def of_type(msgs, name):
    return [m for m in msgs if m.get_type() == name]


def types(msgs):
    return {m.get_type() for m in msgs} & {"OPTICAL_FLOW_RAD", "OPTICAL_FLOW", "DISTANCE_SENSOR"}


class Autopilot:
    """Sends the HEARTBEAT of an autopilot at 2 Hz from `conn`."""

    def __init__(self, conn, autopilot):
        self.conn, self.autopilot = conn, autopilot
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        while not self.stop.is_set():
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, self.autopilot, 0, 0, mav.MAV_STATE_ACTIVE)
            self.stop.wait(0.5)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


def start(daemon_factory, dataset, seconds, extra=()):
    port = free_udp_port()
    conn = gcs(port)
    conn.mav.srcSystem, conn.mav.srcComponent = 1, 1
    d = daemon_factory([f"--source=replay:{dataset}", f"--link=udpout:127.0.0.1:{port}", *extra], duration=seconds)
    return d, conn


def first_heartbeat_reply(conn):
    """Waits for the daemon's first message, so the peer's replies reach it."""
    assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None


def test_unknown_then_ardupilot(daemon_factory, datasets):
    d, conn = start(daemon_factory, datasets["flight"], 6.0)
    first_heartbeat_reply(conn)
    before = collect(conn, 1.5)
    assert types(before) == {"OPTICAL_FLOW_RAD", "OPTICAL_FLOW", "DISTANCE_SENSOR"}, "nothing heard: everything"
    with Autopilot(conn, mav.MAV_AUTOPILOT_ARDUPILOTMEGA):
        settling = collect(conn, 0.5)
        after = collect(conn, 3.0)
    assert d.wait() == 0, d.stderr
    assert types(after) == {"OPTICAL_FLOW", "DISTANCE_SENSOR"}, types(after)
    texts = [m.text for m in before + settling + after if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("autopilot: ArduPilot (system 1) on udpout:") for t in texts), texts

    # What ArduPilot's 4.6 driver computes from each message: flow_x × the
    # interval since the previous arrival. Summed over the run it must give
    # the rate sent in flow_rate_x/y (the newer driver's field), to within
    # the rounding the encoder carries over (one count: one interval, rad/s).
    flow = of_type(after, "OPTICAL_FLOW")
    for axis in ("x", "y"):
        seen = sum(getattr(b, "flow_" + axis) * (b._rx_us - a._rx_us) * 1e-6 for a, b in zip(flow, flow[1:]))
        sent = sum(getattr(b, "flow_rate_" + axis) for b in flow[1:])
        moved = sum(abs(getattr(b, "flow_rate_" + axis)) for b in flow[1:])
        print(f"ARDUPILOT flow_{axis}: driver sum {seen:.3f} rad/s vs flow_rate sum {sent:.3f} (|sum| {moved:.3f})")
        assert moved > 1.0, "the rig moves on this axis"
        assert abs(seen - sent) < 0.05 * moved + 1 / 15, (axis, seen, sent)


def test_px4_gets_what_it_reads_and_the_mask_overrides(daemon_factory, datasets):
    d, conn = start(daemon_factory, datasets["squares"], 4.0)
    first_heartbeat_reply(conn)
    with Autopilot(conn, mav.MAV_AUTOPILOT_PX4):
        collect(conn, 1.0)
        px4 = collect(conn, 2.0)
    assert d.wait() == 0, d.stderr
    assert types(px4) == {"OPTICAL_FLOW_RAD", "DISTANCE_SENSOR"}, types(px4)

    d, conn = start(daemon_factory, datasets["squares"], 4.0, ["--set=LINK_MSG_MASK=3"])
    first_heartbeat_reply(conn)
    with Autopilot(conn, mav.MAV_AUTOPILOT_PX4):
        collect(conn, 1.0)
        masked = collect(conn, 2.0)
    assert d.wait() == 0, d.stderr
    assert types(masked) == {"OPTICAL_FLOW_RAD", "OPTICAL_FLOW"}, types(masked)
    # Not ArduPilot: flow_x/y in the spec's deci-pixels (angle × f × 10).
    rad = {m.time_usec: m for m in of_type(masked, "OPTICAL_FLOW_RAD")}
    pairs = [(f, rad[f.time_usec]) for f in of_type(masked, "OPTICAL_FLOW") if f.time_usec in rad]
    assert len(pairs) > 10
    for f, r in pairs:
        assert abs(f.flow_x - r.integrated_x * 532 * 10) <= 1.0 + 0.02 * abs(f.flow_x), (f, r)


def test_forced_autopilot_ignores_heartbeats(daemon_factory, datasets):
    d, conn = start(daemon_factory, datasets["squares"], 3.0, ["--set=LINK_AUTOPILOT=1"])
    first_heartbeat_reply(conn)
    with Autopilot(conn, mav.MAV_AUTOPILOT_ARDUPILOTMEGA):
        msgs = collect(conn, 2.0)
    assert d.wait() == 0, d.stderr
    assert types(msgs) == {"OPTICAL_FLOW_RAD", "DISTANCE_SENSOR"}, types(msgs)


def test_each_link_gets_what_its_autopilot_reads(daemon_factory, datasets):
    """The autopilot's link is trimmed to what it reads; a second link on
    which no autopilot speaks (a ground station, a logger) keeps everything."""
    port_ap, port_gcs = free_udp_port(), free_udp_port()
    ap, ground = gcs(port_ap), gcs(port_gcs)
    ap.mav.srcSystem, ap.mav.srcComponent = 1, 1
    d = daemon_factory(
        [f"--source=replay:{datasets['squares']}", f"--link=udpout:127.0.0.1:{port_ap}",
         f"--link=udpout:127.0.0.1:{port_gcs}"],
        duration=4.0,
    )
    first_heartbeat_reply(ap)
    on_ground = []
    with Autopilot(ap, mav.MAV_AUTOPILOT_PX4):
        collect(ap, 1.0)
        while ground.recv_match(blocking=False) is not None:  # before the detection
            pass
        reader = threading.Thread(target=lambda: on_ground.extend(collect(ground, 1.5)))
        reader.start()
        on_ap = collect(ap, 1.5)
        reader.join()
    assert d.wait() == 0, d.stderr
    assert types(on_ap) == {"OPTICAL_FLOW_RAD", "DISTANCE_SENSOR"}, types(on_ap)
    assert types(on_ground) == {"OPTICAL_FLOW_RAD", "OPTICAL_FLOW", "DISTANCE_SENSOR"}, types(on_ground)
