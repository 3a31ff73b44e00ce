//! The daemon in-process with the simulated rig, driven over UDP by the
//! library's own ground station and checked with the mavlink crate.

#[path = "common/udp.rs"]
mod udp;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavMessage;
use mavlink::MavlinkReader;
use piflow::app::settings::Settings;
use piflow::app::source::{self, SourceSpec};
use piflow::app::{config, run_with_source, Exit, Overrides};
use piflow::link::client::{Client, ClientError};
use piflow::link::signing::SigningKey;
use piflow::params::TABLE;

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Receives from a UDP socket as a byte stream.
struct Datagrams(UdpSocket);

impl std::io::Read for Datagrams {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.0.recv(buf)
    }
}

#[test]
fn daemon_streams_flow_and_serves_parameters() {
    let listen = free_port();
    let (watch, watch_port) = udp::listener(Duration::from_millis(200));
    let overrides = Overrides {
        links: vec![
            format!("udpin:127.0.0.1:{listen}"),
            format!("udpout:127.0.0.1:{watch_port}"),
        ],
        duration: Some(Duration::from_secs(4)),
        params: vec!["BFLOW_RATE=20".into()],
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    // rest=0: the 2 s watched below must already see the rig turning.
    let spec: SourceSpec = "sim:hover-yaw,noise=none,size=240x240,fps=30,rest=0"
        .parse()
        .unwrap();
    let camera = Settings::from_params(&daemon_config.params()).camera;
    let source = source::open(&spec, piflow::estimation::flow::FlowKind::Cme, &camera).unwrap();
    let daemon = std::thread::spawn(move || {
        let stop = AtomicBool::new(false);
        run_with_source(&daemon_config, Some(Box::new(source)), None, &[], &stop)
    });

    // Flow messages on the second link: at 30 fps and BFLOW_RATE 20, one
    // per 2 frames (15 Hz), every one covering 2 frame intervals.
    let mut reader = MavlinkReader::new(Datagrams(watch));
    let start = Instant::now();
    let (mut rad, mut heartbeats) = (0, 0);
    let (mut with_gyro, mut two_frames) = (0, 0);
    while start.elapsed() < Duration::from_millis(2000) {
        let Ok((header, msg)) = reader.read_any_message::<MavMessage>() else {
            continue;
        };
        assert_eq!((header.system_id, header.component_id), (81, 50));
        match msg {
            MavMessage::OPTICAL_FLOW_RAD(m) => {
                rad += 1;
                if m.quality > 0 && m.integrated_zgyro.is_finite() {
                    with_gyro += 1;
                }
                if (66_666..=66_667).contains(&m.integration_time_us) {
                    two_frames += 1;
                }
            }
            MavMessage::HEARTBEAT(_) => heartbeats += 1,
            _ => {}
        }
    }
    assert!(
        (27..=33).contains(&rad),
        "{rad} OPTICAL_FLOW_RAD in 2 s at 15 Hz"
    );
    assert!(
        two_frames + 1 >= rad,
        "{two_frames} of {rad} messages cover 2 frames"
    );
    assert!(
        (1..=3).contains(&heartbeats),
        "{heartbeats} heartbeats in 2 s"
    );
    assert!(with_gyro > 20, "hover-yaw tracked with gyro: {with_gyro}");

    // The parameter service on the first link, through the ground station.
    let url = format!("udpout:127.0.0.1:{listen}").parse().unwrap();
    let mut gcs = Client::connect(&url, 0, Duration::from_secs(2)).unwrap();
    assert_eq!(gcs.target(), (81, 50));
    let list = gcs.list().unwrap();
    let names: Vec<&str> = list.iter().map(|e| e.name.as_str()).collect();
    let expected: Vec<&str> = TABLE.iter().map(|d| d.name).collect();
    assert_eq!(names, expected);
    assert_eq!(
        gcs.get("BFLOW_RATE").unwrap().value,
        20.0,
        "command-line override"
    );
    assert_eq!(gcs.set("SONAR_TIMEOUT", "800").unwrap().value, 800.0);
    match gcs.set("SONAR_TIMEOUT", "5") {
        Err(ClientError::Rejected(why)) => assert!(why.contains("outside"), "{why}"),
        other => panic!("out-of-range set not rejected: {other:?}"),
    }
    assert_eq!(gcs.get("SONAR_TIMEOUT").unwrap().value, 800.0);
    assert!(matches!(
        gcs.set("SONAR_TIMEOUT", "x"),
        Err(ClientError::Input(_))
    ));

    let exit = daemon.join().unwrap().unwrap();
    assert_eq!(exit, Exit::Elapsed);
}

/// With `signing.key` in the data directory only a ground station holding
/// the key is served: the library's client with the key reads parameters,
/// one without it (or with another key) never hears a HEARTBEAT, because
/// its frames are refused and it never becomes a `udpin` peer.
#[test]
fn signing_key_in_the_data_dir_serves_only_signed_ground_stations() {
    let dir = tempfile::tempdir().unwrap();
    let key_hex = "5a".repeat(32);
    std::fs::write(dir.path().join("signing.key"), format!("{key_hex}\n")).unwrap();
    let listen = free_port();
    let overrides = Overrides {
        links: vec![format!("udpin:127.0.0.1:{listen}")],
        data_dir: Some(dir.path().to_path_buf()),
        duration: Some(Duration::from_secs(6)),
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    let stop = Arc::new(AtomicBool::new(false));
    let daemon_stop = Arc::clone(&stop);
    let daemon =
        std::thread::spawn(move || run_with_source(&daemon_config, None, None, &[], &daemon_stop));
    let url = format!("udpout:127.0.0.1:{listen}").parse().unwrap();
    let wait = Duration::from_millis(1200);
    let key = SigningKey::parse(key_hex.as_bytes()).unwrap();
    let other = SigningKey::new([0x5b; 32]);
    for (name, wrong) in [("unsigned", None), ("wrong key", Some(&other))] {
        match Client::connect_signed(&url, 0, wait, wrong) {
            Err(ClientError::Timeout(_)) => {}
            Err(e) => panic!("{name}: {e}"),
            Ok(_) => panic!("{name} client was served"),
        }
    }
    let mut gcs = Client::connect_signed(&url, 0, wait, Some(&key)).unwrap();
    assert_eq!(gcs.get("SYS_SENSOR_ID").unwrap().value, 77.0);
    drop(gcs);
    stop.store(true, Ordering::Relaxed);
    assert!(daemon.join().unwrap().is_ok());
}
