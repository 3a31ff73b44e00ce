//! `piflow replay DIR [--out FILE.csv]`: runs the estimation pipeline on a
//! recorded dataset and writes one row per frame. `piflow replay
//! h264:FILE` does the same with the vectors of a recorded H.264 stream
//! (timestamps in `FILE.pts`; no gyro, no range; the camera model of the
//! Camera v2 scaled to the stream's frame size).

use std::fmt;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::app::settings::default_processor;
use crate::camera::{
    fill_samples, h264file, H264FileBackend, PayloadKind, VideoBackend, VideoFrame,
};
use crate::dataset::{Dataset, DatasetError, LUMA_FILE};
use crate::estimation::flow::cme::{self, CmeError, CmeFlow, ImvFile, Selection};
use crate::estimation::flow::h264::H264Flow;
use crate::estimation::flow::{
    ExpectedMotion, FlowError, FlowEstimator, FlowKind, MotionField, Payload,
};
use crate::estimation::frame::{FrameProcessor, ProcessorConfig, SensorFrame};
use crate::estimation::motion::{CameraModel, Intrinsics};
use crate::estimation::odometry::Estimate;
use crate::estimation::time::Micros;
use crate::estimation::{GyroSample, RangeSample};

/// Command-line options of `piflow replay`.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// Dataset directory (vectors.imv, meta.json, frames.csv, gyro.csv,
    /// range.csv), or `h264:FILE` for a recorded H.264 stream with its
    /// timestamps in FILE.pts.
    pub dir: PathBuf,
    /// Write the per-frame estimates here (CSV); stdout otherwise.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

/// Pipeline settings exposed on the command line.
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct PipelineArgs {
    /// CME vectors with a larger SAD are dropped.
    #[arg(long)]
    pub max_sad: Option<u16>,
    /// RANSAC inlier threshold (px).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// RANSAC seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Flow source: cme (the dataset's CME vectors), sad (block
    /// matching) or lk (Lucas-Kanade) on the dataset's luma planes
    /// (luma.raw, written by `piflow sim --luma`), or h264 (the motion
    /// vectors of the dataset's `stream.h264`, an H.264 CAVLC stream of
    /// its frames, one picture per frame: e.g. luma.raw encoded by x264
    /// Baseline).
    #[arg(long, default_value = "cme")]
    pub flow: FlowSource,
}

/// Where a replay's motion fields come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FlowSource {
    /// An estimator on the dataset's CME buffers or luma planes (the
    /// default: the CME vectors).
    Estimator(FlowKind),
    /// The vectors of the dataset's H.264 stream ([`H264_FILE`]).
    H264,
}

impl Default for FlowSource {
    fn default() -> Self {
        Self::Estimator(FlowKind::default())
    }
}

/// The H.264 stream of a dataset's frames that `--flow h264` reads.
pub const H264_FILE: &str = "stream.h264";

impl std::str::FromStr for FlowSource {
    type Err = String;
    /// `h264` or a [`FlowKind`] name.
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "h264" {
            return Ok(Self::H264);
        }
        s.parse().map(Self::Estimator).map_err(|_| {
            let names: Vec<&str> = FlowKind::ALL.iter().map(|k| k.name()).collect();
            format!(
                "unknown flow source '{s}' (valid: {}, h264)",
                names.join(", ")
            )
        })
    }
}

impl fmt::Display for FlowSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Estimator(kind) => write!(f, "{kind}"),
            Self::H264 => f.write_str("h264"),
        }
    }
}

impl PipelineArgs {
    /// The daemon's default frame processing for `camera`, with these
    /// overrides.
    pub fn config(&self, camera: CameraModel) -> ProcessorConfig {
        let mut config = default_processor(camera);
        let pipeline = &mut config.pipeline;
        if let Some(max_sad) = self.max_sad {
            pipeline.max_sad = max_sad;
        }
        if let Some(threshold) = self.threshold {
            pipeline.ransac.threshold = threshold;
        }
        if let Some(seed) = self.seed {
            pipeline.ransac.seed = seed;
        }
        config
    }
}

/// The inputs of a replay, borrowed from a dataset.
#[derive(Clone, Copy, Debug)]
pub struct Recording<'a> {
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Camera model of the recording.
    pub camera: CameraModel,
    /// Timestamp of every frame.
    pub frame_times: &'a [Micros],
    /// Whether each frame carries motion information (a frame past its
    /// end does).
    pub motion: &'a [bool],
    /// CME buffers of every frame, concatenated.
    pub imv: &'a [u8],
    /// Luma planes of every frame, concatenated (empty if none).
    pub luma: &'a [u8],
    /// Gyro samples, time order.
    pub gyro: &'a [GyroSample],
    /// Range readings, time order.
    pub range: &'a [RangeSample],
}

impl<'a> Recording<'a> {
    /// Borrows the inputs of `ds`.
    pub fn from_dataset(ds: &'a Dataset) -> Self {
        let m = &ds.meta;
        Self {
            width: m.width,
            height: m.height,
            camera: CameraModel {
                intrinsics: Intrinsics {
                    fx: m.intrinsics.fx as f32,
                    fy: m.intrinsics.fy as f32,
                    cx: m.intrinsics.cx as f32,
                    cy: m.intrinsics.cy as f32,
                },
                distortion: m.distortion.map(|k| k as f32),
            },
            frame_times: &ds.frame_times,
            motion: &ds.motion,
            imv: &ds.imv,
            luma: &ds.luma,
            gyro: &ds.gyro,
            range: &ds.range,
        }
    }
}

/// One replayed frame.
#[derive(Clone, Copy, Debug)]
pub struct ReplayRow {
    /// Frame index (the estimate covers frame − 1 → frame).
    pub frame: usize,
    /// The pipeline's output.
    pub estimate: Estimate,
    /// What the CME selection did (`None` for the CPU and H.264 estimators).
    pub selection: Option<Selection>,
    /// The range reading the frame used (voted; see
    /// [`FrameProcessor::range_used`]), which the daemon also reports.
    pub range: Option<RangeSample>,
    /// Time spent on selection and estimation (µs).
    pub elapsed_us: f64,
}

/// Why a replay could not run.
#[derive(Debug)]
pub enum ReplayError {
    /// The dataset could not be loaded.
    Dataset(DatasetError),
    /// The motion vectors do not fit the frame size.
    Vectors { file: PathBuf, error: CmeError },
    /// A CPU estimator was chosen for a dataset without luma planes, or
    /// could not be made for its frame size.
    Luma { file: PathBuf, message: String },
    /// The motion file and the frame list disagree.
    FrameCount {
        file: PathBuf,
        imv_frames: usize,
        timestamps: usize,
    },
    /// Timestamps go backwards.
    Unsorted { file: PathBuf, index: usize },
    /// A frame's vectors could not be read.
    Flow {
        file: PathBuf,
        frame: usize,
        error: FlowError,
    },
    /// Writing the output failed.
    Io { file: PathBuf, error: io::Error },
    /// A recorded H.264 stream could not be opened or read.
    Source(String),
    /// A dataset's H.264 stream is missing or does not match its frames.
    H264 { file: PathBuf, message: String },
}

impl fmt::Display for ReplayError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Dataset(e) => write!(f, "{e}"),
            Self::Vectors { file, error } => write!(f, "{}: {error}", file.display()),
            Self::Luma { file, message } | Self::H264 { file, message } => {
                write!(f, "{}: {message}", file.display())
            }
            Self::FrameCount {
                file,
                imv_frames,
                timestamps,
            } => write!(
                f,
                "{}: {imv_frames} frames of vectors but {timestamps} frame timestamps",
                file.display()
            ),
            Self::Unsorted { file, index } => write!(
                f,
                "{}: timestamp {index} is earlier than the one before",
                file.display()
            ),
            Self::Flow { file, frame, error } => {
                write!(f, "{}: frame {frame}: {error}", file.display())
            }
            Self::Io { file, error } => write!(f, "{}: {error}", file.display()),
            Self::Source(e) => f.write_str(e),
        }
    }
}

impl std::error::Error for ReplayError {}

impl From<DatasetError> for ReplayError {
    fn from(e: DatasetError) -> Self {
        Self::Dataset(e)
    }
}

/// Checks that `times` never decreases; returns the first offending index.
fn first_unsorted(times: impl Iterator<Item = Micros>) -> Option<usize> {
    let mut last = 0;
    for (i, t) in times.enumerate() {
        if t < last {
            return Some(i);
        }
        last = t;
    }
    None
}

/// Runs the pipeline over every frame interval of `rec` with the CME
/// estimator; `progress` is called after each frame. `dir` names the
/// dataset in errors.
pub fn replay(
    rec: &Recording<'_>,
    config: &ProcessorConfig,
    dir: &Path,
    progress: impl FnMut(usize),
) -> Result<Vec<ReplayRow>, ReplayError> {
    replay_with(rec, config, FlowKind::Cme, dir, progress)
}

/// The frames one estimator reads, and the estimator.
pub(crate) enum Reader<'a> {
    /// CME buffers, read by the CME estimator (whose selection is kept).
    Cme(CmeFlow, &'a [u8]),
    /// Luma planes, read by a CPU estimator.
    Luma(Box<dyn FlowEstimator>, &'a [u8]),
    /// An H.264 stream and the byte range of each frame's picture.
    H264(Box<H264Flow>, Vec<u8>, Vec<(usize, usize)>),
}

impl<'a> Reader<'a> {
    /// The estimator `flow` with the recording's matching frames.
    pub(crate) fn new(
        rec: &Recording<'a>,
        config: &ProcessorConfig,
        flow: FlowKind,
        dir: &Path,
    ) -> Result<Self, ReplayError> {
        if !flow.reads_luma() {
            return Ok(Self::Cme(CmeFlow::new(config.pipeline.max_sad), rec.imv));
        }
        let file = dir.join(LUMA_FILE);
        let plane = rec.width as usize * rec.height as usize;
        if rec.luma.is_empty() || rec.luma.len() != plane * rec.frame_times.len() {
            return Err(ReplayError::Luma {
                file,
                message: format!(
                    "{} bytes, expected {} frames of {plane}: the {flow} estimator reads \
                     luma planes (`piflow sim --luma` writes them)",
                    rec.luma.len(),
                    rec.frame_times.len()
                ),
            });
        }
        let estimator = flow
            .create(rec.width, rec.height, config.pipeline.max_sad)
            .map_err(|e| ReplayError::Luma {
                file,
                message: e.to_string(),
            })?;
        Ok(Self::Luma(estimator, rec.luma))
    }

    /// The reader of `source` for `rec`: an estimator on its frames, or the
    /// H.264 parser on `dir`'s [`H264_FILE`].
    pub(crate) fn for_source(
        rec: &Recording<'a>,
        config: &ProcessorConfig,
        source: FlowSource,
        dir: &Path,
    ) -> Result<Self, ReplayError> {
        match source {
            FlowSource::Estimator(kind) => Self::new(rec, config, kind, dir),
            FlowSource::H264 => {
                let file = dir.join(H264_FILE);
                let stream = std::fs::read(&file).map_err(|e| ReplayError::H264 {
                    message: format!(
                        "{e} (`--flow h264` reads an H.264 stream of the frames there)"
                    ),
                    file: file.clone(),
                })?;
                Self::h264(stream, rec, &file)
            }
        }
    }

    /// The vectors of `stream` (frame `i` is its `i`-th picture), for a
    /// recording of `frames` frames of `width`×`height`; `file` names it.
    fn h264(stream: Vec<u8>, rec: &Recording<'_>, file: &Path) -> Result<Self, ReplayError> {
        let bad = |message: String| ReplayError::H264 {
            file: file.to_path_buf(),
            message,
        };
        let (units, size) = h264file::pictures(&stream).map_err(bad)?;
        if units.len() != rec.frame_times.len() || size != (rec.width, rec.height) {
            return Err(bad(format!(
                "{} pictures of {}×{}, expected {} frames of {}×{}",
                units.len(),
                size.0,
                size.1,
                rec.frame_times.len(),
                rec.width,
                rec.height
            )));
        }
        Ok(Self::H264(Box::default(), stream, units))
    }

    /// Frame `index` carries no motion information: the estimator forgets
    /// its previous frame (an H.264 decoder still reads the picture, into
    /// `field`, which is cleared); the selection to report.
    pub(crate) fn reset(
        &mut self,
        index: usize,
        field: &mut MotionField,
    ) -> Result<Option<Selection>, FlowError> {
        match self {
            Self::Cme(..) => return Ok(Some(Selection::NoMotionInfo)),
            Self::Luma(flow, _) => flow.reset(),
            Self::H264(flow, stream, units) => {
                let (start, end) = units[index];
                flow.estimate(Payload::H264(&stream[start..end]), field)?;
                field.clear();
            }
        }
        Ok(None)
    }

    /// Passes the image motion the next frame is expected to show to a
    /// CPU estimator ([`FlowEstimator::expect`]; CME and H.264 vectors are
    /// found by the encoder).
    pub(crate) fn expect(&mut self, expected: Option<ExpectedMotion>) {
        if let Self::Luma(flow, _) = self {
            flow.expect(expected);
        }
    }

    /// Frame `index`'s payload into `field`.
    pub(crate) fn estimate(
        &mut self,
        rec: &Recording<'_>,
        index: usize,
        field: &mut MotionField,
    ) -> Result<Option<Selection>, FlowError> {
        let (width, height) = (rec.width, rec.height);
        match self {
            Self::Cme(flow, imv) => {
                let n = cme::frame_bytes(width, height);
                let bytes = &imv[index * n..(index + 1) * n];
                flow.estimate(
                    Payload::Cme {
                        bytes,
                        width,
                        height,
                    },
                    field,
                )?;
                Ok(flow.last)
            }
            Self::Luma(flow, luma) => {
                let n = width as usize * height as usize;
                let pixels = &luma[index * n..(index + 1) * n];
                flow.estimate(
                    Payload::Luma {
                        pixels,
                        width,
                        height,
                    },
                    field,
                )?;
                Ok(None)
            }
            Self::H264(flow, stream, units) => {
                let (start, end) = units[index];
                flow.estimate(Payload::H264(&stream[start..end]), field)?;
                Ok(None)
            }
        }
    }
}

/// Runs the pipeline over every frame interval of `rec` with the `flow`
/// estimator (CPU estimators read `rec.luma`).
pub fn replay_with(
    rec: &Recording<'_>,
    config: &ProcessorConfig,
    flow: FlowKind,
    dir: &Path,
    progress: impl FnMut(usize),
) -> Result<Vec<ReplayRow>, ReplayError> {
    check_recording(rec, dir)?;
    let reader = Reader::new(rec, config, flow, dir)?;
    replay_reader(rec, config, reader, dir, progress)
}

/// Runs the pipeline over every frame interval of `rec` with the vectors
/// of `stream`, an H.264 stream of its frames (one picture per frame).
pub fn replay_stream(
    rec: &Recording<'_>,
    config: &ProcessorConfig,
    stream: Vec<u8>,
    dir: &Path,
    progress: impl FnMut(usize),
) -> Result<Vec<ReplayRow>, ReplayError> {
    check_recording(rec, dir)?;
    let reader = Reader::h264(stream, rec, &dir.join(H264_FILE))?;
    replay_reader(rec, config, reader, dir, progress)
}

/// The frame loop of a replay, reading the fields from `reader`.
fn replay_reader(
    rec: &Recording<'_>,
    config: &ProcessorConfig,
    mut reader: Reader<'_>,
    dir: &Path,
    mut progress: impl FnMut(usize),
) -> Result<Vec<ReplayRow>, ReplayError> {
    let imv_file = match reader {
        Reader::H264(..) => dir.join(H264_FILE),
        _ => dir.join("vectors.imv"),
    };
    let mut processor = Box::new(FrameProcessor::new(*config));
    let mut frame = SensorFrame::boxed();
    let mut rows = Vec::with_capacity(rec.frame_times.len());
    for index in 0..rec.frame_times.len() {
        let t = rec.frame_times[index];
        let t_prev = index.checked_sub(1).map(|i| rec.frame_times[i]);
        fill_samples(&mut frame, rec.gyro, rec.range, t_prev, t);
        frame.t_us = t;
        let start = Instant::now();
        reader.expect(processor.expected_motion());
        let selection = if rec.motion.get(index).copied().unwrap_or(true) {
            reader.estimate(rec, index, &mut frame.field)
        } else {
            // As the daemon does: no estimate from the frame, and the next
            // one does not pair with the one before.
            frame.field.clear();
            reader.reset(index, &mut frame.field)
        }
        .map_err(|error| ReplayError::Flow {
            file: imv_file.clone(),
            frame: index,
            error,
        })?;
        let estimate = processor.process(&frame);
        let elapsed_us = start.elapsed().as_secs_f64() * 1e6;
        if let Some(estimate) = estimate {
            rows.push(ReplayRow {
                frame: index,
                estimate,
                selection,
                range: processor.range_used(),
                elapsed_us,
            });
        }
        progress(index);
    }
    Ok(rows)
}

/// Checks the vectors against the frame list and the time order.
pub(crate) fn check_recording(rec: &Recording<'_>, dir: &Path) -> Result<(), ReplayError> {
    let imv_file = dir.join("vectors.imv");
    let imv =
        ImvFile::parse(rec.imv, rec.width, rec.height).map_err(|error| ReplayError::Vectors {
            file: imv_file.clone(),
            error,
        })?;
    if imv.len() != rec.frame_times.len() {
        return Err(ReplayError::FrameCount {
            file: imv_file,
            imv_frames: imv.len(),
            timestamps: rec.frame_times.len(),
        });
    }
    let sorted = [
        (
            "frames.csv",
            first_unsorted(rec.frame_times.iter().copied()),
        ),
        ("gyro.csv", first_unsorted(rec.gyro.iter().map(|s| s.t_us))),
        (
            "range.csv",
            first_unsorted(rec.range.iter().map(|s| s.t_us)),
        ),
    ];
    if let Some((name, Some(index))) = sorted.into_iter().find(|(_, i)| i.is_some()) {
        return Err(ReplayError::Unsorted {
            file: dir.join(name),
            index,
        });
    }
    Ok(())
}

/// Header of the replay CSV.
pub const CSV_HEADER: &str =
    "t_us,vx,vy,yaw_rate,yaw,quality,inliers,x,y,dt_us,flow_x,flow_y,gyro_x,gyro_y,gyro_z,range_m";

/// Writes the rows as CSV ([`CSV_HEADER`]).
pub fn write_csv(rows: &[ReplayRow], mut w: impl Write) -> io::Result<()> {
    writeln!(w, "{CSV_HEADER}")?;
    for r in rows {
        let e = &r.estimate;
        let gyro = e.gyro_rad.unwrap_or([f32::NAN; 3]);
        let range = r.range.map_or(-1.0, |r| r.distance_m);
        writeln!(
            w,
            "{},{:.5},{:.5},{:.5},{:.5},{},{},{:.5},{:.5},{},{:e},{:e},{:e},{:e},{:e},{}",
            e.t_us,
            e.velocity[0],
            e.velocity[1],
            e.yaw_rate,
            e.yaw,
            e.quality,
            e.inliers,
            e.position[0],
            e.position[1],
            e.dt_us,
            e.flow_rad[0],
            e.flow_rad[1],
            gyro[0],
            gyro[1],
            gyro[2],
            range
        )?;
    }
    w.flush()
}

/// A progress bar on a terminal (hidden otherwise).
pub fn progress_bar(frames: usize) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(frames as u64);
    if let Ok(style) =
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames ({eta} left)")
    {
        bar.set_style(style);
    }
    bar
}

/// Loads `dir` and replays it with a progress bar.
pub fn load_and_replay(
    dir: &Path,
    args: &PipelineArgs,
) -> Result<(Dataset, Vec<ReplayRow>), ReplayError> {
    let ds = Dataset::load(dir)?;
    let rec = Recording::from_dataset(&ds);
    let bar = progress_bar(ds.frame_times.len().saturating_sub(1));
    let config = args.config(rec.camera);
    check_recording(&rec, dir)?;
    let reader = Reader::for_source(&rec, &config, args.flow, dir)?;
    let rows = replay_reader(&rec, &config, reader, dir, |_| bar.inc(1))?;
    bar.finish_and_clear();
    Ok((ds, rows))
}

/// Runs the pipeline over the pictures of a recorded H.264 stream (see the
/// module's documentation).
pub fn replay_h264(file: &Path, args: &PipelineArgs) -> Result<Vec<ReplayRow>, ReplayError> {
    let mut backend = H264FileBackend::open(file).map_err(|e| ReplayError::Source(e.0))?;
    let mut video = VideoFrame::with_capacity(PayloadKind::H264, backend.max_frame_bytes());
    let mut flow = H264Flow::new();
    let mut frame = SensorFrame::boxed();
    let mut processor: Option<Box<FrameProcessor>> = None;
    let mut rows = Vec::with_capacity(backend.len());
    let mut index = 0;
    while backend
        .next(&mut video, &mut frame)
        .map_err(|e| ReplayError::Source(e.0))?
    {
        frame.t_us = video.t_us;
        let start = Instant::now();
        flow.estimate(video.payload(), &mut frame.field)
            .map_err(|error| ReplayError::Flow {
                file: file.to_path_buf(),
                frame: index,
                error,
            })?;
        let camera = CameraModel::camera_v2(video.width, video.height);
        let processor =
            processor.get_or_insert_with(|| Box::new(FrameProcessor::new(args.config(camera))));
        if let Some(estimate) = processor.process(&frame) {
            rows.push(ReplayRow {
                frame: index,
                estimate,
                selection: None,
                range: processor.range_used(),
                elapsed_us: start.elapsed().as_secs_f64() * 1e6,
            });
        }
        index += 1;
    }
    Ok(rows)
}

/// `piflow replay`.
pub fn run(args: &ReplayArgs) -> Result<(), ReplayError> {
    let h264 = args.dir.to_str().and_then(|s| s.strip_prefix("h264:"));
    let rows = match h264 {
        Some(file) => replay_h264(Path::new(file), &args.pipeline)?,
        None => load_and_replay(&args.dir, &args.pipeline)?.1,
    };
    match &args.out {
        Some(path) => {
            let io_err = |error| ReplayError::Io {
                file: path.clone(),
                error,
            };
            let file = File::create(path).map_err(io_err)?;
            write_csv(&rows, BufWriter::new(file)).map_err(io_err)
        }
        None => write_csv(&rows, io::stdout().lock()).map_err(|error| ReplayError::Io {
            file: PathBuf::from("<stdout>"),
            error,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recorded_h264_stream_replays_through_the_pipeline() {
        let dir = tempfile::tempdir().unwrap();
        let stream = dir.path().join("t.h264");
        let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/h264");
        std::fs::copy(fixtures.join("translate.h264"), &stream).unwrap();
        let pts: String = (0..24).map(|i| format!("{}\n", i * 33)).collect();
        std::fs::write(
            dir.path().join("t.h264.pts"),
            format!("# timecode format v2\n{pts}"),
        )
        .unwrap();
        let args = PipelineArgs {
            max_sad: None,
            threshold: None,
            seed: None,
            flow: FlowSource::Estimator(FlowKind::Cme),
        };
        let rows = replay_h264(&stream, &args).unwrap();
        assert!(rows.len() >= 22, "{} rows", rows.len());
        // The camera moves by (1.3, −0.7) px per frame: flow angles of
        // 0.7 px / fy about x and 1.3 px / fx about y on average.
        let camera = CameraModel::camera_v2(256, 192).intrinsics;
        let expected = [0.7 / camera.fy, 1.3 / camera.fx];
        let moving = &rows[1..];
        for k in 0..2 {
            let mean = moving
                .iter()
                .map(|r| r.estimate.flow_rad[k].abs())
                .sum::<f32>()
                / moving.len() as f32;
            assert!(
                (mean - expected[k]).abs() < 0.05 * expected[k],
                "{mean} {expected:?}"
            );
        }
        assert!(moving.iter().all(|r| r.estimate.quality > 0));
        let missing = replay_h264(&dir.path().join("none.h264"), &args).unwrap_err();
        assert!(missing.to_string().contains("none.h264"), "{missing}");
    }

    #[test]
    fn a_datasets_h264_stream_replays_against_its_frames() {
        let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/h264");
        let stream = std::fs::read(fixtures.join("translate.h264")).unwrap();
        let times: Vec<Micros> = (0..24).map(|i| i * 33_333).collect();
        let imv = vec![0u8; cme::frame_bytes(256, 192) * 24];
        let mut rec = recording(&times, &imv);
        (rec.width, rec.height, rec.camera) = (256, 192, CameraModel::camera_v2(256, 192));
        let config = default_processor(rec.camera);
        let rows = replay_stream(&rec, &config, stream.clone(), Path::new("/d"), |_| {}).unwrap();
        assert_eq!(rows.len(), 23);
        // The camera moves by (1.3, −0.7) px per frame (see above).
        let fx = rec.camera.intrinsics.fx;
        let mean_y = rows[1..]
            .iter()
            .map(|r| r.estimate.flow_rad[1].abs())
            .sum::<f32>()
            / 22.0;
        assert!((mean_y - 1.3 / fx).abs() < 0.05 * 1.3 / fx, "{mean_y}");
        // A stream of other frames is refused, naming it.
        let err = replay_stream(
            &rec,
            &config,
            stream[..stream.len() / 2].to_vec(),
            Path::new("/d"),
            |_| {},
        )
        .unwrap_err();
        assert!(err.to_string().starts_with("/d/stream.h264:"), "{err}");
        assert!("h264".parse::<FlowSource>() == Ok(FlowSource::H264));
        assert!("lk".parse::<FlowSource>() == Ok(FlowSource::Estimator(FlowKind::Lk)));
        assert!("x".parse::<FlowSource>().unwrap_err().contains("h264"));
    }

    fn recording<'a>(times: &'a [Micros], imv: &'a [u8]) -> Recording<'a> {
        Recording {
            width: 64,
            height: 32,
            camera: CameraModel::camera_v2(64, 32),
            frame_times: times,
            motion: &[],
            imv,
            luma: &[],
            gyro: &[],
            range: &[],
        }
    }

    #[test]
    fn inconsistent_inputs_name_the_file() {
        let dir = Path::new("/data/run1");
        let bytes = vec![0u8; cme::frame_bytes(64, 32) * 2 + 3];
        let err = replay(
            &recording(&[0, 1], &bytes),
            &ProcessorConfig::default(),
            dir,
            |_| {},
        )
        .unwrap_err();
        assert!(
            err.to_string().starts_with("/data/run1/vectors.imv:"),
            "{err}"
        );

        let bytes = vec![0u8; cme::frame_bytes(64, 32) * 2];
        let err = replay(
            &recording(&[0], &bytes),
            &ProcessorConfig::default(),
            dir,
            |_| {},
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("2 frames of vectors but 1"),
            "{err}"
        );

        let err = replay(
            &recording(&[5, 1], &bytes),
            &ProcessorConfig::default(),
            dir,
            |_| {},
        )
        .unwrap_err();
        assert!(
            err.to_string().starts_with("/data/run1/frames.csv:"),
            "{err}"
        );
    }

    #[test]
    fn rows_cover_every_interval_and_csv_has_the_columns() {
        let frames = 4;
        let bytes = vec![0u8; cme::frame_bytes(64, 32) * frames];
        let times = [0, 33_333, 66_666, 100_000];
        let rows = replay(
            &recording(&times, &bytes),
            &ProcessorConfig::default(),
            Path::new("."),
            |_| {},
        )
        .unwrap();
        assert_eq!(rows.len(), 3);
        // All-zero buffers after the first: a still scene, every vector kept.
        assert!(rows.iter().all(|r| matches!(
            r.selection,
            Some(Selection::Vectors { kept: 8, .. })
        ) && r.estimate.flow_rad == [0.0; 2]));
        let mut out = Vec::new();
        write_csv(&rows, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(CSV_HEADER));
        assert!(lines.next().unwrap().starts_with("33333,"));
        assert_eq!(text.lines().count(), 4);
    }

    #[test]
    fn cpu_flow_needs_luma_planes_of_every_frame() {
        let times = [0, 33_333];
        // The CPU estimators' pyramids need 128×64 (4 levels).
        let bytes = vec![0u8; cme::frame_bytes(128, 64) * 2];
        let mut rec = recording(&times, &bytes);
        (rec.width, rec.height) = (128, 64);
        let config = ProcessorConfig::default();
        let err = replay_with(&rec, &config, FlowKind::Lk, Path::new("/d"), |_| {}).unwrap_err();
        assert!(err.to_string().starts_with("/d/luma.raw:"), "{err}");
        let luma = vec![128u8; 128 * 64 * 2];
        rec.luma = &luma;
        let rows = replay_with(&rec, &config, FlowKind::Sad, Path::new("/d"), |_| {}).unwrap();
        // One interval, as from CME buffers.
        assert_eq!(rows.len(), 1);
        assert!(rows[0].selection.is_none());
    }
}
