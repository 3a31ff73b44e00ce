//! `piflow bench --dataset DIR [--flow cme|sad|lk]`: where the per-frame
//! time goes, on a dataset's own frames (CME vectors, or the luma planes
//! that `piflow sim --luma` writes).
//!
//! Each frame runs as in `piflow replay`: the flow estimator on the
//! frame's payload, then the daemon's [`FrameProcessor::process`]. Timed
//! with the thread's CPU time:
//!
//! - **flow**: the estimator (CME: parsing and the SAD limit; `sad`/`lk`:
//!   the frame's pyramid and the matching);
//! - **process**: all of [`FrameProcessor::process`];
//! - inside it, measured again apart on the same field: **selection** (each
//!   vector undistorted, the previous point derotated with the gyro
//!   rotation of the interval, scaled to ideal pixels, as the pipeline
//!   prepares its fit, the unchanged block centres undistorted once; the
//!   gyro offset removed, the running bias estimate not) and **fit** (the RANSAC similarity fit of those pairs with the
//!   pipeline's settings); **odometry** is what `process` spends beyond
//!   them (gyro integration, tilt, heading, range, position).
//!
//! `--write-fits FILE` writes every fitted field with piflow's model and
//! inliers, for `tests/interop/bench_dataset_fit.py` (OpenCV's
//! `estimateAffinePartial2D` on the same pairs).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use crate::camera::fill_samples;
use crate::dataset::Dataset;
use crate::estimation::flow::{MotionField, MAX_VECTORS};
use crate::estimation::frame::{FrameProcessor, ProcessorConfig, SensorFrame};
use crate::estimation::motion::camera::UndistortMap;
use crate::estimation::motion::{gyro, Derotation, Ransac, Similarity};
use crate::sim::thread_cpu_seconds;
use crate::tool::replay::{check_recording, PipelineArgs, Reader, Recording, ReplayError};

/// Magic and version of the file `--write-fits` writes.
pub const FIT_FILE_MAGIC: &[u8; 8] = b"PFFITS01";

/// Mean, 95th percentile and largest of one stage's times, µs.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct StageStats {
    /// Mean per frame.
    pub mean_us: f64,
    /// 95th percentile.
    pub p95_us: f64,
    /// Largest.
    pub max_us: f64,
}

impl StageStats {
    /// The statistics of `times` (µs); zeros when empty.
    pub fn of(times: &mut [f64]) -> Self {
        if times.is_empty() {
            return Self::default();
        }
        times.sort_by(f64::total_cmp);
        let n = times.len();
        Self {
            mean_us: times.iter().sum::<f64>() / n as f64,
            p95_us: times[(n * 95 / 100).min(n - 1)],
            max_us: times[n - 1],
        }
    }
}

/// One fitted field: the pairs the fit saw and what it made of them.
#[derive(Clone, Debug)]
pub struct FitRecord {
    /// Previous-frame points (ideal pixels about the principal point).
    pub prev: Vec<[f32; 2]>,
    /// Current-frame points.
    pub cur: Vec<[f32; 2]>,
    /// The fitted `cur ≈ s·R·prev + t`, if any.
    pub model: Option<Similarity>,
    /// Whether each pair is an inlier of it.
    pub inliers: Vec<bool>,
    /// CPU time of the fit, µs (the mean of the repetitions).
    pub fit_us: f64,
}

/// What `piflow bench --dataset` measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DatasetReport {
    /// Flow estimator.
    pub flow: String,
    /// Frame size.
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// Frames with a previous frame (the ones timed).
    pub frames: usize,
    /// Mean vectors per field.
    pub vectors: f64,
    /// Flow estimation.
    pub flow_stage: StageStats,
    /// Vector selection (undistortion, derotation, scaling).
    pub selection: StageStats,
    /// The RANSAC similarity fit.
    pub fit: StageStats,
    /// `process` beyond selection and fit.
    pub odometry: StageStats,
    /// All of `FrameProcessor::process`.
    pub process: StageStats,
    /// Flow + process: the whole per-frame work.
    pub total: StageStats,
    /// Fields fitted.
    #[serde(skip)]
    pub fits: Vec<FitRecord>,
}

/// The pipeline's preparation of a field for the fit, done apart.
struct Selection {
    map: UndistortMap,
    focal: f32,
    prev: Vec<[f32; 2]>,
    cur: Vec<[f32; 2]>,
    /// The current points' raw and undistorted positions of the last
    /// field, by index: grid estimators give the same centres every frame,
    /// which the pipeline undistorts once too.
    centres: Vec<([f32; 2], [f32; 2])>,
}

impl Selection {
    fn new(config: &ProcessorConfig) -> Self {
        Self {
            map: UndistortMap::new(config.pipeline.camera),
            focal: config.pipeline.camera.focal(),
            prev: Vec::with_capacity(MAX_VECTORS),
            cur: Vec::with_capacity(MAX_VECTORS),
            centres: Vec::with_capacity(MAX_VECTORS),
        }
    }

    /// `raw`, the current point of vector `i`, undistorted (from the
    /// cache when vector `i` of the last field had the same centre).
    fn centre(&mut self, i: usize, raw: [f32; 2]) -> [f32; 2] {
        match self.centres.get(i) {
            Some(&(r, u)) if r == raw => u,
            _ => {
                let u = self.map.undistort(raw);
                self.centres.truncate(i);
                self.centres.push((raw, u));
                u
            }
        }
    }

    /// Undistorts, derotates and scales `field`'s vectors.
    fn select(&mut self, field: &MotionField, derotation: &Derotation) {
        if self.map.prepare(field.width, field.height) {
            self.centres.clear();
        }
        self.prev.clear();
        self.cur.clear();
        let f = self.focal;
        for (i, v) in field.vectors.iter().enumerate() {
            let prev = derotation.apply(self.map.undistort(v.prev));
            let cur = self.centre(i, v.cur);
            if prev[0].is_finite() && prev[1].is_finite() {
                self.prev.push([prev[0] * f, prev[1] * f]);
                self.cur.push([cur[0] * f, cur[1] * f]);
            }
        }
    }
}

/// The derotation of the interval `[t0, t1]` from `frame`'s gyro samples.
fn derotation(config: &ProcessorConfig, frame: &SensorFrame, t0: u64, t1: u64) -> Derotation {
    if !(config.use_gyro && frame.gyro_present) {
        return Derotation::identity();
    }
    let margin = config.pipeline.gyro_extrapolation_us;
    gyro::integrate(&frame.gyro, t0, t1, margin, config.gyro_offset)
        .map_or(Derotation::identity(), |r| Derotation::new(&r))
}

/// The times of one frame, µs.
#[derive(Clone, Copy, Debug, Default)]
struct FrameTimes {
    flow: f64,
    selection: f64,
    fit: f64,
    process: f64,
}

/// Runs `dir` with the `args.flow` estimator; each fit is repeated
/// `fit_repeats` times for its time.
pub fn run(dir: &Path, args: &PipelineArgs, fit_repeats: usize) -> Result<DatasetReport, String> {
    let ds = Dataset::load(dir).map_err(|e| e.to_string())?;
    let rec = Recording::from_dataset(&ds);
    let config = args.config(rec.camera);
    let replay_error = |e: ReplayError| e.to_string();
    check_recording(&rec, dir).map_err(replay_error)?;
    let mut reader = Reader::for_source(&rec, &config, args.flow, dir).map_err(replay_error)?;
    let mut processor = Box::new(FrameProcessor::new(config));
    let mut frame = SensorFrame::boxed();
    let mut selection = Selection::new(&config);
    let mut ransac = Ransac::new(config.pipeline.ransac);
    let (mut times, mut fits, mut vectors) = (Vec::new(), Vec::new(), 0usize);
    for index in 0..rec.frame_times.len() {
        let t = rec.frame_times[index];
        let t_prev = index.checked_sub(1).map(|i| rec.frame_times[i]);
        fill_samples(&mut frame, rec.gyro, rec.range, t_prev, t);
        frame.t_us = t;
        let mut ft = FrameTimes::default();
        reader.expect(processor.expected_motion());
        if rec.motion.get(index).copied().unwrap_or(true) {
            let start = thread_cpu_seconds();
            reader
                .estimate(&rec, index, &mut frame.field)
                .map_err(|e| format!("frame {index}: {e}"))?;
            ft.flow = (thread_cpu_seconds() - start) * 1e6;
        } else {
            frame.field.clear();
            reader
                .reset(index, &mut frame.field)
                .map_err(|e| format!("frame {index}: {e}"))?;
        }
        let start = thread_cpu_seconds();
        let estimate = processor.process(&frame);
        ft.process = (thread_cpu_seconds() - start) * 1e6;
        let (Some(_), Some(t0)) = (estimate, t_prev) else {
            continue;
        };
        if !frame.field.vectors.is_empty() {
            vectors += frame.field.vectors.len();
            let start = thread_cpu_seconds();
            selection.select(&frame.field, &derotation(&config, &frame, t0, t));
            ft.selection = (thread_cpu_seconds() - start) * 1e6;
            let record = time_fit(&mut ransac, &selection, fit_repeats);
            ft.fit = record.fit_us;
            fits.push(record);
        }
        times.push(ft);
    }
    Ok(report(args, &rec, &times, vectors, fits))
}

/// Fits the selected pairs `repeats` times (the same result each time:
/// the sampler is seeded); the record with the mean time.
fn time_fit(ransac: &mut Ransac, selection: &Selection, repeats: usize) -> FitRecord {
    let repeats = repeats.max(1);
    let start = thread_cpu_seconds();
    let mut fit = None;
    for _ in 0..repeats {
        fit = std::hint::black_box(ransac.fit(&selection.prev, &selection.cur));
    }
    let fit_us = (thread_cpu_seconds() - start) * 1e6 / repeats as f64;
    let n = selection.prev.len();
    FitRecord {
        prev: selection.prev.clone(),
        cur: selection.cur.clone(),
        model: fit.map(|f| f.model),
        inliers: (0..n)
            .map(|i| fit.is_some() && ransac.is_inlier(i))
            .collect(),
        fit_us,
    }
}

/// The statistics of the frames' times.
fn report(
    args: &PipelineArgs,
    rec: &Recording<'_>,
    times: &[FrameTimes],
    vectors: usize,
    fits: Vec<FitRecord>,
) -> DatasetReport {
    let stats = |f: &dyn Fn(&FrameTimes) -> f64| {
        StageStats::of(&mut times.iter().map(f).collect::<Vec<_>>())
    };
    DatasetReport {
        flow: args.flow.to_string(),
        width: rec.width,
        height: rec.height,
        frames: times.len(),
        vectors: vectors as f64 / fits.len().max(1) as f64,
        flow_stage: stats(&|t| t.flow),
        selection: stats(&|t| t.selection),
        fit: stats(&|t| t.fit),
        odometry: stats(&|t| (t.process - t.selection - t.fit).max(0.0)),
        process: stats(&|t| t.process),
        total: stats(&|t| t.flow + t.process),
        fits,
    }
}

/// Writes the fits: magic, u32 field count, then per field u32 pairs,
/// u32 has-model, f32 `a, b, tx, ty`, f32 fit µs, per pair f32 `prev x,
/// prev y, cur x, cur y`, then one byte per pair (1 = inlier);
/// little-endian.
pub fn write_fits(path: &Path, fits: &[FitRecord]) -> std::io::Result<()> {
    let mut w = BufWriter::new(File::create(path)?);
    w.write_all(FIT_FILE_MAGIC)?;
    w.write_all(&(fits.len() as u32).to_le_bytes())?;
    for f in fits {
        w.write_all(&(f.prev.len() as u32).to_le_bytes())?;
        w.write_all(&u32::from(f.model.is_some()).to_le_bytes())?;
        let m = f
            .model
            .unwrap_or(Similarity::from_parts(1.0, 0.0, [0.0; 2]));
        for v in [m.a, m.b, m.tx, m.ty, f.fit_us as f32] {
            w.write_all(&v.to_le_bytes())?;
        }
        for (p, c) in f.prev.iter().zip(&f.cur) {
            for v in [p[0], p[1], c[0], c[1]] {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        let mask: Vec<u8> = f.inliers.iter().map(|&i| u8::from(i)).collect();
        w.write_all(&mask)?;
    }
    w.flush()
}

/// Prints the report as a table.
pub fn print(r: &DatasetReport) {
    println!(
        "{}x{}, --flow {}, {} frames, {:.0} vectors per field (thread CPU time, µs per frame)",
        r.width, r.height, r.flow, r.frames, r.vectors
    );
    println!("  {:<34} {:>9} {:>9} {:>9}", "stage", "mean", "p95", "max");
    let rows = [
        ("flow", &r.flow_stage),
        ("selection (undistort, derotate)", &r.selection),
        ("fit (RANSAC similarity)", &r.fit),
        ("odometry (rest of process)", &r.odometry),
        ("process (selection+fit+odometry)", &r.process),
        ("total (flow + process)", &r.total),
    ];
    for (name, s) in rows {
        println!(
            "  {name:<34} {:>9.1} {:>9.1} {:>9.1}",
            s.mean_us, s.p95_us, s.max_us
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_statistics() {
        let mut t: Vec<f64> = (1..=100).map(f64::from).collect();
        t.reverse();
        let s = StageStats::of(&mut t);
        assert_eq!((s.mean_us, s.p95_us, s.max_us), (50.5, 96.0, 100.0));
        assert_eq!(StageStats::of(&mut []).max_us, 0.0);
    }
}
