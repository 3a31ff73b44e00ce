//! `piflow bench`: speed and accuracy of the per-frame estimation on
//! synthetic 30×30 fields with outliers and a known true transform.
//!
//! Two figures: the robust similarity fit alone (the work OpenCV's
//! `estimateAffinePartial2D` does; `tests/interop/bench_similarity.py`
//! measures OpenCV on the same fields, written with `--write-fields`) and
//! the whole per-frame path, [`FrameProcessor::process`] with the daemon's
//! default settings (undistortion, derotation, fit, odometry).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::app::settings::default_processor;
use crate::estimation::flow::{FlowVector, MotionField};
use crate::estimation::frame::{FrameProcessor, ProcessorConfig, SensorFrame};
use crate::estimation::motion::ransac::SplitMix64;
use crate::estimation::motion::{CameraModel, Ransac, Similarity};
use crate::estimation::odometry::PipelineConfig;
use crate::estimation::{GyroSample, RangeSample};

/// Magic and version of the field file written by `--write-fields`.
pub const FIELD_FILE_MAGIC: &[u8; 8] = b"PFBENCH1";

/// Command-line options of `piflow bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Number of distinct fields (the default keeps them in cache, as a
    /// field is when its source has just produced it).
    #[arg(long, default_value_t = 50)]
    pub fields: usize,
    /// Passes over all fields for timing.
    #[arg(long, default_value_t = 200)]
    pub passes: usize,
    /// Fraction of outliers per field.
    #[arg(long, default_value_t = 0.2)]
    pub outliers: f32,
    /// Seed of the field generator.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write the fields (and true transforms) for the OpenCV comparison.
    #[arg(long)]
    pub write_fields: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Benchmark the CPU flow estimators instead (block matching,
    /// Lucas-Kanade, PX4Flow's algorithm) on rendered frame pairs.
    #[arg(long)]
    pub flows: bool,
    /// Frame sizes for --flows, comma-separated WxH.
    #[arg(long, default_value = "480x480,640x480")]
    pub sizes: String,
    /// Frame pairs per size for --flows.
    #[arg(long, default_value_t = 20)]
    pub pairs: usize,
    /// Largest translation per axis for --flows, px (the default stays
    /// within the ±4.5 px PX4Flow's algorithm reaches).
    #[arg(long, default_value_t = 3.5)]
    pub max_shift: f64,
    /// Ground texture for --flows: a name (grass, gravel), a PNG path, or
    /// `procedural`.
    #[arg(long, default_value = "grass")]
    pub texture: String,
    /// Write the --flows pairs (and LK points) here, for the OpenCV script.
    #[arg(long)]
    pub write_pairs: Option<PathBuf>,
    /// Per-stage times on a dataset's own frames instead (flow, vector
    /// selection, fit, odometry); `--flow` picks the estimator.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Flow estimator for --dataset: cme, sad or lk.
    #[arg(long, default_value = "cme")]
    pub flow: crate::estimation::flow::FlowKind,
    /// Write the --dataset fields, piflow's fits and inliers here, for
    /// tests/interop/bench_dataset_fit.py.
    #[arg(long)]
    pub write_fits: Option<PathBuf>,
}

/// `480x480,640x480` → sizes.
#[cfg(feature = "sim")]
fn parse_sizes(text: &str) -> Result<Vec<(u32, u32)>, String> {
    text.split(',')
        .map(|s| {
            let (w, h) = s.split_once('x').ok_or(format!("{s:?}: expected WxH"))?;
            let n = |v: &str| v.parse::<u32>().map_err(|_| format!("{s:?}: bad size"));
            Ok((n(w)?, n(h)?))
        })
        .collect()
}

/// One synthetic field in ideal pixels about the principal point.
#[derive(Clone, Debug)]
pub struct BenchField {
    /// The true transform previous → current.
    pub truth: Similarity,
    /// Points in the previous frame.
    pub prev: Vec<[f32; 2]>,
    /// Points in the current frame.
    pub cur: Vec<[f32; 2]>,
}

/// Grid side of a 480×480 frame in 16×16 macroblocks.
const GRID: usize = 30;

/// Generates `count` fields: random similarity (±20 px, ±3°, ±2 % scale),
/// inliers with ±1 px uniform noise (the 2-px resolution of CME vectors),
/// `outliers` of the vectors replaced by random ones within ±64 px.
pub fn generate(count: usize, outliers: f32, seed: u64) -> Vec<BenchField> {
    let mut rng = SplitMix64::new(seed);
    let mut uniform = move |lo: f32, hi: f32| {
        lo + (hi - lo) * ((rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32)
    };
    (0..count)
        .map(|_| {
            let truth = Similarity::from_parts(
                uniform(0.98, 1.02),
                uniform(-3.0, 3.0).to_radians(),
                [uniform(-20.0, 20.0), uniform(-20.0, 20.0)],
            );
            let (mut prev, mut cur) = (Vec::new(), Vec::new());
            for k in 0..GRID * GRID {
                let c = [
                    (k % GRID) as f32 * 16.0 - 232.0,
                    (k / GRID) as f32 * 16.0 - 232.0,
                ];
                // The field comes from the current frame's grid: invert the truth.
                let exact = truth.apply_inverse(c).unwrap_or(c);
                let p = if uniform(0.0, 1.0) < outliers {
                    [c[0] + uniform(-64.0, 64.0), c[1] + uniform(-64.0, 64.0)]
                } else {
                    [exact[0] + uniform(-1.0, 1.0), exact[1] + uniform(-1.0, 1.0)]
                };
                prev.push(p);
                cur.push(c);
            }
            BenchField { truth, prev, cur }
        })
        .collect()
}

/// Mean distance between `model` and `truth` over the 30×30 grid (px): the
/// transfer error of the estimate.
pub fn transfer_error(model: &Similarity, truth: &Similarity) -> f32 {
    let total: f32 = (0..GRID * GRID)
        .map(|k| {
            let p = [
                (k % GRID) as f32 * 16.0 - 232.0,
                (k / GRID) as f32 * 16.0 - 232.0,
            ];
            let (a, b) = (model.apply(p), truth.apply(p));
            (a[0] - b[0]).hypot(a[1] - b[1])
        })
        .sum();
    total / (GRID * GRID) as f32
}

/// Timing and accuracy of one method.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct Measurement {
    /// Mean time per frame (µs).
    pub us_per_frame: f64,
    /// Mean transfer error (px).
    pub transfer_err_px: f64,
    /// Mean rotation error (deg).
    pub angle_err_deg: f64,
    /// Frames without a result.
    pub failures: usize,
}

/// Times [`Ransac::fit`] on the fields and measures its error.
pub fn measure_fit(fields: &[BenchField], passes: usize, config: &PipelineConfig) -> Measurement {
    let mut ransac = Ransac::new(config.ransac);
    let mut results = Vec::with_capacity(fields.len());
    let start = Instant::now();
    for pass in 0..passes.max(1) {
        for f in fields {
            let fit = ransac.fit(&f.prev, &f.cur);
            if pass == 0 {
                results.push(fit.map(|r| r.model));
            }
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let (mut transfer, mut angle, mut failures) = (0.0f64, 0.0f64, 0);
    for (f, model) in fields.iter().zip(&results) {
        match model {
            Some(m) => {
                transfer += f64::from(transfer_error(m, &f.truth));
                angle += f64::from((m.angle() - f.truth.angle()).abs().to_degrees());
            }
            None => failures += 1,
        }
    }
    let ok = (fields.len() - failures).max(1) as f64;
    Measurement {
        us_per_frame: elapsed * 1e6 / (fields.len() * passes.max(1)) as f64,
        transfer_err_px: transfer / ok,
        angle_err_deg: angle / ok,
        failures,
    }
}

/// The fields as raw-pixel motion fields of a distorted camera.
fn motion_fields(fields: &[BenchField], camera: &CameraModel) -> Vec<MotionField> {
    let focal = camera.focal();
    let raw = |p: [f32; 2]| camera.project([p[0] / focal, p[1] / focal]);
    fields
        .iter()
        .map(|f| {
            let mut m = MotionField::new(480, 480);
            for (p, c) in f.prev.iter().zip(&f.cur) {
                let v = FlowVector {
                    cur: raw(*c),
                    prev: raw(*p),
                    cost: 500,
                };
                // 900 vectors fit the field's capacity.
                let _ = m.vectors.push(v);
            }
            m
        })
        .collect()
}

/// Gyro period of the benchmark frames (800 Hz), µs.
const GYRO_PERIOD_US: u64 = 1250;

/// Times the whole [`FrameProcessor::process`] per frame (µs): each field
/// as a 30 fps frame with 800 Hz gyro samples and a range reading.
pub fn measure_pipeline(fields: &[BenchField], passes: usize, config: ProcessorConfig) -> f64 {
    let dt = 33_333u64;
    let mut frames: Vec<Box<SensorFrame>> = motion_fields(fields, &config.pipeline.camera)
        .into_iter()
        .zip(1u64..)
        .map(|(field, i)| {
            let mut frame = SensorFrame::boxed();
            let t = i * dt;
            frame.t_us = t;
            frame.field = field;
            frame.gyro_present = true;
            for k in (t - dt) / GYRO_PERIOD_US + 1..=t / GYRO_PERIOD_US {
                let sample = GyroSample {
                    t_us: k * GYRO_PERIOD_US,
                    rate: [0.05, -0.03, 0.1],
                };
                // 27 samples per frame: far below the capacity.
                let _ = frame.gyro.push(sample);
            }
            let _ = frame.range.push(RangeSample {
                t_us: t,
                distance_m: 0.5,
            });
            frame
        })
        .collect();
    let pass_us = (frames.len() as u64 * dt) as i64;
    let mut processor = Box::new(FrameProcessor::new(config));
    let start = Instant::now();
    for _ in 0..passes.max(1) {
        for frame in &frames {
            std::hint::black_box(processor.process(frame));
        }
        for frame in &mut frames {
            frame.shift_time(pass_us);
        }
    }
    let count = (fields.len() * passes.max(1)) as f64;
    start.elapsed().as_secs_f64() * 1e6 / count
}

/// Writes the fields: magic, u32 field count, u32 points per field, then per
/// field the true `a, b, tx, ty` and per point `prev x, prev y, cur x,
/// cur y`, all little-endian f32.
pub fn write_fields(path: &Path, fields: &[BenchField]) -> std::io::Result<()> {
    let mut w = BufWriter::new(File::create(path)?);
    w.write_all(FIELD_FILE_MAGIC)?;
    w.write_all(&(fields.len() as u32).to_le_bytes())?;
    w.write_all(&((GRID * GRID) as u32).to_le_bytes())?;
    for f in fields {
        for v in [f.truth.a, f.truth.b, f.truth.tx, f.truth.ty] {
            w.write_all(&v.to_le_bytes())?;
        }
        for (p, c) in f.prev.iter().zip(&f.cur) {
            for v in [p[0], p[1], c[0], c[1]] {
                w.write_all(&v.to_le_bytes())?;
            }
        }
    }
    w.flush()
}

/// Report of `piflow bench`.
#[derive(Debug, serde::Serialize)]
struct BenchReport {
    fields: usize,
    points_per_field: usize,
    outlier_ratio: f32,
    fit: Measurement,
    pipeline_us_per_frame: f64,
}

/// Runs the benchmark and prints the result.
pub fn run(args: &BenchArgs) -> Result<(), std::io::Error> {
    if args.flows || args.dataset.is_some() {
        #[cfg(feature = "sim")]
        return match &args.dataset {
            Some(dir) => run_dataset(args, dir),
            None => run_flows(args),
        };
        #[cfg(not(feature = "sim"))]
        return Err(std::io::Error::other(
            "--flows and --dataset need a build with the `sim` feature",
        ));
    }
    let fields = generate(args.fields.max(1), args.outliers, args.seed);
    if let Some(path) = &args.write_fields {
        write_fields(path, &fields).map_err(|e| {
            std::io::Error::new(e.kind(), format!("writing {}: {e}", path.display()))
        })?;
    }
    let config = default_processor(CameraModel {
        distortion: [0.05, -0.01, 0.0004, -0.0003, 0.0],
        ..CameraModel::default()
    });
    let fit = measure_fit(&fields, args.passes, &config.pipeline);
    let pipeline_us = measure_pipeline(&fields, args.passes, config);
    let report = BenchReport {
        fields: fields.len(),
        points_per_field: GRID * GRID,
        outlier_ratio: args.outliers,
        fit,
        pipeline_us_per_frame: pipeline_us,
    };
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&report).map_err(std::io::Error::other)?
        );
    } else {
        println!(
            "{} fields of {} vectors, {:.0} % outliers",
            report.fields,
            report.points_per_field,
            report.outlier_ratio * 100.0
        );
        println!(
            "similarity fit   {:8.2} µs/frame  transfer error {:.4} px  angle error {:.4}°  failures {}",
            fit.us_per_frame, fit.transfer_err_px, fit.angle_err_deg, fit.failures
        );
        println!(
            "whole pipeline   {pipeline_us:8.2} µs/frame (undistort, derotate, fit, odometry)"
        );
    }
    Ok(())
}

/// `piflow bench --flows`.
#[cfg(feature = "sim")]
fn run_flows(args: &BenchArgs) -> Result<(), std::io::Error> {
    let options = crate::tool::flow_bench::FlowBenchOptions {
        sizes: parse_sizes(&args.sizes).map_err(std::io::Error::other)?,
        pairs: args.pairs.max(1),
        passes: args.passes.clamp(1, 20),
        max_shift: args.max_shift,
        texture: args.texture.parse().map_err(std::io::Error::other)?,
        seed: args.seed,
        write_pairs: args.write_pairs.clone(),
    };
    let reports = crate::tool::flow_bench::run(&options).map_err(std::io::Error::other)?;
    if args.json {
        let json = serde_json::to_string(&reports).map_err(std::io::Error::other)?;
        println!("{json}");
    } else {
        crate::tool::flow_bench::print(&reports);
    }
    Ok(())
}

/// `piflow bench --dataset DIR`: each fit is timed over `--passes`
/// repetitions (at most 20).
#[cfg(feature = "sim")]
fn run_dataset(args: &BenchArgs, dir: &Path) -> Result<(), std::io::Error> {
    use crate::tool::dataset_bench;
    let pipeline = crate::tool::replay::PipelineArgs {
        max_sad: None,
        threshold: None,
        seed: None,
        flow: crate::tool::replay::FlowSource::Estimator(args.flow),
    };
    let passes = args.passes.clamp(1, 20);
    let report = dataset_bench::run(dir, &pipeline, passes)
        .map_err(|e| std::io::Error::other(format!("{}: {e}", dir.display())))?;
    if let Some(path) = &args.write_fits {
        dataset_bench::write_fits(path, &report.fits).map_err(|e| {
            std::io::Error::new(e.kind(), format!("writing {}: {e}", path.display()))
        })?;
    }
    if args.json {
        let json = serde_json::to_string(&report).map_err(std::io::Error::other)?;
        println!("{json}");
    } else {
        dataset_bench::print(&report);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_fields_follow_their_truth() {
        let fields = generate(5, 0.2, 3);
        for f in &fields {
            let close = f
                .prev
                .iter()
                .zip(&f.cur)
                .filter(|(p, c)| f.truth.residual2(**p, **c) < 2.0 * 1.05 * 1.05)
                .count();
            // ~80 % inliers within the ±1 px noise (a few outliers land close).
            assert!((650..=800).contains(&close), "{close}");
        }
        assert!(transfer_error(&fields[0].truth, &fields[0].truth) < 1e-6);
    }

    #[test]
    fn fit_error_is_sub_pixel() {
        let fields = generate(20, 0.2, 5);
        let m = measure_fit(&fields, 1, &PipelineConfig::default());
        assert_eq!(m.failures, 0);
        assert!(m.transfer_err_px < 0.1, "{}", m.transfer_err_px);
    }
}
