"""Malformed and hostile input on a link: random bytes, truncated frames,
wrong CRCs, oversized datagrams and a request flood are counted and
skipped, and the output rate holds on every link. Also: a serial link on a
pseudo-terminal, as on the board."""

import os
import random
import select
import socket
import time

from pymavlink.dialects.v20 import common as mavlink2

from conftest import collect, free_udp_port, gcs, wait_for

SYS, COMP = 81, 50


# BFLOW_RATE 20 at the datasets' 30 fps: one message per 2 frames.
FLOW_RATE_HZ = 15.0

def frame(msg, seq=0):
    """A MAVLink 2 frame from us (255/190), packed by pymavlink."""
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.seq = seq
    return bytes(msg.pack(mav))


def param_read(name, comp=COMP):
    return mavlink2.MAVLink_param_request_read_message(SYS, comp, name.encode(), -1)


def replies(sock, seconds):
    """Messages received on a raw socket, parsed by pymavlink."""
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    out = []
    end = time.time() + seconds
    while time.time() < end:
        r, _, _ = select.select([sock], [], [], 0.05)
        if not r:
            continue
        data, _ = sock.recvfrom(65536)
        out.extend(m for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")
    return out


def counters(msgs):
    return {m.name: m.value for m in msgs if m.get_type() == "NAMED_VALUE_INT"}


def rate(msgs, t0, t1):
    n = sum(1 for m in msgs if m.get_type() == "OPTICAL_FLOW_RAD" and t0 <= m._rx_us <= t1)
    return n / ((t1 - t0) / 1e6)


def test_hostile_input_is_counted_and_output_rate_holds(daemon_factory, datasets):
    watch_port = free_udp_port()
    watch = gcs(watch_port)
    attack_port = free_udp_port()
    d = daemon_factory(
        [f"--source=replay:{datasets['squares']}", f"--link=udpout:127.0.0.1:{watch_port}",
         f"--link=udpin:127.0.0.1:{attack_port}", "--set=LINK_STAT_PER=1"],
        duration=9,
    )
    assert wait_for(watch, "HEARTBEAT", 3) is not None
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # Room for every reply to the flood below, so that what is missing was
    # dropped by the daemon (and counted), not by our socket.
    big_buffer = getattr(socket, "SO_RCVBUFFORCE", socket.SO_RCVBUF)
    try:
        attacker.setsockopt(socket.SOL_SOCKET, big_buffer, 32 << 20)
    except PermissionError:
        attacker.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 20)
    attacker.bind(("127.0.0.1", 0))
    target = ("127.0.0.1", attack_port)
    rng = random.Random(7)

    # A valid request first: answered on the link it came from, not elsewhere.
    attacker.sendto(frame(param_read("SYS_ID")), target)
    got = replies(attacker, 0.5)
    assert any(m.get_type() == "PARAM_VALUE" and m.param_id == "SYS_ID" for m in got)
    # Every link gets every message: the udpin link streams flow too.
    assert any(m.get_type() == "OPTICAL_FLOW_RAD" for m in got)

    good = frame(param_read("BFLOW_RATE"))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    sent_junk = 0
    for i in range(200):
        junk = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 400)))
        attacker.sendto(junk, target)                       # random bytes
        attacker.sendto(good[: rng.randint(1, len(good) - 1)], target)  # truncated
        attacker.sendto(bytes(bad_crc), target)             # wrong CRC
        sent_junk += len(junk) + len(bad_crc)
        if i % 50 == 0:
            big = bytes([0xFD, 0xFF]) * 30000                # oversized: 60 kB of markers
            attacker.sendto(big, target)
            sent_junk += len(big)
        # Paced so that the kernel's socket buffer does not drop datagrams
        # (those never reach the daemon and cannot be counted by it).
        time.sleep(0.002)
    answered_bad = [m for m in replies(attacker, 0.5) if m.get_type() == "PARAM_VALUE" and m.param_id == "BFLOW_RATE"]
    assert not answered_bad, "a frame with a wrong CRC was answered"

    # A flood of valid requests: more than the queues hold.
    flood = frame(param_read("SYS_ID"))
    for _ in range(5000):
        attacker.sendto(flood, target)
    # Telemetry reaches the attacker too (it is a peer): count the answers.
    flood_replies = [m for m in replies(attacker, 1.0) if m.get_type() == "PARAM_VALUE"]
    assert 0 < len(flood_replies) <= 5000

    backlog = collect(watch, 0.3)  # what queued up in our socket meanwhile
    t_start = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    msgs = collect(watch, 2.0)
    t_end = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    all_msgs = backlog + msgs
    r = rate(msgs, t_start, t_end)
    print(f"OPTICAL_FLOW_RAD rate after the attack: {r:.1f} Hz")
    assert abs(r - FLOW_RATE_HZ) < 2.0, r
    assert not [m for m in all_msgs if m.get_type() == "PARAM_VALUE"], "replies leaked to the other link"
    c = counters(all_msgs)
    print("counters:", c)
    assert c["RX_JUNK_B"] >= sent_junk * 0.95, (c["RX_JUNK_B"], sent_junk)
    assert c["RX_FRAMES"] >= 2, c
    assert c["RX_DROP"] + c["TX_DROP"] > 0 or len(flood_replies) == 5000

    # Still answering afterwards.
    attacker.sendto(frame(param_read("SYS_COMP_ID")), target)
    assert any(m.get_type() == "PARAM_VALUE" and m.param_value == 50 for m in replies(attacker, 1.0))
    d.stop()
    attacker.close()


def test_flow_rate_holds_during_attack(daemon_factory, datasets):
    """The output rate measured while garbage and requests pour in."""
    watch_port = free_udp_port()
    watch = gcs(watch_port)
    attack_port = free_udp_port()
    d = daemon_factory(
        [f"--source=replay:{datasets['squares']}", f"--link=udpout:127.0.0.1:{watch_port}",
         f"--link=udpin:127.0.0.1:{attack_port}"],
        duration=6,
    )
    assert wait_for(watch, "HEARTBEAT", 3) is not None
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(3)
    flood = frame(param_read("SYS_ID"))
    seen = []
    t0 = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    end = time.time() + 3.0
    while time.time() < end:
        for _ in range(20):
            attacker.sendto(bytes(rng.getrandbits(8) for _ in range(64)), ("127.0.0.1", attack_port))
            attacker.sendto(flood, ("127.0.0.1", attack_port))
        seen.extend(collect(watch, 0.01))
    t1 = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    r = rate(seen, t0 + 200_000, t1 - 200_000)
    print(f"OPTICAL_FLOW_RAD rate during the attack: {r:.1f} Hz")
    assert abs(r - FLOW_RATE_HZ) < 2.0, r
    d.stop()
    attacker.close()


def test_serial_link_on_a_pty(daemon_factory, datasets):
    """`serial:` opens a tty in raw mode: HEARTBEAT and OPTICAL_FLOW_RAD come
    out, requests sent into it are answered on it."""
    master, slave = os.openpty()
    path = os.ttyname(slave)
    d = daemon_factory([f"--source=replay:{datasets['squares']}", f"--link=serial:{path}:115200"], duration=4)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    got = []
    asked = False
    end = time.time() + 3.5
    while time.time() < end:
        r, _, _ = select.select([master], [], [], 0.05)
        if r:
            try:
                data = os.read(master, 4096)
            except OSError:
                break
            got.extend(m for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")
        if not asked and any(m.get_type() == "HEARTBEAT" for m in got):
            # Garbage and a frame with a bad CRC first: the reader resynchronises.
            bad = bytearray(frame(param_read("SYS_ID")))
            bad[-2] ^= 0x55
            os.write(master, bytes(random.Random(5).getrandbits(8) for _ in range(300)) + bytes(bad))
            os.write(master, frame(param_read("SYS_SENSOR_ID")))
            asked = True
    d.wait()
    os.close(master)
    os.close(slave)
    types = [m.get_type() for m in got]
    assert "HEARTBEAT" in types
    rad = [m for m in got if m.get_type() == "OPTICAL_FLOW_RAD"]
    assert len(rad) >= 40, len(rad)
    assert any(m.quality > 0 for m in rad)
    values = [m for m in got if m.get_type() == "PARAM_VALUE"]
    assert [(m.param_id, m.param_value) for m in values] == [("SYS_SENSOR_ID", 77)]


def heartbeat():
    return mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def peer_socket():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def kinds(msgs):
    return {m.get_type() for m in msgs}


def udpin_daemon(daemon_factory, datasets, duration, extra=()):
    port = free_udp_port()
    d = daemon_factory([f"--source=replay:{datasets['squares']}",
                        f"--link=udpin:127.0.0.1:{port}", *extra], duration=duration)
    time.sleep(0.5)
    return d, ("127.0.0.1", port)


def test_a_garbage_datagram_does_not_delay_the_next(daemon_factory, datasets):
    """Each datagram is parsed on its own: `FE FF` (a MAVLink 1 marker
    promising 255 bytes) is junk at once, not the start of a frame that
    swallows the next datagrams."""
    d, target = udpin_daemon(daemon_factory, datasets, 5)
    s = peer_socket()
    s.sendto(bytes([0xFE, 0xFF]), target)
    s.sendto(frame(param_read("SYS_SENSOR_ID")), target)
    got = [m for m in replies(s, 0.5) if m.get_type() == "PARAM_VALUE"]
    assert [(m.param_id, m.param_value) for m in got] == [("SYS_SENSOR_ID", 77)]
    d.stop()


def test_junk_from_another_port_does_not_steal_the_stream(daemon_factory, datasets):
    d, target = udpin_daemon(daemon_factory, datasets, 5)
    gcs_sock, junk_sock = peer_socket(), peer_socket()
    gcs_sock.sendto(frame(heartbeat()), target)
    assert {"HEARTBEAT", "OPTICAL_FLOW_RAD"} <= kinds(replies(gcs_sock, 1.2))
    junk_sock.sendto(b"\x00", target)
    junk_sock.sendto(bytes([0xFD, 0x09, 0x00]), target)
    after = replies(gcs_sock, 1.5)
    assert {"HEARTBEAT", "OPTICAL_FLOW_RAD"} <= kinds(after), kinds(after)
    assert not replies(junk_sock, 0.3), "junk made its sender a peer"
    d.stop()


def test_every_valid_peer_is_served_until_it_falls_silent(daemon_factory, datasets):
    """Two ground stations both receive the stream; one that stops sending
    is dropped after the 10 s expiry while the other keeps receiving."""
    d, target = udpin_daemon(daemon_factory, datasets, 15)
    silent, beating = peer_socket(), peer_socket()
    silent.sendto(frame(heartbeat()), target)
    t0 = time.time()
    beating.sendto(frame(heartbeat()), target)
    for sock in (silent, beating):
        assert "OPTICAL_FLOW_RAD" in kinds(replies(sock, 0.5))

    def beat_until(t_end):
        while time.time() < t_end:
            beating.sendto(frame(heartbeat()), target)
            time.sleep(min(1.0, max(0.0, t_end - time.time())))

    beat_until(t0 + 8.0)
    # Silent for 8 s, still inside the expiry: still served.
    assert "OPTICAL_FLOW_RAD" in kinds(replies(silent, 0.5))
    beat_until(t0 + 10.5)
    replies(silent, 0.3)  # drain what was sent before the expiry
    beating.sendto(frame(heartbeat()), target)
    assert not replies(silent, 1.0), "a peer silent for over 10 s still served"
    assert "OPTICAL_FLOW_RAD" in kinds(replies(beating, 1.0))
    d.stop()


def test_signing_serves_signed_peers_and_refuses_others(daemon_factory, datasets, tmp_path):
    """With `signing.key` in the data directory piflowd signs what it
    sends and answers only frames signed with that key. pymavlink is the
    referee: it verifies every signature it receives (an unsigned or badly
    signed frame would reach it as BAD_DATA)."""
    from pymavlink import mavutil

    key = bytes(range(1, 33))
    (tmp_path / "signing.key").write_text(key.hex() + "\n")
    d, (host, port) = udpin_daemon(daemon_factory, datasets, 6,
                                   [f"--data-dir={tmp_path}", "--set=LINK_STAT_PER=1"])

    def peer(signing_key):
        conn = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=255,
                                          source_component=190, dialect="common")
        if signing_key is not None:
            conn.setup_signing(signing_key, sign_outgoing=True)
        return conn

    signed, unsigned, wrong = peer(key), peer(None), peer(bytes(32))
    for conn in (signed, unsigned, wrong):
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        conn.mav.param_request_read_send(SYS, COMP, b"SYS_SENSOR_ID", -1)
    answer = wait_for(signed, "PARAM_VALUE", 1.0, lambda m: m.param_id == "SYS_SENSOR_ID")
    assert answer is not None and answer.param_value == 77, "signed request not answered"
    msgs = collect(signed, 1.5)
    assert "OPTICAL_FLOW_RAD" in kinds(msgs)
    assert signed.mav.signing.goodsig_count > 10 and signed.mav.signing.badsig_count == 0
    assert all(m.get_signed() for m in msgs), "an unsigned frame reached a signed peer"
    c = counters(msgs)
    assert c["RX_NOSIG"] >= 2 and c["RX_BADSIG"] >= 2, c
    for conn in (unsigned, wrong):
        assert wait_for(conn, None, 0.5) is None, "a refused peer was served"
    d.stop()
