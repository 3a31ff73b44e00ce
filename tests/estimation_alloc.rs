//! The per-frame path (CME selection + `Pipeline::process`) must not touch
//! the heap: a counting global allocator proves it.

use piflow::estimation::flow::cme::{self, CmeFrame};
use piflow::estimation::flow::MotionField;
use piflow::estimation::motion::CameraModel;
use piflow::estimation::odometry::{FrameStatus, Pipeline, PipelineConfig};
use piflow::estimation::GyroSample;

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
    let config = PipelineConfig {
        camera: CameraModel {
            distortion: [0.05, -0.01, 0.0004, -0.0003, 0.0],
            ..CameraModel::default()
        },
        ..PipelineConfig::default()
    };
    let mut pipeline = Box::new(Pipeline::new(config));
    let mut field = Box::new(MotionField::new(480, 480));
    let mut ok = 0;

    // The counter sees allocations of this thread.
    let probe = allocations();
    drop(std::hint::black_box(vec![0u8; 16]));
    assert_eq!(allocations(), probe + 1);

    let before = allocations();
    for (k, buf) in bufs.iter().enumerate() {
        let t0 = k as u64 * 33_333;
        if let Ok(frame) = CmeFrame::parse(buf, 480, 480) {
            cme::select(&frame, config.max_sad, &mut field);
        }
        let est = pipeline.process(&field, t0, t0 + 33_333, &gyro, Some(0.5));
        ok += usize::from(est.status == FrameStatus::Ok);
    }
    let after = allocations();

    assert_eq!(ok, frames, "every frame should be measured");
    assert_eq!(after - before, 0, "the per-frame path allocated");
}
