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
