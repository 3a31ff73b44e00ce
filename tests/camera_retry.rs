//! A live camera that fails is retried with backoff: the daemon reports
//! the loss (STATUSTEXT, HEARTBEAT CRITICAL), keeps its links, asks the
//! source again and reports it back when frames come.

#[path = "common/udp.rs"]
mod udp;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavMessage, MavState};
use mavlink::MavlinkReader;
use piflow::app::source::{FrameSource, SensorFrame, SourceError};
use piflow::app::{config, run_with_source, Overrides};
use piflow::estimation::motion::camera::CameraModel;
use piflow::platform::clock::monotonic_us;

/// Fails its first two calls like a camera that is not there yet, then
/// delivers frames without motion at 30 fps on CLOCK_MONOTONIC.
struct LateCamera(u32);

impl FrameSource for LateCamera {
    fn next_frame(&mut self, frame: &mut SensorFrame) -> Result<bool, SourceError> {
        self.0 += 1;
        if self.0 <= 2 {
            return Err(SourceError("mmal: vc.ril.camera: no camera found".into()));
        }
        std::thread::sleep(Duration::from_millis(33));
        frame.t_us = monotonic_us();
        frame.field.clear();
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        None
    }

    fn live(&self) -> bool {
        true
    }
}

/// Receives from a UDP socket as a byte stream.
struct Datagrams(std::net::UdpSocket);

impl std::io::Read for Datagrams {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.0.recv(buf)
    }
}

#[test]
fn a_failing_camera_is_reported_retried_and_reported_back() {
    let (watch, port) = udp::listener(Duration::from_millis(200));
    let overrides = Overrides {
        links: vec![format!("udpout:127.0.0.1:{port}")],
        duration: Some(Duration::from_secs(5)),
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    let daemon = std::thread::spawn(move || {
        let stop = AtomicBool::new(false);
        run_with_source(
            &daemon_config,
            Some(Box::new(LateCamera(0))),
            None,
            &[],
            &stop,
        )
    });
    let mut reader = MavlinkReader::new(Datagrams(watch));
    let (mut texts, mut states) = (Vec::new(), Vec::new());
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(4500) {
        match reader.read_any_message::<MavMessage>() {
            Ok((_, MavMessage::STATUSTEXT(m))) => {
                let text: Vec<u8> = m.text.iter().copied().take_while(|&b| b != 0).collect();
                texts.push(String::from_utf8_lossy(&text).into_owned());
            }
            Ok((_, MavMessage::HEARTBEAT(m))) => states.push(m.system_status),
            _ => {}
        }
    }
    daemon.join().expect("daemon").expect("daemon result");
    // Two failures: the second is sent as "(repeated 1 time)".
    let lost = texts.iter().position(|t| t.contains("camera lost: mmal"));
    let back = texts.iter().position(|t| t == "camera back");
    assert!(lost < back && lost.is_some(), "{texts:?}");
    assert!(states.contains(&MavState::MAV_STATE_CRITICAL), "{states:?}");
    assert_ne!(
        states.last(),
        Some(&MavState::MAV_STATE_CRITICAL),
        "{states:?}"
    );
}
