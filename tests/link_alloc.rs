//! The daemon's per-frame and per-tick work must not touch the heap: frame
//! sources, the flow accumulator, message building and the non-blocking
//! queues. A counting global allocator (per thread) proves it.

use std::sync::Arc;

use mavlink::dialects::common::MavSeverity;
use piflow::app::source::{CameraSource, FrameSource, SensorFrame};
use piflow::camera::ReplayBackend;
use piflow::dataset::DatasetWriter;
use piflow::estimation::flow::cme::CmeFlow;
use piflow::estimation::odometry::Estimate;
use piflow::estimation::{RangeLimits, RangeSample};
use piflow::link::flow_window::FlowAccumulator;
use piflow::link::hub::{Hub, Identity, Sink};
use piflow::link::messages::{self, FlowContext};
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
    let mut acc = FlowAccumulator::new(1);
    let estimate = Estimate {
        t_us: 1_000_000,
        dt_us: 33_333,
        flow_rad: [0.01, 0.02],
        gyro_rad: Some([0.001, 0.0, 0.01]),
        quality: 200,
        ..Estimate::default()
    };
    let range = RangeSample {
        t_us: 990_000,
        distance_m: 0.46,
    };
    let before = allocations();
    for i in 0..100u64 {
        acc.add(&Estimate {
            t_us: estimate.t_us + i * 33_333,
            ..estimate
        });
        acc.add_range(range);
        let window = acc.take();
        let ctx = FlowContext {
            now_us: 1_000_000 + i * 50_000,
            sensor_id: 77,
            focal_px: [532.0, 532.0],
            range: acc.last_range(),
            range_timeout_us: 500_000,
            range_limits: RangeLimits::default(),
            temperature_c: None,
        };
        outbox.broadcast(&messages::optical_flow_rad(&window, &ctx));
        outbox.broadcast(&messages::optical_flow(&window, &ctx));
        outbox.broadcast(&messages::distance_sensor(&ctx));
        outbox.broadcast(&messages::heartbeat(true));
        outbox.statustext(None, MavSeverity::MAV_SEVERITY_WARNING, "gyro back");
        outbox.poll_statustext();
    }
    assert_eq!(allocations() - before, 0, "per-tick work allocated");
}
