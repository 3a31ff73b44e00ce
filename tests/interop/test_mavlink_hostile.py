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
    flood_replies = replies(attacker, 1.0)
    assert 0 < len(flood_replies) <= 5000

    backlog = collect(watch, 0.3)  # what queued up in our socket meanwhile
    t_start = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    msgs = collect(watch, 2.0)
    t_end = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    all_msgs = backlog + msgs
    r = rate(msgs, t_start, t_end)
    print(f"OPTICAL_FLOW_RAD rate after the attack: {r:.1f} Hz")
    assert abs(r - 20.0) < 2.0, r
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
    assert abs(r - 20.0) < 2.0, r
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
