//! The daemon's per-frame and per-tick work must not touch the heap: frame
//! sources, the frame-synchronous flow output (accumulation, message
//! building, latency statistics) and the non-blocking queues. A counting
//! global allocator (per thread) proves it.

use std::sync::{Arc, Mutex};

use mavlink::dialects::common::MavSeverity;
use piflow::app::output::{FlowOutput, Latencies, LiveOutput};
use piflow::app::settings::OutputSettings;
use piflow::app::source::{CameraSource, FrameSource, SensorFrame};
use piflow::camera::ReplayBackend;
use piflow::dataset::DatasetWriter;
use piflow::estimation::flow::cme::CmeFlow;
use piflow::estimation::odometry::Estimate;
use piflow::estimation::RangeSample;
use piflow::link::autopilot::AutopilotDetector;
use piflow::link::frame::{scan_datagram, StreamParser};
use piflow::link::hub::{Hub, Identity, Sink};
use piflow::link::messages;
use piflow::link::peers::PeerTable;
use piflow::params::Params;
use piflow::platform::rt::ThreadRt;
use piflow::sim::source::SimBackend;
use piflow::sim::{NoiseLevel, Rig, Scenario, Trajectory};

mod common;
use common::alloc_counter::allocations;

fn scenario() -> Scenario {
    Scenario {
        trajectory: Trajectory::Squares,
        noise: NoiseLevel::Nominal,
        duration_s: 1.0,
        width: 160,
        height: 160,
        ..Scenario::default()
    }
}

#[test]
fn frame_sources_do_not_allocate_per_frame() {
    let mut frame = SensorFrame::boxed();
    let mut sim = CameraSource::new(
        Box::new(SimBackend::new(&scenario()).unwrap()),
        Box::new(CmeFlow::new(6000)),
    );
    assert!(sim.next_frame(&mut frame).unwrap());
    let before = allocations();
    for _ in 0..10 {
        assert!(sim.next_frame(&mut frame).unwrap());
    }
    assert_eq!(allocations() - before, 0, "the simulated camera allocated");

    let dir = tempfile::tempdir().unwrap();
    let mut rig = Rig::new(&scenario()).unwrap();
    let mut writer = DatasetWriter::create(dir.path(), rig.dataset_meta(), false).unwrap();
    while let Some(step) = rig.step() {
        writer.write_step(&step).unwrap();
    }
    writer.finish().unwrap();
    let mut replay = CameraSource::new(
        Box::new(ReplayBackend::open(dir.path()).unwrap()),
        Box::new(CmeFlow::new(6000)),
    );
    assert!(replay.next_frame(&mut frame).unwrap());
    let before = allocations();
    for _ in 0..60 {
        // Runs past the end of the dataset: the loop restarts it.
        assert!(replay.next_frame(&mut frame).unwrap());
    }
    assert_eq!(allocations() - before, 0, "the replayed camera allocated");
    assert!(frame.gyro_present && !frame.gyro.is_empty());
}

#[test]
fn accumulating_building_and_queueing_do_not_allocate() {
    let peer = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let url = format!("udpout:{}", peer.local_addr().unwrap())
        .parse()
        .unwrap();
    let hub = Hub::open(
        &[url],
        115_200,
        Arc::new(Identity::new(81, 50)),
        ThreadRt::default(),
    )
    .unwrap();
    let mut outbox = hub.outbox();
    let settings = OutputSettings::from_params(&Params::default());
    let live = LiveOutput {
        settings,
        // Nothing heard: every message, OPTICAL_FLOW for ArduPilot.
        plans: vec![settings.plan(&AutopilotDetector::default())],
        camera: piflow::camera::CameraControls::default(),
    };
    let latencies = Mutex::new(Latencies::default());
    let mut output = FlowOutput::new(1, 1);
    let estimate = Estimate {
        t_us: 1_000_000,
        dt_us: 33_333,
        flow_rad: [0.01, 0.02],
        gyro_rad: Some([0.001, 0.0, 0.01]),
        quality: 200,
        ..Estimate::default()
    };
    let before = allocations();
    for i in 0..100u64 {
        let t_us = estimate.t_us + i * 33_333;
        let range = RangeSample {
            t_us: t_us - 10_000,
            distance_m: 0.46,
        };
        let e = Estimate { t_us, ..estimate };
        output.frame(
            t_us,
            Some(&e),
            Some(range),
            None,
            &live,
            t_us + 1_000,
            &mut outbox,
            &latencies,
        );
        outbox.broadcast(&messages::heartbeat(true));
        outbox.statustext(None, MavSeverity::MAV_SEVERITY_WARNING, "gyro back");
        outbox.poll_statustext();
    }
    assert_eq!(allocations() - before, 0, "per-tick work allocated");
}

#[test]
fn parsing_received_bytes_does_not_allocate() {
    use mavlink::dialects::common::{MavMessage, PARAM_REQUEST_READ_DATA};
    use mavlink::Message;
    let mut frame = Vec::new();
    let request = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: 81,
        target_component: 50,
        param_id: "SYS_ID".into(),
    });
    let header = mavlink::MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    mavlink::write_v2_msg(&mut frame, header, &request).unwrap();
    let mut datagram = vec![0xFE, 0xFF, 0x00];
    datagram.extend(&frame);
    let mut stream = StreamParser::new();
    let mut peers = PeerTable::default();
    let now = std::time::Instant::now();
    let from: std::net::SocketAddr = "127.0.0.1:14550".parse().unwrap();
    let before = allocations();
    let mut frames = 0;
    for _ in 0..100 {
        scan_datagram(&datagram, |f| {
            frames += 1;
            assert!(peers.admit(from, now));
            assert!(MavMessage::parse(f.version(), f.message_id(), f.payload()).is_ok());
        });
        stream.push(&frame, |_| frames += 1);
        assert!(peers.live(now).iter().flatten().count() == 1);
    }
    assert_eq!(allocations() - before, 0, "parsing allocated");
    assert_eq!(frames, 200);
}
