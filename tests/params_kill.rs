//! An acknowledged PARAM_SET is on storage: `piflowd` is killed with
//! SIGKILL right after the PARAM_VALUE answering the last of a burst of
//! sets, 50 times over one data directory, and the store must hold that
//! last value every time.

#[path = "common/udp.rs"]
mod udp;
use mavlink::dialects::common::{MavMessage, MavParamType, PARAM_SET_DATA};
use mavlink::{MavHeader, MavlinkReader};
use piflow::params::{ParamId, Store};
use std::net::{SocketAddr, UdpSocket};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const RUNS: usize = 50;

/// Receives one MAVLink message with its sender, if one comes within the
/// socket's timeout.
fn receive(socket: &UdpSocket) -> Option<(SocketAddr, MavMessage)> {
    let mut datagram = [0u8; 2048];
    let (n, from) = socket.recv_from(&mut datagram).ok()?;
    let mut reader = MavlinkReader::new(&datagram[..n]);
    let (_, message) = reader.read_any_message::<MavMessage>().ok()?;
    Some((from, message))
}

/// Waits for the daemon's first HEARTBEAT; returns where it sends from.
fn daemon_address(socket: &UdpSocket) -> SocketAddr {
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        if let Some((from, MavMessage::HEARTBEAT(_))) = receive(socket) {
            return from;
        }
    }
    panic!("no HEARTBEAT from piflowd");
}

fn send_rate(socket: &UdpSocket, to: SocketAddr, rate: f32) {
    let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: rate,
        target_system: 81,
        target_component: 50,
        param_id: "BFLOW_RATE".into(),
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
    });
    let header = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let mut frame = Vec::new();
    mavlink::write_v2_msg(&mut frame, header, &set).unwrap();
    socket.send_to(&frame, to).unwrap();
}

/// Waits for the PARAM_VALUE reporting BFLOW_RATE = `rate`.
fn wait_for_echo(socket: &UdpSocket, rate: f32) -> bool {
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if let Some((_, MavMessage::PARAM_VALUE(v))) = receive(socket) {
            if v.param_id.to_str() == Ok("BFLOW_RATE") && v.param_value == rate {
                return true;
            }
        }
    }
    false
}

fn start(data: &std::path::Path, port: u16) -> Child {
    Command::new(env!("CARGO_BIN_EXE_piflowd"))
        .args(["--duration", "60", "--data-dir"])
        .arg(data)
        .arg(format!("--link=udpout:127.0.0.1:{port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start piflowd")
}

#[test]
fn the_store_holds_the_last_acknowledged_value_after_sigkill() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let (socket, port) = udp::listener(Duration::from_millis(100));
    // Rates 21..=99: never the default, which a store would not need to hold.
    let mut rates = (0..).map(|i| 21.0 + (i % 79) as f32);
    let mut stale = Vec::new();
    for run in 0..RUNS {
        let mut daemon = start(&data, port);
        let to = daemon_address(&socket);
        let burst: Vec<f32> = rates.by_ref().take(1 + run % 5).collect();
        for &rate in &burst {
            send_rate(&socket, to, rate);
        }
        let last = *burst.last().unwrap();
        let echoed = wait_for_echo(&socket, last);
        daemon.kill().unwrap();
        daemon.wait().unwrap();
        assert!(echoed, "run {run}: no PARAM_VALUE for BFLOW_RATE {last}");
        let stored = Store::new(&data)
            .load()
            .unwrap()
            .and_then(|(layer, _)| layer.get(ParamId::BflowRate as usize));
        if stored != Some(last as f64) {
            stale.push((run, last, stored));
        }
        // What the killed daemon had queued must not reach the next run.
        while receive(&socket).is_some() {}
    }
    assert!(
        stale.is_empty(),
        "{} of {RUNS} runs lost the acknowledged value (run, acknowledged, stored): {stale:?}",
        stale.len()
    );
}
