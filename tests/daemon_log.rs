//! The daemon with the system log installed: a configured sonar that never
//! appears is logged and sent as STATUSTEXT once, and a warning logged
//! elsewhere in the process is forwarded as STATUSTEXT once. (Its own file:
//! the log and its notices are process-wide.)

#[path = "common/udp.rs"]
mod udp;
use mavlink::dialects::common::MavMessage;
use mavlink::{MavlinkReader, Message};
use piflow::app::inputs::SensorSpec;
use piflow::app::{config, run_daemon, Overrides};
use piflow::platform::clock::monotonic_us;
use piflow::platform::log::{self as system_log, RotatingFile};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

const SONAR: &str = "/dev/piflow-no-such-tty";
const ELSEWHERE: &str = "test: a warning from elsewhere";

#[test]
fn missing_sonar_and_other_warnings_reach_the_log_and_statustext_once() {
    system_log::install();
    let dir = tempfile::tempdir().unwrap();
    let log_path = dir.path().join("piflowd.log");
    system_log::attach_file(RotatingFile::open(&log_path, 1 << 20, 1).unwrap());

    let (socket, port) = udp::listener(Duration::from_millis(50));
    let overrides = Overrides {
        source: Some("sim:hover-yaw,size=160x160,fps=20".into()),
        links: vec![format!("udpout:127.0.0.1:{port}")],
        duration: Some(Duration::from_secs(5)),
        ..Overrides::default()
    };
    let (mut daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    daemon_config.sensors = SensorSpec {
        gyro: None,
        sonar: Some(SONAR.into()),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let daemon = std::thread::spawn(move || run_daemon(&daemon_config, &[], &stop));

    let start = monotonic_us();
    let mut warned = false;
    let mut texts = Vec::new();
    let mut datagram = [0u8; 2048];
    while monotonic_us() - start < 5_500_000 {
        if !warned && monotonic_us() - start > 1_000_000 {
            log::warn!("{ELSEWHERE}");
            warned = true;
        }
        let Ok(n) = socket.recv(&mut datagram) else {
            continue;
        };
        let mut reader = MavlinkReader::new(&datagram[..n]);
        while let Ok(raw) = reader.read_any_raw_message::<MavMessage>() {
            if let Ok(MavMessage::STATUSTEXT(s)) =
                MavMessage::parse(raw.version(), raw.message_id(), raw.payload())
            {
                let text: Vec<u8> = s.text.iter().copied().take_while(|&b| b != 0).collect();
                texts.push(String::from_utf8_lossy(&text).into_owned());
            }
        }
    }
    let exit = daemon.join().unwrap();
    assert!(exit.is_ok(), "{exit:?}");

    // STATUSTEXT carries 50 characters per chunk: the first names the device.
    let missing = format!("sonar missing: {SONAR}");
    let count = |prefix: &str| texts.iter().filter(|t| t.starts_with(prefix)).count();
    assert_eq!(count(&missing), 1, "{texts:?}");
    assert_eq!(count(ELSEWHERE), 1, "{texts:?}");

    let log = std::fs::read_to_string(&log_path).unwrap();
    let lines = |needle: &str| log.lines().filter(|l| l.contains(needle)).count();
    assert_eq!(
        lines(&format!("piflowd warn: {missing}: No such file")),
        1,
        "{log}"
    );
    assert_eq!(lines(&format!("piflowd warn: {ELSEWHERE}")), 1, "{log}");
    assert!(lines("piflowd info: source time ") >= 1, "{log}");
}
