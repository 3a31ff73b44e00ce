//! End-to-end checks of the estimation pipeline against an independent
//! geometric model: a camera above a flat ground plane, rays intersected
//! with the plane, known velocity and rotation.

use nalgebra::{UnitQuaternion, Vector3};
use piflow::estimation::flow::cme::{self, CmeFrame};
use piflow::estimation::flow::{FlowVector, MotionField};
use piflow::estimation::frame::{FrameProcessor, ProcessorConfig, SensorFrame};
use piflow::estimation::motion::CameraModel;
use piflow::estimation::odometry::{
    latest_range, latest_range_reading, FrameStatus, Pipeline, PipelineConfig,
};
use piflow::estimation::{GyroSample, RangeSample};

const DT_US: u64 = 33_333;

/// Camera pose: position (world, z down, ground at z = 0) and orientation
/// (camera → world).
#[derive(Clone, Copy)]
struct Pose {
    position: Vector3<f32>,
    orientation: UnitQuaternion<f32>,
}

/// Constant body-frame motion.
#[derive(Clone, Copy)]
struct Motion {
    /// World velocity (m/s).
    velocity: Vector3<f32>,
    /// Body rates (rad/s).
    rate: Vector3<f32>,
}

fn camera() -> CameraModel {
    CameraModel {
        distortion: [0.1, -0.2, 0.0005, -0.0008, 0.05],
        ..CameraModel::default()
    }
}

impl Pose {
    fn level(height: f32, yaw: f32) -> Self {
        Self {
            position: Vector3::new(0.0, 0.0, -height),
            orientation: UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, yaw)),
        }
    }

    fn advance(&self, m: &Motion, dt: f32) -> Self {
        Self {
            position: self.position + m.velocity * dt,
            orientation: self.orientation * UnitQuaternion::from_scaled_axis(m.rate * dt),
        }
    }

    /// Ground point seen at normalized image point `n`.
    fn ground(&self, n: [f32; 2]) -> Vector3<f32> {
        let d = self
            .orientation
            .transform_vector(&Vector3::new(n[0], n[1], 1.0));
        self.position + d * (-self.position.z / d.z)
    }

    /// Normalized image point of world point `g`.
    fn image(&self, g: &Vector3<f32>) -> [f32; 2] {
        let c = self
            .orientation
            .inverse_transform_vector(&(g - self.position));
        [c.x / c.z, c.y / c.z]
    }
}

/// The field a perfect flow source would give between `prev` and `cur`,
/// on the 30×30 macroblock grid of a 480×480 frame.
fn field(cam: &CameraModel, prev: &Pose, cur: &Pose) -> MotionField {
    let mut f = MotionField::new(480, 480);
    for row in 0..30 {
        for col in 0..30 {
            let px = cme::block_centre(col, row);
            let g = cur.ground(cam.undistort(px));
            let back = cam.project(prev.image(&g));
            f.vectors
                .push(FlowVector {
                    cur: px,
                    prev: back,
                    cost: 100,
                })
                .unwrap();
        }
    }
    f
}

/// Gyro at 800 Hz with a constant rate, covering `[0, t_end]`.
fn gyro(rate: Vector3<f32>, t_end_us: u64) -> Vec<GyroSample> {
    (0..=t_end_us / 1250 + 1)
        .map(|i| GyroSample {
            t_us: i * 1250,
            rate: rate.into(),
        })
        .collect()
}

/// Runs `frames` intervals of constant motion; returns the estimates and
/// the final true pose.
fn run(
    config: PipelineConfig,
    start: Pose,
    motion: Motion,
    frames: usize,
    corrupt: impl Fn(usize, &mut MotionField),
) -> (Vec<piflow::estimation::odometry::Estimate>, Pose) {
    run_biased(config, start, motion, frames, Vector3::zeros(), corrupt).0
}

/// [`run`] with a gyro reading `bias` on top of the true rates; also
/// returns the pipeline's final bias estimate.
fn run_biased(
    config: PipelineConfig,
    start: Pose,
    motion: Motion,
    frames: usize,
    bias: Vector3<f32>,
    corrupt: impl Fn(usize, &mut MotionField),
) -> (
    (Vec<piflow::estimation::odometry::Estimate>, Pose),
    [f32; 3],
) {
    let cam = config.camera;
    let samples = gyro(motion.rate + bias, DT_US * frames as u64 + DT_US);
    let mut pipeline = Pipeline::new(config);
    let mut pose = start;
    let mut out = Vec::new();
    for k in 0..frames {
        let next = pose.advance(&motion, DT_US as f32 * 1e-6);
        let mut f = field(&cam, &pose, &next);
        corrupt(k, &mut f);
        let t0 = k as u64 * DT_US;
        // The sonar measures along the optical axis.
        let axis = next.orientation.transform_vector(&Vector3::z());
        let range = -next.position.z / axis.z;
        out.push(pipeline.process(&f, t0, t0 + DT_US, &samples, Some(range)));
        pose = next;
    }
    ((out, pose), pipeline.gyro_bias())
}

/// A calibrated gyro: no bias, no online bias estimate (the motions here
/// keep turning one way, which the estimate would take for bias).
fn config() -> PipelineConfig {
    PipelineConfig {
        camera: camera(),
        gyro_bias: Some([0.0; 3]),
        gyro_bias_tau_s: None,
        ..PipelineConfig::default()
    }
}

/// The default online gyro bias estimate.
fn learning() -> PipelineConfig {
    PipelineConfig {
        camera: camera(),
        ..PipelineConfig::default()
    }
}

fn still(velocity: [f32; 3], rate: [f32; 3]) -> Motion {
    Motion {
        velocity: Vector3::from(velocity),
        rate: Vector3::from(rate),
    }
}

#[test]
fn moving_along_plus_x_gives_plus_x_velocity() {
    let (est, _) = run(
        config(),
        Pose::level(0.46, 0.0),
        still([0.3, 0.0, 0.0], [0.0; 3]),
        5,
        |_, _| {},
    );
    for e in &est {
        assert_eq!(e.status, FrameStatus::Ok);
        assert!(e.quality > 200, "quality {}", e.quality);
        assert!(
            (e.velocity[0] - 0.3).abs() < 2e-3 && e.velocity[1].abs() < 2e-3,
            "{:?}",
            e.velocity
        );
        assert!(e.yaw_rate.abs() < 1e-3);
        assert!((e.scale - 1.0).abs() < 1e-4);
    }
    let last = est.last().unwrap();
    assert!((last.position[0] - 0.3 * 5.0 * DT_US as f32 * 1e-6).abs() < 1e-3);
}

#[test]
fn moving_along_plus_y_gives_plus_y_velocity() {
    let (est, _) = run(
        config(),
        Pose::level(1.5, 0.0),
        still([0.0, -0.8, 0.0], [0.0; 3]),
        3,
        |_, _| {},
    );
    for e in &est {
        assert!(
            (e.velocity[1] + 0.8).abs() < 5e-3 && e.velocity[0].abs() < 5e-3,
            "{:?}",
            e.velocity
        );
        assert_eq!(e.distance_m, Some(1.5));
    }
}

#[test]
fn velocity_is_in_the_current_heading_frame() {
    // Heading 90°: world +x is body −y.
    let start = Pose::level(0.5, core::f32::consts::FRAC_PI_2);
    let (est, _) = run(
        config(),
        start,
        still([0.4, 0.0, 0.0], [0.0; 3]),
        2,
        |_, _| {},
    );
    let v = est[1].velocity;
    assert!(v[0].abs() < 3e-3 && (v[1] + 0.4).abs() < 3e-3, "{v:?}");
}

#[test]
fn yaw_rate_and_integrated_yaw_follow_rotation_about_the_optical_axis() {
    let (est, pose) = run(
        config(),
        Pose::level(0.46, 0.0),
        still([0.2, 0.1, 0.0], [0.0, 0.0, 0.6]),
        30,
        |_, _| {},
    );
    for e in &est {
        assert!((e.yaw_rate - 0.6).abs() < 5e-3, "yaw rate {}", e.yaw_rate);
    }
    let yaw = est.last().unwrap().yaw;
    assert!(
        (yaw - 0.6 * 30.0 * DT_US as f32 * 1e-6).abs() < 5e-3,
        "yaw {yaw}"
    );
    // Position integrated in the first frame's heading matches the truth.
    let p = est.last().unwrap().position;
    let err = (p[0] - pose.position.x).hypot(p[1] - pose.position.y);
    assert!(err < 5e-3, "position {p:?} vs {:?}", pose.position);
}

#[test]
fn roll_and_pitch_are_removed_and_reported_as_flow_angles() {
    let motion = still([0.0; 3], [0.9, -0.6, 0.0]);
    let (est, _) = run(config(), Pose::level(0.8, 0.0), motion, 6, |_, _| {});
    for e in &est {
        let g = e.gyro_rad.unwrap();
        assert!(
            e.velocity[0].abs() < 5e-3 && e.velocity[1].abs() < 5e-3,
            "{:?}",
            e.velocity
        );
        assert!(
            (e.flow_rad[0] - g[0]).abs() < 1e-3,
            "{:?} vs {g:?}",
            e.flow_rad
        );
        assert!(
            (e.flow_rad[1] - g[1]).abs() < 1e-3,
            "{:?} vs {g:?}",
            e.flow_rad
        );
        assert!(e.yaw_rate.abs() < 5e-3);
    }
}

#[test]
fn translation_with_wobble_is_measured_on_a_tilted_camera() {
    let start = Pose {
        position: Vector3::new(0.0, 0.0, -2.0),
        orientation: UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.0)),
    };
    let motion = still([1.2, 0.5, 0.0], [0.5, 0.3, 0.2]);
    let (est, pose) = run(config(), start, motion, 10, |_, _| {});
    // Truth: world velocity in the current level heading frame.
    let (_, _, yaw) = pose.orientation.euler_angles();
    let v = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, yaw))
        .inverse_transform_vector(&motion.velocity);
    let e = est.last().unwrap();
    let err = (e.velocity[0] - v.x).hypot(e.velocity[1] - v.y);
    assert!(err < 0.02 * 1.3, "{:?} vs {v:?}", e.velocity);
}

#[test]
fn gyro_bias_is_learnt_and_removed() {
    // 1–2 °/s of bias per axis, as an uncalibrated L3GD20H shows.
    let bias = Vector3::new(0.03, -0.02, 0.015);
    let motion = still([0.3, 0.1, 0.0], [0.0, 0.0, 0.2]);
    let ((est, _), learnt) = run_biased(
        learning(),
        Pose::level(0.46, 0.0),
        motion,
        120,
        bias,
        |_, _| {},
    );
    for (l, b) in learnt.iter().zip(bias.iter()) {
        assert!((l - b).abs() < 2e-4, "learnt {learnt:?} vs {bias:?}");
    }
    let last = est.last().unwrap();
    let g = last.gyro_rad.unwrap();
    assert!(
        g[0].abs() < 1e-5 && g[1].abs() < 1e-5,
        "corrected gyro {g:?}"
    );
    // About z the bias is learnt from the image, so the reported gyro
    // integral keeps it: it stays a measurement independent of the image.
    assert!(
        (g[2] - (0.2 + bias.z) * DT_US as f32 * 1e-6).abs() < 1e-5,
        "{g:?}"
    );
    // Without the correction 0.03 rad/s would bias the velocity by ~0.014 m/s.
    let yaw = last.yaw;
    let v = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, yaw))
        .inverse_transform_vector(&motion.velocity);
    assert!(
        (last.velocity[0] - v.x).abs() < 2e-3 && (last.velocity[1] - v.y).abs() < 2e-3,
        "{:?} vs {v:?}",
        last.velocity
    );
}

#[test]
fn a_known_gyro_bias_is_used_from_the_first_frame() {
    let bias = Vector3::new(0.03, -0.02, 0.0);
    let known = PipelineConfig {
        gyro_bias: Some(bias.into()),
        ..learning()
    };
    let ((est, _), _) = run_biased(
        known,
        Pose::level(0.46, 0.0),
        still([0.3, 0.0, 0.0], [0.0; 3]),
        2,
        bias,
        |_, _| {},
    );
    let g = est[0].gyro_rad.unwrap();
    assert!(g[0].abs() < 1e-6 && g[1].abs() < 1e-6, "{g:?}");
    assert!(
        (est[0].velocity[0] - 0.3).abs() < 2e-3,
        "{:?}",
        est[0].velocity
    );
}

#[test]
fn outliers_do_not_move_the_estimate() {
    let corrupt = |k: usize, f: &mut MotionField| {
        for (i, v) in f.vectors.iter_mut().enumerate() {
            if (i * 7 + k).is_multiple_of(5) {
                v.prev[0] += 25.0 + (i % 13) as f32;
                v.prev[1] -= 10.0 + (i % 7) as f32;
            }
        }
    };
    let (est, _) = run(
        config(),
        Pose::level(0.46, 0.0),
        still([0.25, -0.15, 0.0], [0.0; 3]),
        4,
        corrupt,
    );
    for e in &est {
        assert!((e.velocity[0] - 0.25).abs() < 2e-3 && (e.velocity[1] + 0.15).abs() < 2e-3);
        assert!(
            e.inliers >= 715 && e.inliers <= 725,
            "inliers {}",
            e.inliers
        );
        assert!(e.quality < 210 && e.quality > 190, "quality {}", e.quality);
    }
}

#[test]
fn hovering_is_valid_zero_motion() {
    let (est, _) = run(
        config(),
        Pose::level(0.46, 0.0),
        still([0.0; 3], [0.0; 3]),
        3,
        |_, _| {},
    );
    for e in &est {
        assert_eq!(e.status, FrameStatus::Ok);
        assert!(e.quality > 200);
        assert!(e.velocity[0].abs() < 1e-4 && e.velocity[1].abs() < 1e-4);
    }
}

/// The quality of a hovering frame whose field is rounded to `step_px`,
/// over one interval at `fps`.
fn hover_quality(step_px: f32, fps: u64) -> u8 {
    let pose = Pose::level(1.0, 0.0);
    let mut f = field(&camera(), &pose, &pose);
    f.step_px = step_px;
    let dt_us = 1_000_000 / fps;
    let samples = gyro(Vector3::zeros(), 2 * dt_us);
    let e = Pipeline::new(config()).process(&f, 0, dt_us, &samples, Some(1.0));
    assert_eq!(e.status, FrameStatus::Ok, "{step_px} px, {fps} fps");
    e.quality
}

#[test]
fn a_field_too_coarse_for_the_frame_rate_lowers_the_quality() {
    // CME's 2-px vectors: 0.033 rad/s of rounding at 30 fps, 0.098 at 90.
    assert_eq!(hover_quality(2.0, 30), 255);
    let at_90 = hover_quality(2.0, 90);
    assert!((85..=97).contains(&at_90), "2 px at 90 fps: {at_90}");
    // Quarter-pel and unrounded fields keep full quality at any rate.
    assert_eq!(hover_quality(0.25, 90), 255);
    assert_eq!(hover_quality(0.0, 90), 255);
}

#[test]
fn failures_give_quality_zero_and_no_guess_and_no_range_keeps_the_image_motion() {
    let mut pipeline = Pipeline::new(config());
    let samples = gyro(Vector3::zeros(), 200_000);
    let empty = MotionField::new(480, 480);
    let e = pipeline.process(&empty, 0, DT_US, &samples, Some(0.5));
    assert_eq!((e.quality, e.status), (0, FrameStatus::NoMotionInfo));
    assert_eq!(e.velocity, [0.0; 2]);
    assert_eq!(e.position, [0.0; 2]);

    let cam = camera();
    let a = Pose::level(0.5, 0.0);
    let b = a.advance(&still([0.3, 0.0, 0.0], [0.0; 3]), DT_US as f32 * 1e-6);
    let good = field(&cam, &a, &b);
    let e = pipeline.process(&good, DT_US, 2 * DT_US, &samples, None);
    // Without a range the image motion stands, with the image's quality;
    // there is just no metric velocity.
    let mut ranged = Pipeline::new(config());
    ranged.process(&empty, 0, DT_US, &samples, Some(0.5));
    let with_range = ranged.process(&good, DT_US, 2 * DT_US, &samples, Some(0.5));
    assert_eq!(e.status, FrameStatus::NoRange);
    assert!(e.quality > 200, "{e:?}");
    assert_eq!(
        (e.quality, e.flow_rad),
        (with_range.quality, with_range.flow_rad)
    );
    assert_eq!(e.velocity, [0.0; 2]);
    assert_eq!(e.position, [0.0; 2]);
    assert_eq!(e.distance_m, None);

    let mut few = good.clone();
    few.vectors.truncate(10);
    let e = pipeline.process(&few, 2 * DT_US, 3 * DT_US, &samples, Some(0.5));
    assert_eq!((e.quality, e.status), (0, FrameStatus::TooFewVectors));

    let e = pipeline.process(&good, 3 * DT_US, 3 * DT_US, &samples, Some(0.5));
    assert_eq!((e.quality, e.status), (0, FrameStatus::BadInterval));

    let mut noise = good.clone();
    for (i, v) in noise.vectors.iter_mut().enumerate() {
        v.prev[0] += ((i * 37) % 61) as f32 - 30.0;
        v.prev[1] += ((i * 53) % 47) as f32 - 23.0;
    }
    let e = pipeline.process(&noise, 4 * DT_US, 5 * DT_US, &samples, Some(0.5));
    assert_eq!((e.quality, e.status), (0, FrameStatus::NoConsensus));
}

/// Every vector matched one period of a periodic ground (30 px, a brick
/// row at 1 m) off in frames 10–12: a consensus, but a jump of 1.7 m/s in
/// a thirtieth of a second.
fn aliased(k: usize, f: &mut MotionField) {
    if (10..13).contains(&k) {
        f.vectors.iter_mut().for_each(|v| v.prev[1] += 30.0);
    }
}

#[test]
fn a_velocity_jump_no_vehicle_makes_is_refused_and_the_track_goes_on() {
    let motion = still([0.5, 0.2, 0.0], [0.0; 3]);
    let (est, pose) = run(config(), Pose::level(1.0, 0.0), motion, 30, aliased);
    for (k, e) in est.iter().enumerate() {
        if (10..13).contains(&k) {
            assert_eq!((e.status, e.quality), (FrameStatus::Implausible, 0), "{k}");
        } else {
            assert_eq!(e.status, FrameStatus::Ok, "{k}: {e:?}");
        }
    }
    // The refused frames are bridged with the last velocity.
    let last = est.last().unwrap();
    let error = (last.position[0] - pose.position.x).hypot(last.position[1] - pose.position.y);
    assert!(error < 0.005, "position error {error} m");

    let ungated = PipelineConfig {
        max_acceleration: None,
        ..config()
    };
    let (est, _) = run(ungated, Pose::level(1.0, 0.0), motion, 30, aliased);
    assert_eq!(est[10].status, FrameStatus::Ok);
    let jump = (est[10].velocity[0] - 0.5).hypot(est[10].velocity[1] - 0.2);
    assert!(jump > 1.5, "the aliased frame reads {:?}", est[10].velocity);
}

#[test]
fn the_next_frame_is_expected_to_move_like_the_last_well_measured_one() {
    let cam = camera();
    let motion = still([0.4, -0.3, 0.0], [0.05, -0.08, 0.6]);
    let samples = gyro(motion.rate, 400_000);
    let a = Pose::level(0.8, 0.3);
    let b = a.advance(&motion, DT_US as f32 * 1e-6);
    let f = field(&cam, &a, &b);
    let mut pipeline = Pipeline::new(config());
    assert_eq!(pipeline.expected_motion(), None);
    pipeline.process(&f, 0, DT_US, &samples, Some(0.8));
    let expected = pipeline.expected_motion().expect("a well measured frame");
    let mut errors: Vec<f32> = f
        .vectors
        .iter()
        .map(|v| {
            let o = expected.offset_at(v.cur);
            (v.cur[0] + o[0] - v.prev[0]).hypot(v.cur[1] + o[1] - v.prev[1])
        })
        .collect();
    errors.sort_by(f32::total_cmp);
    let (median, worst) = (errors[errors.len() / 2], errors[errors.len() - 1]);
    // Exact at the centre; the lens distortion is neglected away from it.
    assert!(
        median < 0.3 && worst < 3.0,
        "median {median} px, worst {worst} px"
    );

    // A fit with few inliers does not steer the next search, and a lost
    // frame longer after the last good one than a gap is bridged forgets it.
    let mut few = f.clone();
    few.vectors.truncate(60);
    pipeline.process(&few, DT_US, 2 * DT_US, &samples, Some(0.8));
    assert_eq!(pipeline.expected_motion(), Some(expected));
    let empty = MotionField::new(480, 480);
    pipeline.process(&empty, 2 * DT_US, 3 * DT_US, &samples, Some(0.8));
    assert_eq!(pipeline.expected_motion(), Some(expected));
    pipeline.process(&empty, 3 * DT_US, 9 * DT_US, &samples, Some(0.8));
    assert_eq!(pipeline.expected_motion(), None);
}

#[test]
fn a_short_gap_is_bridged_with_the_last_velocity_and_a_long_one_is_not() {
    let mut pipeline = Pipeline::new(config());
    let samples = gyro(Vector3::zeros(), 2_000_000);
    let cam = camera();
    let a = Pose::level(0.5, 0.0);
    let b = a.advance(&still([0.3, 0.0, 0.0], [0.0; 3]), DT_US as f32 * 1e-6);
    let good = field(&cam, &a, &b);
    let empty = MotionField::new(480, 480);
    let first = pipeline.process(&good, 0, DT_US, &samples, Some(0.5));
    let gap = pipeline.process(&empty, DT_US, 2 * DT_US, &samples, Some(0.5));
    assert_eq!(gap.quality, 0);
    assert!((gap.position[0] - 2.0 * first.position[0]).abs() < 1e-5);
    // Far beyond the hold time the position stays.
    let later = pipeline.process(&empty, 20 * DT_US, 21 * DT_US, &samples, Some(0.5));
    let stays = pipeline.process(&empty, 21 * DT_US, 22 * DT_US, &samples, Some(0.5));
    assert_eq!(later.position, stays.position);
}

#[test]
fn cme_buffers_through_the_pipeline() {
    // Quantize a perfect field like the encoder does (even pixels) and feed
    // it through the CME parser and selection.
    let cam = CameraModel::default();
    let a = Pose::level(0.46, 0.0);
    let motion = still([0.35, -0.2, 0.0], [0.0, 0.0, 0.3]);
    let b = a.advance(&motion, DT_US as f32 * 1e-6);
    let exact = field(&cam, &a, &b);
    let (cols, rows) = cme::grid(480, 480);
    let mut buf = vec![0u8; cme::frame_bytes(480, 480)];
    for v in &exact.vectors {
        let col = (v.cur[0] / 16.0) as usize;
        let row = (v.cur[1] / 16.0) as usize;
        let even = |d: f32| ((d / 2.0).round() * 2.0) as i8;
        let at = (row * cols + col) * 4;
        buf[at] = even(v.prev[0] - v.cur[0]) as u8;
        buf[at + 1] = even(v.prev[1] - v.cur[1]) as u8;
        buf[at + 2..at + 4].copy_from_slice(&300u16.to_le_bytes());
    }
    assert_eq!(rows, 30);
    let frame = CmeFrame::parse(&buf, 480, 480).unwrap();
    let mut f = MotionField::default();
    cme::select(&frame, 1000, false, &mut f);
    let mut pipeline = Pipeline::new(PipelineConfig::default());
    let e = pipeline.process(&f, 0, DT_US, &gyro(motion.rate, 100_000), Some(0.46));
    assert_eq!(e.status, FrameStatus::Ok);
    // The scene moves ~10 px per frame; quantized vectors still average out
    // to well within one pixel (0.026 m/s at 0.46 m and 30 fps).
    assert!(
        (e.velocity[0] - 0.35).abs() < 0.02 && (e.velocity[1] + 0.2).abs() < 0.02,
        "{:?}",
        e.velocity
    );
    assert!((e.yaw_rate - 0.3).abs() < 0.05, "{}", e.yaw_rate);
}

#[test]
fn latest_range_respects_the_timeout() {
    let readings = [
        RangeSample {
            t_us: 100_000,
            distance_m: 0.5,
        },
        RangeSample {
            t_us: 200_000,
            distance_m: f32::NAN,
        },
        RangeSample {
            t_us: 300_000,
            distance_m: 0.7,
        },
    ];
    assert_eq!(latest_range(&readings, 50_000, 500_000), None);
    assert_eq!(latest_range(&readings, 250_000, 500_000), Some(0.5));
    assert_eq!(latest_range(&readings, 300_000, 500_000), Some(0.7));
    assert_eq!(latest_range(&readings, 900_000, 500_000), None);
    assert_eq!(latest_range(&readings, 700_000, 500_000), Some(0.7));
    assert_eq!(latest_range(&[], 700_000, 500_000), None);
}

#[test]
fn latest_range_rejects_an_isolated_outlier_without_lag() {
    let at = |t_us: u64, distance_m: f32| RangeSample { t_us, distance_m };
    // A max-range echo between good readings is replaced by the median.
    let spike = [at(0, 0.46), at(100_000, 0.461), at(200_000, 5.0)];
    assert_eq!(latest_range(&spike, 210_000, 500_000), Some(0.461));
    // A genuine climb is followed at once.
    let climb = [at(0, 1.0), at(100_000, 1.03), at(200_000, 1.06)];
    assert_eq!(latest_range(&climb, 210_000, 500_000), Some(1.06));
    // A real step (e.g. flying over a box) wins once it is confirmed.
    let step = [at(0, 1.0), at(100_000, 0.6), at(200_000, 0.6)];
    assert_eq!(latest_range(&step, 210_000, 500_000), Some(0.6));
}

/// Descends from 0.32 m at 0.3 m/s while moving sideways at 0.5 m/s, with
/// a fresh sonar reading every third frame that cannot read below 0.3 m;
/// returns the last frame's distance, velocity x and true height.
fn descend_below_the_floor(config: PipelineConfig) -> (f32, f32, f32) {
    let cam = camera();
    let motion = still([0.5, 0.0, 0.3], [0.0; 3]);
    let mut pipeline = Pipeline::new(config);
    let samples = gyro(Vector3::zeros(), 2_000_000);
    let mut pose = Pose::level(0.32, 0.0);
    let mut reading = RangeSample::default();
    let mut last = None;
    for k in 0..12u64 {
        let next = pose.advance(&motion, DT_US as f32 * 1e-6);
        if k % 3 == 0 {
            reading = RangeSample {
                t_us: k * DT_US,
                distance_m: (-pose.position.z).max(0.3),
            };
        }
        let f = field(&cam, &pose, &next);
        let e = pipeline.process_reading(&f, k * DT_US, (k + 1) * DT_US, &samples, Some(reading));
        last = Some((e.distance_m.unwrap(), e.velocity[0], -next.position.z));
        pose = next;
    }
    last.unwrap()
}

#[test]
fn below_the_rangefinder_floor_the_range_follows_the_image() {
    let (distance, vx, height) = descend_below_the_floor(config());
    assert!(height < 0.21, "{height}");
    assert!(
        (distance - height).abs() < 0.01,
        "{distance} m at {height} m"
    );
    assert!((vx - 0.5).abs() < 0.02, "{vx} m/s");
    // Taking each floor reading as the distance (carried on for the two
    // frames after it) reads 0.26 m at 0.20 m: 30 % fast.
    let floorless = PipelineConfig {
        range_floor_m: None,
        ..config()
    };
    let (distance, vx, _) = descend_below_the_floor(floorless);
    assert!(distance > 0.25 && vx > 0.6, "{distance} m, {vx} m/s");
}

#[test]
fn a_stale_range_reading_is_carried_forward_with_the_image_scale() {
    // Descending at 0.4 m/s from 1 m while moving sideways; the only sonar
    // reading is from the first frame time.
    let cam = camera();
    let motion = still([0.5, 0.0, 0.4], [0.0; 3]);
    let mut pipeline = Pipeline::new(config());
    let samples = gyro(Vector3::zeros(), 1_000_000);
    let reading = RangeSample {
        t_us: 0,
        distance_m: 1.0,
    };
    let mut pose = Pose::level(1.0, 0.0);
    for k in 0..8u64 {
        let next = pose.advance(&motion, DT_US as f32 * 1e-6);
        let f = field(&cam, &pose, &next);
        let e = pipeline.process_reading(&f, k * DT_US, (k + 1) * DT_US, &samples, Some(reading));
        let height = -next.position.z;
        let d = e.distance_m.unwrap();
        assert!(
            (d - height).abs() < 2e-3,
            "frame {k}: distance {d} vs {height}"
        );
        assert!(
            (e.velocity[0] - 0.5).abs() < 5e-3,
            "frame {k}: {:?}",
            e.velocity
        );
        pose = next;
    }
    // The plain call takes the range as current: no carrying forward.
    let mut plain = Pipeline::new(config());
    let a = Pose::level(0.8, 0.0);
    let b = a.advance(&motion, DT_US as f32 * 1e-6);
    let e = plain.process(&field(&cam, &a, &b), 0, DT_US, &samples, Some(0.9));
    assert_eq!(e.distance_m, Some(0.9));
    let readings = [reading];
    assert_eq!(latest_range_reading(&readings, 10, 500_000), Some(reading));
}

#[test]
fn point_order_does_not_matter() {
    // Block centres are cached by index: a field in another order must
    // still give the same motion.
    let cam = camera();
    let a = Pose::level(0.6, 0.0);
    let b = a.advance(
        &still([0.2, -0.3, 0.0], [0.0, 0.0, 0.4]),
        DT_US as f32 * 1e-6,
    );
    let f = field(&cam, &a, &b);
    let mut reversed = f.clone();
    reversed.vectors.reverse();
    let samples = gyro(Vector3::zeros(), 200_000);
    let mut pipeline = Pipeline::new(config());
    let e1 = pipeline.process(&f, 0, DT_US, &samples, Some(0.6));
    let e2 = pipeline.process(&reversed, DT_US, 2 * DT_US, &samples, Some(0.6));
    for (x, y) in e1.velocity.iter().zip(e2.velocity) {
        assert!(
            (x - y).abs() < 1e-4,
            "{:?} vs {:?}",
            e1.velocity,
            e2.velocity
        );
    }
    assert!((e1.yaw_rate - e2.yaw_rate).abs() < 1e-3);
}

/// `f` with every match point moved to the even-pixel displacement the
/// VideoCore's CME reports.
fn quantized(mut f: MotionField) -> MotionField {
    for v in f.vectors.iter_mut() {
        for axis in 0..2 {
            let d = v.prev[axis] - v.cur[axis];
            v.prev[axis] = v.cur[axis] + 2.0 * (d / 2.0).round();
        }
    }
    f.step_px = 2.0;
    f
}

/// Yaw error (rad) after `still_frames` at rest and 90 frames of a slow
/// turn while driving, with a biased, noisy gyro and CME-rounded vectors.
fn yaw_error_after_slow_turn(still_frames: usize) -> f32 {
    let bias = Vector3::new(0.02, -0.01, 0.03);
    let cam = camera();
    let rest = still([0.0; 3], [0.0; 3]);
    // 1.1 °/s: 0.04° per frame, 0.16 px at the frame's edge.
    let turn = still([0.2, 0.05, 0.0], [0.0, 0.0, 0.02]);
    let frames = still_frames + 90;
    let mut pipeline = Pipeline::new(learning());
    let mut pose = Pose::level(0.46, 0.0);
    let mut true_yaw = 0.0;
    let mut noise = 12345u32;
    let mut last = None;
    for k in 0..frames {
        let motion = if k < still_frames { rest } else { turn };
        let t0 = k as u64 * DT_US;
        let samples: Vec<GyroSample> = (0..=DT_US / 1250 + 1)
            .map(|i| {
                // A deterministic ±0.2 °/s of sample noise.
                noise = noise.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let n = (noise >> 8) as f32 / (1u32 << 24) as f32 - 0.5;
                GyroSample {
                    t_us: t0 + i * 1250,
                    rate: (motion.rate + bias + Vector3::repeat(0.012 * n)).into(),
                }
            })
            .collect();
        let next = pose.advance(&motion, DT_US as f32 * 1e-6);
        let f = quantized(field(&cam, &pose, &next));
        last = Some(pipeline.process(&f, t0, t0 + DT_US, &samples, Some(0.46)));
        true_yaw += motion.rate.z * DT_US as f32 * 1e-6;
        pose = next;
    }
    (last.unwrap().yaw - true_yaw).abs()
}

#[test]
fn a_still_start_calibrates_the_gyro_and_the_yaw_follows_it() {
    let calibrated = yaw_error_after_slow_turn(45);
    let image_only = yaw_error_after_slow_turn(0);
    eprintln!("yaw error: {calibrated} rad after a still start, {image_only} rad without");
    assert!(calibrated < 1e-3, "{calibrated} rad");
    assert!(
        image_only > 3.0 * calibrated,
        "{image_only} vs {calibrated} rad"
    );
}

#[test]
fn standing_still_reads_as_still_despite_an_unknown_gyro_bias() {
    // 1.7 °/s of bias about x and y would derotate a still image into
    // ~0.5 px of false motion per frame (0.013 m/s at 0.46 m).
    let bias = Vector3::new(0.03, -0.03, 0.01);
    let pose = Pose::level(0.46, 0.0);
    let still_field = quantized(field(&camera(), &pose, &pose));
    let samples = gyro(bias, 40 * DT_US);
    let mut pipeline = Pipeline::new(learning());
    let mut last = None;
    for k in 0..30u64 {
        let e = pipeline.process(
            &still_field,
            k * DT_US,
            (k + 1) * DT_US,
            &samples,
            Some(0.46),
        );
        if k >= 2 {
            let speed = e.velocity[0].hypot(e.velocity[1]);
            assert!(speed < 1e-3, "frame {k}: {:?}", e.velocity);
        }
        last = Some(e);
    }
    let e = last.unwrap();
    assert!(
        e.position[0].hypot(e.position[1]) < 2e-3,
        "{:?}",
        e.position
    );
}

/// Frames of a camera at 0.5 m moving at 0.3 m/s along x, with `reading`
/// as every range reading, through the frame processor.
fn processed_with_range(reading: f32) -> Vec<piflow::estimation::odometry::Estimate> {
    let cam = camera();
    let mut processor = FrameProcessor::new(ProcessorConfig {
        pipeline: config(),
        ..ProcessorConfig::default()
    });
    let motion = still([0.3, 0.0, 0.0], [0.0; 3]);
    let mut pose = Pose::level(0.5, 0.0);
    let mut frame = SensorFrame::boxed();
    let mut out = Vec::new();
    for k in 0..6u64 {
        let next = pose.advance(&motion, DT_US as f32 * 1e-6);
        frame.t_us = k * DT_US;
        frame.field = field(&cam, &pose, &next);
        frame.range.clear();
        frame
            .range
            .push(RangeSample {
                t_us: frame.t_us,
                distance_m: reading,
            })
            .unwrap();
        out.extend(processor.process(&frame));
        pose = next;
    }
    out
}

#[test]
fn readings_outside_the_range_limits_are_no_distance() {
    let good = processed_with_range(0.5);
    assert!(good.iter().all(|e| e.status == FrameStatus::Ok), "{good:?}");
    assert!((good[4].velocity[0] - 0.3).abs() < 0.01, "{:?}", good[4]);
    // A no-target reading (5 m), one beyond it and nonsense: the image
    // motion stays, the metric velocity goes.
    for reading in [5.0, 7.0, 1e38, f32::INFINITY, 0.1, -1.0] {
        for e in processed_with_range(reading) {
            assert_eq!(e.status, FrameStatus::NoRange, "{reading}: {e:?}");
            assert_eq!((e.velocity, e.distance_m), ([0.0; 2], None), "{reading}");
            assert!(e.quality > 200, "{reading}: {e:?}");
            assert!(
                e.flow_rad[1].abs() > 1e-3,
                "{reading}: the flow angles stay"
            );
        }
    }
}

/// Feeds `frames` intervals from `first` on of a camera at rest or turning
/// at `rate` (about z, rad/s) under a gyro reading `bias` on top;
/// `field_of` makes each interval's field from its index and the true
/// poses.
fn feed(
    pipeline: &mut Pipeline,
    first: usize,
    frames: usize,
    rate: f32,
    bias: Vector3<f32>,
    field_of: impl Fn(usize, &Pose, &Pose) -> MotionField,
) -> piflow::estimation::odometry::Estimate {
    let motion = still([0.0; 3], [0.0, 0.0, rate]);
    let samples = gyro(motion.rate + bias, DT_US * (first + frames) as u64 + DT_US);
    let dt = DT_US as f32 * 1e-6;
    let mut pose = Pose::level(0.46, rate * dt * first as f32);
    let mut last = None;
    for k in first..first + frames {
        let next = pose.advance(&motion, dt);
        let t0 = k as u64 * DT_US;
        last = Some(pipeline.process(
            &field_of(k, &pose, &next),
            t0,
            t0 + DT_US,
            &samples,
            Some(0.46),
        ));
        pose = next;
    }
    last.unwrap()
}

#[test]
fn a_turn_through_lost_frames_follows_the_gyro_before_its_bias_is_known() {
    let bias = Vector3::new(0.0, 0.0, 0.01);
    let mut pipeline = Pipeline::new(learning());
    let exact = |_, a: &Pose, b: &Pose| quantized(field(&camera(), a, b));
    // No still start: the yaw follows the image, then a second of lost
    // frames in the middle of a 0.5 rad/s turn.
    let seen = feed(&mut pipeline, 0, 30, 0.5, bias, exact);
    assert!(!pipeline.yaw_from_gyro());
    let lost = feed(&mut pipeline, 30, 30, 0.5, bias, |_, _, _| {
        MotionField::new(480, 480)
    });
    let error = (lost.yaw - seen.yaw) - 0.5 * 30.0 * DT_US as f32 * 1e-6;
    // The bias (0.01 rad/s) over the second; without the gyro the turn
    // would stop with the last rate held 0.1 s (0.45 rad short).
    assert!(error.abs() < 0.02, "yaw error {error} rad");
}

/// The field of a still camera over weak texture as the encoder reports
/// it: 40 % of the vectors right (zero), the others one 2-px step
/// off along x, y or both, in random directions, changing every frame.
fn scattered_wrong_vectors(frame: usize, a: &Pose, b: &Pose) -> MotionField {
    let mut f = field(&camera(), a, b);
    let mut state = frame as u32 ^ 0x2545_f491;
    for v in f.vectors.iter_mut() {
        state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        // Per axis: zero 10 times in 16, a step either way 3 times.
        let step = |bits: u32| match (state >> bits) & 15 {
            0..=9 => 0.0,
            10..=12 => 2.0,
            _ => -2.0,
        };
        v.prev = [v.prev[0] + step(20), v.prev[1] + step(26)];
    }
    f
}

#[test]
fn scattered_wrong_vectors_do_not_keep_a_standing_vehicle_from_calibrating() {
    let bias = Vector3::new(0.02, -0.01, 0.03);
    let mut pipeline = Pipeline::new(learning());
    feed(&mut pipeline, 0, 60, 0.0, bias, scattered_wrong_vectors);
    assert!(pipeline.yaw_from_gyro(), "the gyro alone showed the rest");
    let z = pipeline.gyro_bias()[2];
    assert!((z - bias.z).abs() < 1e-3, "z bias {z}");
}

#[test]
fn a_steady_turn_the_image_sees_is_not_taken_for_bias() {
    // 0.1 rad/s: 3.3e-3 rad per frame, 1 px at the corners; the gyro
    // reads it as steady as a bias.
    let mut pipeline = Pipeline::new(learning());
    let exact = |_, a: &Pose, b: &Pose| field(&camera(), a, b);
    feed(&mut pipeline, 0, 60, 0.1, Vector3::zeros(), exact);
    assert!(!pipeline.yaw_from_gyro(), "bias {:?}", pipeline.gyro_bias());
}

#[test]
fn a_gyro_reading_turns_long_is_corrected_by_the_image() {
    // 1.5 s still, then 4.5 s of a 0.5 rad/s turn; the gyro reads 1.5 %
    // long.
    let (bias, scale) = (Vector3::new(0.01, -0.01, 0.02), 1.015);
    let dt = DT_US as f32 * 1e-6;
    let mut pipeline = Pipeline::new(learning());
    let mut pose = Pose::level(0.46, 0.0);
    let mut true_yaw = 0.0;
    let mut last = None;
    for k in 0..180u64 {
        let rate = if k < 45 { 0.0 } else { 0.5 };
        let motion = still([0.0; 3], [0.0, 0.0, rate]);
        let samples = gyro(motion.rate * scale + bias, (k + 2) * DT_US);
        let next = pose.advance(&motion, dt);
        let f = field(&camera(), &pose, &next);
        last = Some(pipeline.process(&f, k * DT_US, (k + 1) * DT_US, &samples, Some(0.46)));
        true_yaw += rate * dt;
        pose = next;
    }
    assert!(pipeline.yaw_from_gyro());
    let error = last.unwrap().yaw - wrap(true_yaw);
    // Uncorrected: 1.5 % of 2.25 rad, 0.034 rad.
    assert!(error.abs() < 0.004, "yaw error {error} rad");
}

fn wrap(a: f32) -> f32 {
    (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
}
