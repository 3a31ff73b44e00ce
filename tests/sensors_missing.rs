//! Configured sensors that are missing: reported (STATUSTEXT) and shown in
//! HEARTBEAT's state (CRITICAL) while missing, looked for again, and used
//! once they appear; also without a camera.

#[path = "common/pty.rs"]
mod pty;
#[path = "common/udp.rs"]
mod udp;
use mavlink::dialects::common::{MavMessage, MavState};
use mavlink::{MavlinkReader, Message};
use piflow::app::inputs::GyroSpec;
use piflow::app::{config, run_daemon, DaemonConfig, Overrides};
use piflow::platform::clock::monotonic_us;
use pty::Pty;
use std::io::Write;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// What the daemon sent, each with its arrival time (s since the start).
#[derive(Default)]
struct Seen {
    heartbeats: Vec<(f64, MavState)>,
    texts: Vec<(f64, String)>,
    distances_cm: Vec<(f64, u16)>,
}

impl Seen {
    fn states(&self, from: f64, to: f64) -> Vec<MavState> {
        let during = self.heartbeats.iter().filter(|h| h.0 > from && h.0 < to);
        during.map(|h| h.1).collect()
    }

    fn text_at(&self, prefix: &str) -> Vec<f64> {
        let matching = self.texts.iter().filter(|t| t.1.starts_with(prefix));
        matching.map(|t| t.0).collect()
    }
}

fn record(socket: &UdpSocket, start: u64, seconds: f64, mut at: impl FnMut(f64)) -> Seen {
    let mut seen = Seen::default();
    let mut datagram = [0u8; 2048];
    loop {
        let t = monotonic_us().saturating_sub(start) as f64 * 1e-6;
        if t > seconds {
            return seen;
        }
        at(t);
        let Ok(n) = socket.recv(&mut datagram) else {
            continue;
        };
        let mut reader = MavlinkReader::new(&datagram[..n]);
        while let Ok(raw) = reader.read_any_raw_message::<MavMessage>() {
            match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
                Ok(MavMessage::HEARTBEAT(h)) => seen.heartbeats.push((t, h.system_status)),
                Ok(MavMessage::STATUSTEXT(s)) => {
                    let text: Vec<u8> = s.text.iter().copied().take_while(|&b| b != 0).collect();
                    seen.texts
                        .push((t, String::from_utf8_lossy(&text).into_owned()));
                }
                Ok(MavMessage::DISTANCE_SENSOR(d)) if d.signal_quality > 1 => {
                    seen.distances_cm.push((t, d.current_distance))
                }
                _ => {}
            }
        }
    }
}

fn daemon_config(camera: bool, port: u16) -> DaemonConfig {
    let overrides = Overrides {
        source: camera.then(|| "sim:hover-yaw,size=160x160,fps=20".to_string()),
        links: vec![format!("udpout:127.0.0.1:{port}")],
        duration: Some(Duration::from_secs(30)),
        ..Overrides::default()
    };
    let (config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    config
}

/// Runs the daemon on `config` while `record` watches for `seconds`.
fn run(config: DaemonConfig, socket: &UdpSocket, seconds: f64, at: impl FnMut(f64)) -> Seen {
    let stop = Arc::new(AtomicBool::new(false));
    let start = monotonic_us();
    let daemon = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || run_daemon(&config, &[], &stop))
    };
    let seen = record(socket, start, seconds, at);
    stop.store(true, Ordering::Relaxed);
    assert!(daemon.join().unwrap().is_ok());
    seen
}

#[test]
fn a_sonar_that_appears_late_is_reported_missing_then_used() {
    let dir = tempfile::tempdir().unwrap();
    let device = dir.path().join("ttySONAR");
    let pty = Pty::open();
    let mut master = pty.master;
    let (socket, port) = udp::listener(Duration::from_millis(50));
    let mut config = daemon_config(true, port);
    config.sensors.sonar = Some(device.to_string_lossy().into_owned());
    let mut next_frame = 0.0;
    let seen = run(config, &socket, 7.5, |t| {
        // The device appears 4.5 s after the start and sends 1.5 m.
        if t > 4.5 && !device.exists() {
            std::os::unix::fs::symlink(&pty.path, &device).unwrap();
        }
        if t > 4.5 && t > next_frame {
            master.write_all(b"R1500\r").unwrap();
            next_frame = t + 0.1;
        }
    });
    let missing = seen.text_at("sonar missing: ");
    assert_eq!(missing.len(), 1, "{:?}", seen.texts);
    assert!(
        (2.9..4.0).contains(&missing[0]),
        "missing at {}",
        missing[0]
    );
    let back = seen.text_at("sonar back");
    assert_eq!(back.len(), 1, "{:?}", seen.texts);
    assert!((4.5..5.5).contains(&back[0]), "back at {}", back[0]);
    use MavState::*;
    assert!(seen.states(0.0, 2.9).iter().all(|s| *s == MAV_STATE_ACTIVE));
    let while_missing = seen.states(missing[0] + 0.01, back[0] - 0.01);
    assert!(!while_missing.is_empty());
    assert!(
        while_missing.iter().all(|s| *s == MAV_STATE_CRITICAL),
        "HEARTBEAT while the sonar is missing: {while_missing:?}"
    );
    let after = seen.states(back[0] + 0.01, 7.5);
    assert!(!after.is_empty() && after.iter().all(|s| *s == MAV_STATE_ACTIVE));
    let ranged: Vec<u16> = seen.distances_cm.iter().map(|d| d.1).collect();
    assert!(ranged.len() >= 10 && ranged.iter().all(|&cm| cm == 150));
    assert!(seen.distances_cm[0].0 > 4.5);
}

#[test]
fn a_gyro_that_cannot_be_started_keeps_heartbeat_critical() {
    let (socket, port) = udp::listener(Duration::from_millis(50));
    let mut config = daemon_config(true, port);
    // No hardware I2C in this build: the gyro cannot start at all.
    config.sensors.gyro = Some(GyroSpec::parse("i2c:1").unwrap());
    let seen = run(config, &socket, 2.5, |_| {});
    assert_eq!(seen.text_at("gyro: ").len(), 1, "{:?}", seen.texts);
    let states = seen.states(0.0, 2.5);
    assert!(states.len() >= 2);
    assert!(
        states.iter().all(|s| *s == MavState::MAV_STATE_CRITICAL),
        "{states:?}"
    );
}

#[test]
fn without_a_camera_a_missing_sonar_is_still_reported() {
    let (socket, port) = udp::listener(Duration::from_millis(50));
    let mut config = daemon_config(false, port);
    config.sensors.sonar = Some("/dev/piflow-no-such-tty".into());
    let seen = run(config, &socket, 4.0, |_| {});
    assert_eq!(
        seen.text_at("sonar missing: /dev/piflow-no-such-tty").len(),
        1,
        "{:?}",
        seen.texts
    );
}
