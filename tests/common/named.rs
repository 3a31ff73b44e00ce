//! Runs the daemon on a frame source and collects the NAMED_VALUE_INTs it
//! sends (the link statistics, every second).

use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavMessage;
use mavlink::MavlinkReader;
use piflow::app::source::FrameSource;
use piflow::app::{config, run_with_source, Overrides};

/// Receives from a UDP socket as a byte stream.
struct Datagrams(std::net::UdpSocket);

impl std::io::Read for Datagrams {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.0.recv(buf)
    }
}

/// The daemon on `source` for `seconds` (LINK_STAT_PER = 1): every
/// NAMED_VALUE_INT it sent, in order, as (name, value).
pub fn named_values(source: Box<dyn FrameSource>, seconds: u64) -> Vec<(String, i64)> {
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    socket
        .set_read_timeout(Some(Duration::from_millis(200)))
        .expect("timeout");
    let port = socket.local_addr().expect("address").port();
    let overrides = Overrides {
        links: vec![format!("udpout:127.0.0.1:{port}")],
        duration: Some(Duration::from_secs(seconds)),
        params: vec!["LINK_STAT_PER=1".into()],
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    let daemon = std::thread::spawn(move || {
        let stop = AtomicBool::new(false);
        run_with_source(&daemon_config, Some(source), None, &[], &stop)
    });
    let mut reader = MavlinkReader::new(Datagrams(socket));
    let mut named = Vec::new();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(seconds) + Duration::from_millis(300) {
        if let Ok((_, MavMessage::NAMED_VALUE_INT(m))) = reader.read_any_message::<MavMessage>() {
            let name: Vec<u8> = m.name.iter().copied().take_while(|&b| b != 0).collect();
            named.push((
                String::from_utf8_lossy(&name).into_owned(),
                i64::from(m.value),
            ));
        }
    }
    daemon.join().expect("daemon").expect("daemon result");
    named
}

/// The last value sent under `name`.
pub fn last(named: &[(String, i64)], name: &str) -> Option<i64> {
    named.iter().rev().find(|(n, _)| n == name).map(|&(_, v)| v)
}
