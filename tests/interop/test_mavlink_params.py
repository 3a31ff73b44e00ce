"""The MAVLink parameter protocol and commands of piflowd, driven by
pymavlink: list, read, set/reject, persistence across restarts, target
checks, PREFLIGHT_STORAGE, REBOOT, REQUEST_MESSAGE, and `piflow param`."""

import struct
import subprocess
import time

from pymavlink import mavutil

from conftest import PIFLOW, collect, free_udp_port, gcs, wait_for

SYS, COMP = 81, 50
REAL32 = mavutil.mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavutil.mavlink.MAV_PARAM_TYPE_INT32


def table_names():
    """Parameter names in index order, from `piflow param describe`."""
    out = subprocess.run([str(PIFLOW), "param", "describe"], check=True, capture_output=True, text=True).stdout
    return [line.split()[1] for line in out.splitlines()]


def start(daemon_factory, duration=6, extra=()):
    port = free_udp_port()
    conn = gcs(port)
    d = daemon_factory([f"--link=udpout:127.0.0.1:{port}", *extra], duration=duration)
    assert wait_for(conn, "HEARTBEAT", 3) is not None, "daemon did not come up"
    return d, conn


def read(conn, name, comp=COMP, timeout=1.5):
    conn.mav.param_request_read_send(SYS, comp, name.encode(), -1)
    return wait_for(conn, "PARAM_VALUE", timeout, lambda m: m.param_id == name)


def set_param(conn, name, value, kind, comp=COMP):
    conn.mav.param_set_send(SYS, comp, name.encode(), value, kind)
    return wait_for(conn, "PARAM_VALUE", 1.5, lambda m: m.param_id == name)


def statustexts(conn, seconds=0.5):
    return [m.text for m in collect(conn, seconds, "STATUSTEXT")]


def test_list_complete_in_order_and_paced(daemon_factory):
    d, conn = start(daemon_factory)
    names = table_names()
    conn.mav.param_request_list_send(SYS, COMP)
    got = []
    end = time.time() + 5
    while len(got) < len(names) and time.time() < end:
        m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if m is not None:
            m._t = time.time()
            got.append(m)
    assert [m.param_id for m in got] == names
    assert [m.param_index for m in got] == list(range(len(names)))
    assert all(m.param_count == len(names) for m in got)
    span = got[-1]._t - got[0]._t
    assert span > 0.2, f"{len(got)} parameters in {span:.3f} s: not paced"
    by_name = {m.param_id: m for m in got}
    assert by_name["SYS_ID"].param_value == 81 and by_name["SYS_ID"].param_type == INT32
    assert by_name["BFLOW_RATE"].param_value == 20 and by_name["BFLOW_RATE"].param_type == REAL32
    d.stop()


def test_read_by_index_and_name(daemon_factory):
    d, conn = start(daemon_factory)
    names = table_names()
    conn.mav.param_request_read_send(SYS, COMP, b"", 2)
    m = wait_for(conn, "PARAM_VALUE", 1.5)
    assert (m.param_id, m.param_index, m.param_value) == (names[2], 2, 77)
    m = read(conn, "SONAR_KAL_L1")
    assert abs(m.param_value - 0.8461) < 1e-6 and m.param_index == names.index("SONAR_KAL_L1")
    conn.mav.param_request_read_send(SYS, COMP, b"NO_SUCH_PARAM", -1)
    msgs = collect(conn, 0.6)
    assert not [m for m in msgs if m.get_type() == "PARAM_VALUE"]
    assert any(m.get_type() == "STATUSTEXT" and "NO_SUCH_PARAM" in m.text for m in msgs)
    d.stop()


def test_set_reread_and_reject(daemon_factory):
    d, conn = start(daemon_factory)
    m = set_param(conn, "BFLOW_RATE", 30.0, REAL32)
    assert m.param_value == 30.0
    assert read(conn, "BFLOW_RATE").param_value == 30.0
    # The new rate is live.
    rad = collect(conn, 2.0, "OPTICAL_FLOW_RAD")
    assert 55 <= len(rad) <= 65, len(rad)

    cases = [
        ("BFLOW_RATE", 500.0, REAL32, 30.0, "outside"),
        ("BFLOW_RATE", 25.0, INT32, 30.0, "wrong type"),
        ("SYS_SW_VER", 7.0, INT32, 100.0, "read-only"),
        ("SYS_ID", 3.5, INT32, 81.0, "not an integer"),
        ("GYRO_SENS_DPS", 1000.0, INT32, 500.0, "not one of"),
    ]
    for name, value, kind, current, why in cases:
        m = set_param(conn, name, value, kind)
        assert m is not None, f"no echo for rejected {name}"
        assert m.param_value == current, (name, m.param_value)
        texts = statustexts(conn)
        assert any(why in t and name in t for t in texts), (name, texts)
    conn.mav.param_set_send(SYS, COMP, b"NO_SUCH_PARAM", 1.0, REAL32)
    msgs = collect(conn, 0.6)
    assert not [m for m in msgs if m.get_type() == "PARAM_VALUE"], "unknown names get no PARAM_VALUE"
    assert any(m.get_type() == "STATUSTEXT" and "unknown parameter NO_SUCH_PARAM" in m.text for m in msgs)
    d.stop()


def test_value_survives_restart(daemon_factory, tmp_path):
    data = tmp_path / "data"
    d, conn = start(daemon_factory, extra=[f"--data-dir={data}"])
    assert set_param(conn, "CAM_FPS", 40, INT32).param_value == 40
    assert set_param(conn, "SONAR_KAL_L2", 5.5, REAL32).param_value == 5.5
    assert d.stop() == 0
    conn.close()
    assert (data / "params.txt").exists()
    d, conn = start(daemon_factory, extra=[f"--data-dir={data}"])
    assert read(conn, "CAM_FPS").param_value == 40
    assert read(conn, "SONAR_KAL_L2").param_value == 5.5
    d.stop()


def test_requests_for_other_components_are_ignored(daemon_factory):
    d, conn = start(daemon_factory)
    conn.mav.param_set_send(SYS, 51, b"BFLOW_RATE", 40.0, REAL32)
    conn.mav.param_request_list_send(SYS, 51)
    conn.mav.param_request_read_send(SYS + 1, COMP, b"SYS_ID", -1)
    conn.mav.command_long_send(SYS, 51, mavutil.mavlink.MAV_CMD_PREFLIGHT_STORAGE, 0, 2, 0, 0, 0, 0, 0, 0)
    msgs = collect(conn, 1.0)
    assert not [m for m in msgs if m.get_type() in ("PARAM_VALUE", "COMMAND_ACK")]
    assert read(conn, "BFLOW_RATE").param_value == 20.0
    # MAV_COMP_ID_ALL is honoured.
    assert read(conn, "BFLOW_RATE", comp=0).param_value == 20.0
    d.stop()


def command(conn, cmd, p1=0, p2=0, comp=COMP):
    conn.mav.command_long_send(SYS, comp, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
    return wait_for(conn, "COMMAND_ACK", 1.5, lambda m: m.command == cmd)


def test_commands_are_acknowledged(daemon_factory, tmp_path):
    L = mavutil.mavlink
    d, conn = start(daemon_factory, duration=10, extra=[f"--data-dir={tmp_path}"])
    ack = command(conn, L.MAV_CMD_REQUEST_MESSAGE, L.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == L.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    v = wait_for(conn, "AUTOPILOT_VERSION", 1.5)
    assert v.capabilities & L.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert not v.capabilities & L.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert v.capabilities & L.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert command(conn, L.MAV_CMD_REQUEST_MESSAGE, 300).result == L.MAV_RESULT_ACCEPTED
    # PROTOCOL_VERSION (300) is no longer in pymavlink's dialects: decode the
    # payload by hand (version, min_version, max_version: uint16 LE).
    pv = wait_for(conn, "UNKNOWN_300", 1.5)
    assert pv is not None, "no PROTOCOL_VERSION"
    frame = bytes(pv.data)  # the whole MAVLink 2 frame: 10-byte header, payload
    payload = frame[10 : 10 + frame[1]] + bytes(6)
    assert struct.unpack("<HHH", payload[:6]) == (200, 200, 200)
    assert command(conn, L.MAV_CMD_NAV_TAKEOFF).result == L.MAV_RESULT_UNSUPPORTED

    # Storage: set (autosaved), reset to defaults, load.
    assert set_param(conn, "BFLOW_RATE", 15.0, REAL32).param_value == 15.0
    assert command(conn, L.MAV_CMD_PREFLIGHT_STORAGE, 2).result == L.MAV_RESULT_ACCEPTED
    assert read(conn, "BFLOW_RATE").param_value == 20.0
    assert set_param(conn, "BFLOW_RATE", 12.0, REAL32).param_value == 12.0
    assert command(conn, L.MAV_CMD_PREFLIGHT_STORAGE, 1).result == L.MAV_RESULT_ACCEPTED
    assert command(conn, L.MAV_CMD_PREFLIGHT_STORAGE, 0).result == L.MAV_RESULT_ACCEPTED
    assert read(conn, "BFLOW_RATE").param_value == 12.0
    assert command(conn, L.MAV_CMD_PREFLIGHT_STORAGE, 9).result == L.MAV_RESULT_DENIED

    # Reboot: acknowledged, the daemon restarts with the stored values.
    assert set_param(conn, "CAM_FPS", 25, INT32).param_value == 25
    assert command(conn, L.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 0, comp=51) is None
    assert command(conn, L.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == L.MAV_RESULT_ACCEPTED
    time.sleep(0.5)
    assert wait_for(conn, "HEARTBEAT", 3) is not None, "no heartbeat after reboot"
    assert read(conn, "CAM_FPS").param_value == 25
    d.stop()
    assert "restarting" in d.stderr


def test_piflow_param_tool(daemon_factory, tmp_path):
    port = free_udp_port()
    d = daemon_factory([f"--link=udpin:127.0.0.1:{port}", f"--data-dir={tmp_path}"], duration=12)
    time.sleep(0.3)
    link = f"--link=udpout:127.0.0.1:{port}"

    def tool(*args, ok=True):
        r = subprocess.run([str(PIFLOW), "param", link, "--timeout=3", *args], capture_output=True, text=True)
        assert (r.returncode == 0) == ok, (args, r.stdout, r.stderr)
        return r

    listed = [line.split()[0] for line in tool("list").stdout.splitlines()]
    assert listed == table_names()
    assert tool("get", "SYS_SENSOR_ID").stdout.split() == ["SYS_SENSOR_ID", "77"]
    assert tool("set", "BFLOW_RATE", "25").stdout.split() == ["BFLOW_RATE", "25"]
    assert tool("get", "BFLOW_RATE").stdout.split() == ["BFLOW_RATE", "25"]
    r = tool("set", "BFLOW_RATE", "1000", ok=False)
    assert "rejected" in r.stderr and "BFLOW_RATE stays 25" in r.stderr, r.stderr
    r = tool("get", "NO_SUCH", ok=False)
    assert "unknown parameter NO_SUCH" in r.stderr, r.stderr
    d.stop()
    r = subprocess.run([str(PIFLOW), "param", "--link=udpout:127.0.0.1:9", "--timeout=1", "list"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "no HEARTBEAT" in r.stderr


def test_config_file_and_its_errors(daemon_factory, tmp_path):
    port = free_udp_port()
    conn = gcs(port)
    good = tmp_path / "piflow.toml"
    good.write_text(f'links = ["udpout:127.0.0.1:{port}"]\n[params]\nSYS_SENSOR_ID = 12\nBFLOW_RATE = 10\n')
    d = daemon_factory([f"--config={good}", "--set=BFLOW_RATE=15"], duration=3)
    assert wait_for(conn, "HEARTBEAT", 3) is not None, "links from the config file"
    assert read(conn, "SYS_SENSOR_ID").param_value == 12
    assert read(conn, "BFLOW_RATE").param_value == 15, "command line over config file"
    d.stop()

    bad = tmp_path / "bad.toml"
    bad.write_text('links = [\n"udpout:x"\nSYS_ID = \n')
    d = daemon_factory([f"--config={bad}", f"--link=udpout:127.0.0.1:{port}"], duration=3)
    text = wait_for(conn, "STATUSTEXT", 3, lambda m: "config" in m.text)
    assert text is not None and "line" in text.text, text
    assert read(conn, "SYS_SENSOR_ID").param_value == 77, "defaults after a bad config"
    d.stop()


def test_file_edits_apply_unless_set_over_mavlink(daemon_factory, tmp_path):
    L = mavutil.mavlink
    port = free_udp_port()
    data = tmp_path / "data"
    config = tmp_path / "piflow.toml"

    def run(rate):
        config.write_text(f'links = ["udpout:127.0.0.1:{port}"]\ndata_dir = "{data}"\n[params]\nBFLOW_RATE = {rate}\n')
        conn = gcs(port)
        d = daemon_factory([f"--config={config}"], duration=4)
        assert wait_for(conn, "HEARTBEAT", 3) is not None
        return d, conn

    d, conn = run(10)
    assert read(conn, "BFLOW_RATE").param_value == 10
    assert set_param(conn, "SYS_SENSOR_ID", 12, INT32).param_value == 12
    d.stop()
    conn.close()

    # The file was edited: its new value applies, the MAVLink-set one stays.
    d, conn = run(15)
    assert read(conn, "BFLOW_RATE").param_value == 15, "the edit of piflow.toml is used"
    assert read(conn, "SYS_SENSOR_ID").param_value == 12
    assert set_param(conn, "BFLOW_RATE", 30.0, REAL32).param_value == 30
    d.stop()
    conn.close()

    # Set over MAVLink since: the stored value wins, and the start says so once.
    conn = gcs(port)
    d = daemon_factory([f"--config={config}"], duration=6)
    texts = [m.text for m in collect(conn, 2.0, "STATUSTEXT")]
    assert read(conn, "BFLOW_RATE").param_value == 30
    shadowed = [t for t in texts if "BFLOW_RATE = 15 not used: 30 was set" in t]
    assert len(shadowed) == 1, texts
    # Reset: every MAVLink-set value is forgotten, the file's apply.
    assert command(conn, L.MAV_CMD_PREFLIGHT_STORAGE, 2).result == L.MAV_RESULT_ACCEPTED
    assert read(conn, "BFLOW_RATE").param_value == 15
    assert read(conn, "SYS_SENSOR_ID").param_value == 77
    d.stop()


def test_sigint_stops_cleanly(daemon_factory, tmp_path):
    import signal

    d, conn = start(daemon_factory, duration=30, extra=[f"--data-dir={tmp_path}"])
    assert set_param(conn, "CAM_FPS", 45, INT32).param_value == 45
    t0 = time.time()
    d.proc.send_signal(signal.SIGINT)
    assert d.wait(timeout=5) == 0
    assert time.time() - t0 < 2, "slow to stop"
    assert "latency" in d.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params.txt"], "nothing half-written"
    assert "CAM_FPS 45" in (tmp_path / "params.txt").read_text()


def test_unknown_command_ids_are_unsupported(daemon_factory):
    """COMMAND_LONG / COMMAND_INT with an id the dialect lacks (65000) gets
    COMMAND_ACK UNSUPPORTED carrying that id; so does a known id that
    piflow does not implement (31000, MAV_CMD_WAYPOINT_USER_1). Commands
    for another component get nothing."""
    d, conn = start(daemon_factory)
    L = mavutil.mavlink

    def ack(command, comp=COMP, kind="long"):
        if kind == "long":
            conn.mav.command_long_send(SYS, comp, command, 0, 0, 0, 0, 0, 0, 0, 0)
        else:
            conn.mav.command_int_send(SYS, comp, 0, command, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        return wait_for(conn, "COMMAND_ACK", 1.0, lambda m: m.command == command)

    for command, kind in [(65000, "long"), (65000, "int"), (31000, "long"), (40000, "long")]:
        m = ack(command, kind=kind)
        assert m is not None, f"no COMMAND_ACK for {command} ({kind})"
        assert m.result == L.MAV_RESULT_UNSUPPORTED, (command, m.result)
        assert (m.target_system, m.target_component) == (255, 190)
    assert ack(65000, comp=51) is None, "a command for another component was answered"
    assert ack(65000, comp=0) is not None, "MAV_COMP_ID_ALL"
    d.stop()
