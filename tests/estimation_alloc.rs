//! The per-frame path (the CME flow estimator + `FrameProcessor::process`
//! with the daemon's defaults) must not touch the heap: a counting global
//! allocator proves it.

use piflow::app::settings::default_processor;
use piflow::camera::fill_samples;
use piflow::estimation::flow::cme::{self, CmeFlow};
use piflow::estimation::flow::{FlowEstimator, Payload};
use piflow::estimation::frame::{FrameProcessor, SensorFrame};
use piflow::estimation::motion::CameraModel;
use piflow::estimation::odometry::FrameStatus;
use piflow::estimation::{GyroSample, RangeSample};

mod common;
use common::alloc_counter::allocations;

/// CME buffers of a scene translating by (4, −2) px with a few outliers.
fn buffers(frames: usize) -> Vec<Vec<u8>> {
    let (cols, rows) = cme::grid(480, 480);
    (0..frames)
        .map(|k| {
            let mut buf = vec![0u8; cme::frame_bytes(480, 480)];
            for r in 0..rows {
                for c in 0..cols - 1 {
                    let at = (r * cols + c) * 4;
                    let outlier = (r * 31 + c * 7 + k) % 6 == 0;
                    let (x, y) = if outlier { (40i8, 30i8) } else { (4, -2) };
                    buf[at] = x as u8;
                    buf[at + 1] = y as u8;
                    buf[at + 2..at + 4].copy_from_slice(&(200 + (c as u16)).to_le_bytes());
                }
            }
            buf
        })
        .collect()
}

#[test]
fn per_frame_path_does_not_allocate() {
    let frames = 300;
    let bufs = buffers(frames);
    let gyro: Vec<GyroSample> = (0..=frames as u64 * 27 + 30)
        .map(|i| GyroSample {
            t_us: i * 1250,
            rate: [0.1, -0.05, 0.2],
        })
        .collect();
    let range: Vec<RangeSample> = (0..frames as u64 / 3 + 1)
        .map(|i| RangeSample {
            t_us: i * 100_000,
            distance_m: 0.5,
        })
        .collect();
    let config = default_processor(CameraModel {
        distortion: [0.05, -0.01, 0.0004, -0.0003, 0.0],
        ..CameraModel::default()
    });
    let mut processor = Box::new(FrameProcessor::new(config));
    let mut flow = CmeFlow::new(config.pipeline.max_sad);
    let mut frame = SensorFrame::boxed();
    let mut ok = 0;

    // The counter sees allocations of this thread.
    let probe = allocations();
    drop(std::hint::black_box(vec![0u8; 16]));
    assert_eq!(allocations(), probe + 1);

    let before = allocations();
    for (k, buf) in bufs.iter().enumerate() {
        let t = k as u64 * 33_333;
        let t_prev = k.checked_sub(1).map(|p| p as u64 * 33_333);
        fill_samples(&mut frame, &gyro, &range, t_prev, t);
        frame.t_us = t;
        let payload = Payload::Cme {
            bytes: buf,
            width: 480,
            height: 480,
        };
        flow.estimate(payload, &mut frame.field)
            .expect("CME buffer");
        if let Some(est) = processor.process(&frame) {
            ok += usize::from(est.status == FrameStatus::Ok);
        }
    }
    let after = allocations();

    assert_eq!(ok, frames - 1, "every interval should be measured");
    assert_eq!(after - before, 0, "the per-frame path allocated");
}

/// Baseline streams (what the Raspberry Pi's encoder is asked for). A
/// slice header with a `pred_weight_table` (weighted prediction, x264's
/// High-profile default) makes h264-reader allocate for it, once per
/// slice: `high_cavlc` does, the same stream with `weightp=0` does not.
#[test]
fn the_h264_estimator_does_not_allocate_once_warm() {
    use piflow::estimation::flow::h264::{access_units, H264Flow};
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/h264");
    for name in ["multiref_p4x4", "slices", "intra_refresh"] {
        let stream = std::fs::read(dir.join(format!("{name}.h264"))).expect("fixture");
        let units: Vec<&[u8]> = access_units(&stream).collect();
        let mut flow = H264Flow::new();
        let mut frame = SensorFrame::boxed();
        // The first pass sizes the buffers (RBSP, macroblocks, parameter sets).
        for au in &units {
            flow.estimate(Payload::H264(au), &mut frame.field)
                .expect("picture");
        }
        let before = allocations();
        let mut vectors = 0;
        for au in &units {
            flow.estimate(Payload::H264(au), &mut frame.field)
                .expect("picture");
            vectors += frame.field.vectors.len();
        }
        assert_eq!(
            allocations() - before,
            0,
            "{name}: the H.264 estimator allocated"
        );
        assert!(vectors > 1000, "{name}: {vectors}");
    }
}

/// 480×480 luma frames of a pattern moving by (3, −2) px per frame.
fn luma_frames(frames: usize) -> Vec<Vec<u8>> {
    let pattern = |x: i64, y: i64| {
        let h = (x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663)) as u64;
        let smooth = ((x as f64 * 0.21).sin() + (y as f64 * 0.17).cos()) * 50.0 + 128.0;
        (smooth + (h % 32) as f64) as u8
    };
    (0..frames as i64)
        .map(|k| {
            let mut plane = Vec::with_capacity(480 * 480);
            for y in 0..480 {
                for x in 0..480 {
                    plane.push(pattern(x + 3 * k, y - 2 * k));
                }
            }
            plane
        })
        .collect()
}

#[test]
fn cpu_flow_estimators_do_not_allocate_per_frame() {
    use piflow::estimation::flow::block::{BlockConfig, BlockFlow};
    use piflow::estimation::flow::lk::{LkConfig, LkFlow};
    use piflow::estimation::flow::px4flow::{Px4Flow, Px4FlowConfig};
    use piflow::estimation::flow::MotionField;

    let planes = luma_frames(6);
    let mut estimators: Vec<Box<dyn FlowEstimator>> = vec![
        Box::new(BlockFlow::new(480, 480, BlockConfig::default()).unwrap()),
        Box::new(BlockFlow::new(480, 480, BlockConfig::exhaustive(4)).unwrap()),
        Box::new(LkFlow::new(480, 480, LkConfig::default()).unwrap()),
        Box::new(Px4Flow::new(480, 480, Px4FlowConfig::default()).unwrap()),
    ];
    let mut field = Box::new(MotionField::new(0, 0));
    for flow in &mut estimators {
        let before = allocations();
        let mut vectors = 0;
        for plane in &planes {
            let payload = Payload::Luma {
                pixels: plane,
                width: 480,
                height: 480,
            };
            flow.estimate(payload, &mut field).expect("luma plane");
            vectors += field.vectors.len();
        }
        assert_eq!(allocations() - before, 0, "the per-frame path allocated");
        assert!(vectors > 0);
    }
}
