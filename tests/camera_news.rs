//! What a live camera tells the daemon reaches the flight controller: its
//! notices (the camera found) as STATUSTEXT, its counters as
//! NAMED_VALUE_INT with the link statistics; a PARAM_SET the camera
//! found cannot do is refused.

#[path = "common/udp.rs"]
mod udp;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavMessage, MavParamType, PARAM_SET_DATA};
use mavlink::{MavHeader, MavlinkReader};
use piflow::app::source::{FrameSource, SensorFrame, SourceError};
use piflow::app::{config, run_with_source, Overrides};
use piflow::camera::mmal::sensor::OV5647;
use piflow::camera::{CameraControls, CameraCounters, CameraNotice, CameraSpec};
use piflow::estimation::flow::FlowVector;
use piflow::estimation::motion::camera::CameraModel;
use piflow::platform::clock::monotonic_us;
use std::sync::{Arc, Mutex};

/// Frames without motion at 30 fps with one notice and fixed counters;
/// keeps the camera controls it is given.
struct Talking {
    notice: Option<CameraNotice>,
    controls: Arc<Mutex<Vec<CameraControls>>>,
}

impl FrameSource for Talking {
    fn next_frame(&mut self, frame: &mut SensorFrame) -> Result<bool, SourceError> {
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

    fn counters(&self) -> Option<CameraCounters> {
        Some(CameraCounters {
            missing_vectors: 3,
            stalls: 2,
            ..CameraCounters::default()
        })
    }

    fn take_notice(&mut self) -> Option<CameraNotice> {
        self.notice.take()
    }

    fn spec(&self) -> Option<&'static CameraSpec> {
        Some(&OV5647)
    }

    fn set_controls(&mut self, controls: &CameraControls) -> Result<(), SourceError> {
        self.controls.lock().expect("controls").push(*controls);
        Ok(())
    }
}

/// A PARAM_SET of the INT32 parameter `name` to `value`.
fn set(socket: &std::net::UdpSocket, to: std::net::SocketAddr, name: &str, value: f32) {
    let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: value,
        target_system: 81,
        target_component: 50,
        param_id: name.into(),
        param_type: MavParamType::MAV_PARAM_TYPE_INT32,
    });
    let header = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let mut frame = Vec::new();
    mavlink::write_v2_msg(&mut frame, header, &set).expect("frame");
    socket.send_to(&frame, to).expect("send");
}

/// Receives from a UDP socket as a byte stream.
struct Datagrams(std::net::UdpSocket);

impl std::io::Read for Datagrams {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.0.recv(buf)
    }
}

#[test]
fn camera_notices_and_counters_reach_the_link() {
    let (watch, port) = udp::listener(Duration::from_millis(200));
    let overrides = Overrides {
        links: vec![format!("udpout:127.0.0.1:{port}")],
        duration: Some(Duration::from_secs(3)),
        params: vec!["LINK_STAT_PER=1".into()],
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    let source = Talking {
        notice: Some(CameraNotice {
            warning: false,
            text: "camera: TEST (v9), 64x64".into(),
        }),
        controls: Arc::new(Mutex::new(Vec::new())),
    };
    let controls = Arc::clone(&source.controls);
    let daemon = std::thread::spawn(move || {
        let stop = AtomicBool::new(false);
        run_with_source(&daemon_config, Some(Box::new(source)), None, &[], &stop)
    });
    let mut first = [0u8; 2048];
    let (_, daemon_at) = watch.recv_from(&mut first).expect("daemon is up");
    let sender = watch.try_clone().expect("socket");
    let mut reader = MavlinkReader::new(Datagrams(watch));
    let (mut texts, mut named, mut values) = (Vec::new(), Vec::new(), Vec::new());
    let start = Instant::now();
    let mut sent = false;
    while start.elapsed() < Duration::from_millis(2800) {
        if !sent && start.elapsed() > Duration::from_millis(1000) {
            // OV5647's mode 7 runs above 60 fps only; CAM_FPS is 30.
            set(&sender, daemon_at, "CAM_MODE", 7.0);
            set(&sender, daemon_at, "CAM_MODE", 4.0);
            set(&sender, daemon_at, "CAM_AWB", 5.0);
            sent = true;
        }
        match reader.read_any_message::<MavMessage>() {
            Ok((_, MavMessage::PARAM_VALUE(m))) => {
                let name = m.param_id.to_str().unwrap_or("").to_string();
                values.push((name, m.param_value));
            }
            Ok((_, MavMessage::STATUSTEXT(m))) => {
                let text: Vec<u8> = m.text.iter().copied().take_while(|&b| b != 0).collect();
                texts.push(String::from_utf8_lossy(&text).into_owned());
            }
            Ok((_, MavMessage::NAMED_VALUE_INT(m))) => {
                let name: Vec<u8> = m.name.iter().copied().take_while(|&b| b != 0).collect();
                named.push((String::from_utf8_lossy(&name).into_owned(), m.value));
            }
            _ => {}
        }
    }
    daemon.join().expect("daemon").expect("daemon result");
    // The refusal goes to the asking link alone, the values taken to every
    // link: their order on the wire is not fixed.
    let mut expected = [("CAM_MODE", 0.0), ("CAM_MODE", 4.0), ("CAM_AWB", 5.0)];
    let mut values: Vec<(&str, f32)> = values.iter().map(|(n, v)| (n.as_str(), *v)).collect();
    values.sort_by(|a, b| a.partial_cmp(b).expect("finite values"));
    expected.sort_by(|a, b| a.partial_cmp(b).expect("finite values"));
    assert_eq!(
        values, expected,
        "mode 7 refused with the current value, mode 4 and AWB 5 taken"
    );
    let refused: String = texts
        .iter()
        .skip_while(|t| !t.starts_with("rejected: CAM_MODE"))
        .take(3)
        .cloned()
        .collect();
    assert!(
        refused.starts_with(
            "rejected: CAM_MODE: OV5647 (v1): mode 7 (640x480, >60-90 fps) does not run at 30 fps"
        ),
        "{texts:?}"
    );
    let awb: Vec<u32> = controls
        .lock()
        .expect("controls")
        .iter()
        .map(|c| c.awb)
        .collect();
    assert_eq!(awb, [5], "the new AWB mode reached the camera, once");
    let found = texts
        .iter()
        .filter(|t| t.as_str() == "camera: TEST (v9), 64x64");
    assert_eq!(found.count(), 1, "{texts:?}");
    for (name, value) in [("CAM_NOVEC", 3), ("CAM_STALL", 2), ("CAM_ERROR", 0)] {
        assert!(
            named.iter().any(|(n, v)| n == name && *v == value),
            "{name} = {value} not in {named:?}"
        );
    }
}

/// Frames at 30 fps whose blocks all moved 2 px along x, from a camera
/// whose own focal length is 1000 px.
struct Moving;

impl FrameSource for Moving {
    fn next_frame(&mut self, frame: &mut SensorFrame) -> Result<bool, SourceError> {
        std::thread::sleep(Duration::from_millis(33));
        frame.t_us = monotonic_us();
        frame.field.clear();
        frame.field.width = 640;
        frame.field.height = 480;
        for i in 0..100 {
            let cur = [32.0 + 64.0 * (i % 10) as f32, 24.0 + 48.0 * (i / 10) as f32];
            let v = FlowVector {
                cur,
                prev: [cur[0] + 2.0, cur[1]],
                cost: 100,
            };
            let _ = frame.field.vectors.push(v);
        }
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        let mut m = CameraModel::camera_v2(640, 480);
        m.intrinsics.fx = 1000.0;
        m.intrinsics.fy = 1000.0;
        Some(m)
    }

    fn live(&self) -> bool {
        true
    }
}

#[test]
fn deci_pixels_use_a_live_cameras_own_focal_length() {
    let (watch, port) = udp::listener(Duration::from_millis(200));
    let overrides = Overrides {
        links: vec![format!("udpout:127.0.0.1:{port}")],
        duration: Some(Duration::from_secs(2)),
        params: vec![
            "LINK_AUTOPILOT=3".into(),
            "LINK_MSG_MASK=2".into(),
            "BFLOW_RATE=30".into(),
            "GYRO_ENABLE=0".into(),
        ],
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    let daemon = std::thread::spawn(move || {
        let stop = AtomicBool::new(false);
        run_with_source(&daemon_config, Some(Box::new(Moving)), None, &[], &stop)
    });
    let mut reader = MavlinkReader::new(Datagrams(watch));
    let mut flows = Vec::new();
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(1900) {
        if let Ok((_, MavMessage::OPTICAL_FLOW(m))) = reader.read_any_message::<MavMessage>() {
            if m.quality > 0 {
                flows.push(m.flow_x.abs().max(m.flow_y.abs()));
            }
        }
    }
    daemon.join().expect("daemon").expect("daemon result");
    // 2 px a frame, one frame a message: 20 deci-pixels at the camera's
    // 1000 px; CAM_FX's 531.97 would give 11.
    flows.sort_unstable();
    assert!(flows.len() > 10, "{flows:?}");
    let median = flows[flows.len() / 2];
    assert!((19..=21).contains(&median), "{flows:?}");
}
