//! Recorded datasets (simulator output or flight logs): `vectors.imv`,
//! `meta.json`, CSV files.
//!
//! Layout of a dataset directory:
//! - `vectors.imv`: the CME buffers of every frame concatenated, no header
//!   (the first frame included, all zeros);
//! - `meta.json`: [`Meta`];
//! - `frames.csv`: `frame,t_us[,motion]`; `motion` 0 marks a frame that
//!   carries no motion information (an intra frame, lost vectors, or the
//!   frame after one the recorder dropped): no estimate is made from its
//!   buffer and the next interval starts at its time. Absent: every frame
//!   has motion;
//! - `gyro.csv`: `t_us,wx,wy,wz` (rad/s, sensor frame);
//! - `range.csv`: `t_us,distance_m` (as the sonar reported them);
//! - `truth.csv` (optional, simulator only): [`TruthRow`] per frame;
//! - `luma.raw` (optional, `piflow sim --luma`): every frame's 8-bit luma
//!   plane (`width × height` bytes, row-major, top row first) concatenated
//!   in frame order, no header, like `vectors.imv`; what the CPU flow
//!   estimators read (`--flow sad|lk`);
//! - `frames/NNNNNN.pgm` (optional): the raw gray frames.
//!
//! A recording made on the sensor (`piflowd --record`) has no
//! `truth.csv` and may end torn (see [`Meta::live`]).

use crate::estimation::time::Micros;
use crate::estimation::{GyroSample, RangeSample};
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};

/// The luma planes' file (see the module documentation).
pub const LUMA_FILE: &str = "luma.raw";

/// Largest frame width or height a dataset may have, px (its buffer sizes
/// must be computable on a 32-bit sensor).
pub const MAX_SIDE: u32 = 8192;

/// Version of the dataset layout written by this code.
pub const FORMAT_VERSION: u32 = 1;

/// Ground truth at one frame time.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TruthRow {
    /// Frame number.
    pub frame: u32,
    /// Frame timestamp, µs.
    pub t_us: Micros,
    /// The camera's pose relative to the first frame: x, y along the
    /// first frame's sensor axes (a local level frame fixed at its
    /// heading), yaw the heading change since then (right-hand about +z,
    /// pointing to the ground, unwrapped).
    pub pose: Pose,
    /// Horizontal velocity along the current heading's sensor x axis, m/s.
    pub vx: f64,
    /// Horizontal velocity along the current heading's sensor y axis, m/s.
    pub vy: f64,
    /// Rate of change of the yaw, rad/s.
    pub yaw_rate: f64,
}

/// Position and attitude of the camera.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    /// x, metres.
    pub x: f64,
    /// y, metres.
    pub y: f64,
    /// Height of the camera above the ground, metres.
    pub altitude: f64,
    /// Rotation about the sensor x axis, rad.
    pub roll: f64,
    /// Rotation about the sensor y axis, rad.
    pub pitch: f64,
    /// Rotation about the (downward) z axis, rad, unwrapped.
    pub yaw: f64,
}

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x.
    pub fx: f64,
    /// Focal length along y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

/// The simulator scenario a dataset was generated from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScenarioMeta {
    /// Trajectory name.
    pub trajectory: String,
    /// Texture name, path or `procedural`.
    pub texture: String,
    /// Nominal altitude used, m.
    pub altitude_m: f32,
    /// Noise level name.
    pub noise: String,
    /// Seed.
    pub seed: u64,
    /// Requested duration, s (the still period included).
    pub duration_s: f32,
    /// Still period at the start, s (0 in datasets written before it existed).
    #[serde(default)]
    pub rest_s: f32,
    /// Sun glints in the image (false in datasets written before they existed).
    #[serde(default)]
    pub glint: bool,
}

/// `meta.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    /// Layout version ([`FORMAT_VERSION`]).
    pub format_version: u32,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Nominal frame rate, Hz.
    pub fps: f32,
    /// Number of frames.
    pub frames: u32,
    /// Camera intrinsics at this frame size.
    pub intrinsics: Intrinsics,
    /// OpenCV distortion `[k1, k2, p1, p2, k3]`.
    pub distortion: [f64; 5],
    /// Simulator scenario (absent for recorded flights).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<ScenarioMeta>,
    /// Written while recording, not (yet) closed: `frames` is not final.
    /// Such a dataset holds as many frames as both `vectors.imv` and
    /// `frames.csv` hold whole, and a CSV file's last line without its
    /// newline (torn by a power cut) is ignored.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub live: bool,
}

impl Meta {
    /// Size of one frame's CME buffer in `vectors.imv`.
    pub fn cme_frame_bytes(&self) -> usize {
        crate::estimation::flow::cme::frame_bytes(self.width, self.height)
    }

    /// Size of one frame's luma plane in `luma.raw`.
    pub fn luma_frame_bytes(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// A dataset loaded in memory.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    /// `meta.json`.
    pub meta: Meta,
    /// Frame timestamps, µs (`frames.csv`).
    pub frame_times: Vec<Micros>,
    /// Whether each frame carries motion information (`frames.csv`'s
    /// `motion` column; all `true` without it).
    pub motion: Vec<bool>,
    /// `vectors.imv`: `meta.frames` CME buffers back to back.
    pub imv: Vec<u8>,
    /// Gyro samples, time order.
    pub gyro: Vec<GyroSample>,
    /// Sonar readings, time order.
    pub range: Vec<RangeSample>,
    /// Ground truth per frame (empty if the dataset has none).
    pub truth: Vec<TruthRow>,
    /// `luma.raw`: the frames' luma planes back to back (empty if the
    /// dataset has none).
    pub luma: Vec<u8>,
}

/// What is wrong with a dataset file, and where.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetError {
    /// The file concerned.
    pub file: PathBuf,
    /// 1-based line number, if the problem is on one line.
    pub line: Option<usize>,
    /// What is wrong.
    pub message: String,
}

impl std::fmt::Display for DatasetError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.line {
            Some(line) => write!(f, "{}:{line}: {}", self.file.display(), self.message),
            None => write!(f, "{}: {}", self.file.display(), self.message),
        }
    }
}

impl std::error::Error for DatasetError {}

fn error(file: &Path, line: Option<usize>, message: impl Into<String>) -> DatasetError {
    DatasetError {
        file: file.to_path_buf(),
        line,
        message: message.into(),
    }
}

const FRAMES_HEADER: [&str; 2] = ["frame", "t_us"];
/// The optional column of `frames.csv`.
const MOTION_COLUMN: &str = "motion";
const GYRO_HEADER: [&str; 4] = ["t_us", "wx", "wy", "wz"];
const RANGE_HEADER: [&str; 2] = ["t_us", "distance_m"];
const TRUTH_HEADER: [&str; 11] = [
    "frame", "t_us", "x", "y", "altitude", "roll", "pitch", "yaw", "vx", "vy", "yaw_rate",
];

/// The contents of a dataset's files, as read from disk (or from anywhere).
#[derive(Clone, Copy, Debug)]
pub struct DatasetFiles<'a> {
    /// `meta.json`.
    pub meta_json: &'a [u8],
    /// `vectors.imv`.
    pub imv: &'a [u8],
    /// `frames.csv`.
    pub frames_csv: &'a [u8],
    /// `gyro.csv`.
    pub gyro_csv: &'a [u8],
    /// `range.csv`.
    pub range_csv: &'a [u8],
    /// `truth.csv`, if the dataset has one.
    pub truth_csv: Option<&'a [u8]>,
}

impl Dataset {
    /// Reads and cross-checks every file of the dataset in `dir`.
    pub fn load(dir: &Path) -> Result<Dataset, DatasetError> {
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read(&path).map_err(|e| error(&path, None, e.to_string()))
        };
        let meta_json = read("meta.json")?;
        let imv = read("vectors.imv")?;
        let frames_csv = read("frames.csv")?;
        let gyro_csv = read("gyro.csv")?;
        let range_csv = read("range.csv")?;
        let truth_csv = if dir.join("truth.csv").exists() {
            Some(read("truth.csv")?)
        } else {
            None
        };
        let files = DatasetFiles {
            meta_json: &meta_json,
            imv: &imv,
            frames_csv: &frames_csv,
            gyro_csv: &gyro_csv,
            range_csv: &range_csv,
            truth_csv: truth_csv.as_deref(),
        };
        let mut ds = Self::parse(dir, &files)?;
        let luma_path = dir.join(LUMA_FILE);
        if luma_path.exists() {
            let luma = read(LUMA_FILE)?;
            ds.set_luma(&luma_path, luma)?;
        }
        Ok(ds)
    }

    /// Attaches the luma planes (`luma.raw`, named `path` in errors):
    /// whole planes, one per frame (a live recording's surplus dropped).
    pub fn set_luma(&mut self, path: &Path, mut luma: Vec<u8>) -> Result<(), DatasetError> {
        let plane = self.meta.luma_frame_bytes();
        let frames = self.frame_times.len();
        if self.meta.live && luma.len() / plane >= frames {
            luma.truncate(frames * plane);
        }
        if luma.len() as u128 != frames as u128 * plane as u128 {
            return Err(error(
                path,
                None,
                format!(
                    "size {} bytes, expected {frames} frames × {plane} bytes ({}×{} luma planes)",
                    luma.len(),
                    self.meta.width,
                    self.meta.height
                ),
            ));
        }
        self.luma = luma;
        Ok(())
    }

    /// The luma plane of frame `index`, if the dataset has them.
    pub fn luma_frame(&self, index: usize) -> Option<&[u8]> {
        let n = self.meta.luma_frame_bytes();
        self.luma.get(index * n..(index + 1) * n)
    }

    /// Parses and cross-checks the files of a dataset; errors name the
    /// files as if they were in `dir`.
    pub fn parse(dir: &Path, files: &DatasetFiles<'_>) -> Result<Dataset, DatasetError> {
        let mut meta = parse_meta(&dir.join("meta.json"), files.meta_json)?;
        let torn = Torn(meta.live);
        let imv_path = dir.join("vectors.imv");
        let mut imv = files.imv;
        let frame_bytes = meta.cme_frame_bytes();
        let frames_path = dir.join("frames.csv");
        let mut frame_rows = parse_frame_rows(&frames_path, files.frames_csv, torn)?;
        if meta.live {
            let whole = (imv.len() / frame_bytes).min(frame_rows.len());
            imv = &imv[..whole * frame_bytes];
            frame_rows.truncate(whole);
            meta.frames = whole as u32;
        }
        if !imv.len().is_multiple_of(frame_bytes) || imv.len() / frame_bytes != meta.frames as usize
        {
            return Err(error(
                &imv_path,
                None,
                format!(
                    "size {} bytes, expected {} frames × {frame_bytes} bytes = {} (from meta.json {}×{})",
                    imv.len(),
                    meta.frames,
                    // Frame counts and sizes from meta.json can be absurd.
                    u128::from(meta.frames) * frame_bytes as u128,
                    meta.width,
                    meta.height
                ),
            ));
        }
        let frame_times = check_frames(&frames_path, &frame_rows, meta.frames)?;
        let motion = frame_rows.iter().map(|r| r.motion).collect();
        let gyro_path = dir.join("gyro.csv");
        let gyro = read_csv(&gyro_path, files.gyro_csv, &GYRO_HEADER, torn, |r| {
            Ok(GyroSample {
                t_us: r.u64(0)?,
                rate: [r.f32(1)?, r.f32(2)?, r.f32(3)?],
            })
        })?;
        check_time_order(&gyro_path, gyro.iter().map(|g| g.t_us))?;
        let range_path = dir.join("range.csv");
        let range = read_csv(&range_path, files.range_csv, &RANGE_HEADER, torn, |r| {
            Ok(RangeSample {
                t_us: r.u64(0)?,
                distance_m: r.f32(1)?,
            })
        })?;
        check_time_order(&range_path, range.iter().map(|g| g.t_us))?;
        let truth = match files.truth_csv {
            Some(text) => parse_truth(&dir.join("truth.csv"), text, &frame_times, torn)?,
            None => Vec::new(),
        };
        Ok(Dataset {
            meta,
            frame_times,
            motion,
            imv: imv.to_vec(),
            gyro,
            range,
            truth,
            luma: Vec::new(),
        })
    }

    /// The CME buffer of frame `index`, if it exists.
    pub fn cme_frame(&self, index: usize) -> Option<&[u8]> {
        let n = self.meta.cme_frame_bytes();
        self.imv.get(index * n..(index + 1) * n)
    }
}

fn parse_meta(path: &Path, json: &[u8]) -> Result<Meta, DatasetError> {
    let meta: Meta =
        serde_json::from_slice(json).map_err(|e| error(path, Some(e.line()), e.to_string()))?;
    if meta.format_version != FORMAT_VERSION {
        return Err(error(
            path,
            None,
            format!(
                "format_version {} not supported (expected {FORMAT_VERSION})",
                meta.format_version
            ),
        ));
    }
    let size_ok = |side: u32| (1..=MAX_SIDE).contains(&side);
    if !size_ok(meta.width) || !size_ok(meta.height) || !meta.fps.is_finite() || meta.fps <= 0.0 {
        return Err(error(
            path,
            None,
            format!(
                "bad size/fps {}×{} @ {} (sides 1..={MAX_SIDE} px, fps above 0)",
                meta.width, meta.height, meta.fps
            ),
        ));
    }
    Ok(meta)
}

/// One row of `frames.csv`.
struct FrameRow {
    frame: u64,
    t_us: Micros,
    motion: bool,
    line: usize,
}

/// `frames.csv` rows.
fn parse_frame_rows(path: &Path, text: &[u8], torn: Torn) -> Result<Vec<FrameRow>, DatasetError> {
    read_csv(path, text, &FRAMES_HEADER, torn, |r| {
        let motion = match r.optional(MOTION_COLUMN).map(str::trim) {
            None | Some("1") => true,
            Some("0") => false,
            Some(other) => {
                return Err(error(
                    path,
                    Some(r.line),
                    format!("column {MOTION_COLUMN}: '{other}' is not 0 or 1"),
                ))
            }
        };
        Ok(FrameRow {
            frame: r.u64(0)?,
            t_us: r.u64(1)?,
            motion,
            line: r.line,
        })
    })
}

/// Checks the `frames.csv` rows against the frame count; their times.
fn check_frames(path: &Path, rows: &[FrameRow], frames: u32) -> Result<Vec<Micros>, DatasetError> {
    if rows.len() != frames as usize {
        return Err(error(
            path,
            None,
            format!("{} rows, meta.json says {frames} frames", rows.len()),
        ));
    }
    for (i, row) in rows.iter().enumerate() {
        if row.frame != i as u64 {
            return Err(error(
                path,
                Some(row.line),
                format!("frame {}, expected {i}", row.frame),
            ));
        }
    }
    let times: Vec<Micros> = rows.iter().map(|r| r.t_us).collect();
    check_time_order(path, times.iter().copied())?;
    Ok(times)
}

fn parse_truth(
    path: &Path,
    text: &[u8],
    frame_times: &[Micros],
    torn: Torn,
) -> Result<Vec<TruthRow>, DatasetError> {
    let rows = read_csv(path, text, &TRUTH_HEADER, torn, |r| {
        Ok((
            TruthRow {
                frame: r.u32(0)?,
                t_us: r.u64(1)?,
                pose: Pose {
                    x: r.f64(2)?,
                    y: r.f64(3)?,
                    altitude: r.f64(4)?,
                    roll: r.f64(5)?,
                    pitch: r.f64(6)?,
                    yaw: r.f64(7)?,
                },
                vx: r.f64(8)?,
                vy: r.f64(9)?,
                yaw_rate: r.f64(10)?,
            },
            r.line,
        ))
    })?;
    if rows.len() != frame_times.len() {
        return Err(error(
            path,
            None,
            format!(
                "{} rows, expected one per frame ({})",
                rows.len(),
                frame_times.len()
            ),
        ));
    }
    for (i, (row, line)) in rows.iter().enumerate() {
        if row.frame as usize != i || row.t_us != frame_times[i] {
            return Err(error(
                path,
                Some(*line),
                format!(
                    "frame {} at {} µs, expected frame {i} at {} µs (frames.csv)",
                    row.frame, row.t_us, frame_times[i]
                ),
            ));
        }
    }
    Ok(rows.into_iter().map(|(row, _)| row).collect())
}

fn check_time_order(path: &Path, times: impl Iterator<Item = Micros>) -> Result<(), DatasetError> {
    let mut last = None;
    for (i, t) in times.enumerate() {
        if last.is_some_and(|l| t <= l) {
            // Line numbers: 1 header + 1-based rows.
            return Err(error(
                path,
                Some(i + 2),
                format!("t_us {t} not after the previous row"),
            ));
        }
        last = Some(t);
    }
    Ok(())
}

/// One data row of a CSV file, with its columns already mapped to the
/// required header order.
struct Row<'a> {
    path: &'a Path,
    line: usize,
    fields: Vec<&'a str>,
    names: &'a [&'a str],
    /// The header's columns and this row's fields, all of them.
    header: &'a [&'a str],
    all: &'a [&'a str],
}

impl<'a> Row<'a> {
    fn parse<T: std::str::FromStr>(&self, column: usize, kind: &str) -> Result<T, DatasetError> {
        let text = self.fields[column];
        text.trim().parse().map_err(|_| {
            error(
                self.path,
                Some(self.line),
                format!("column {}: '{text}' is not {kind}", self.names[column]),
            )
        })
    }
    /// The field of a column the header may lack.
    fn optional(&self, name: &str) -> Option<&'a str> {
        let column = self.header.iter().position(|c| *c == name)?;
        self.all.get(column).copied()
    }
    fn u64(&self, column: usize) -> Result<u64, DatasetError> {
        self.parse(column, "an unsigned integer")
    }
    fn u32(&self, column: usize) -> Result<u32, DatasetError> {
        self.parse(column, "an unsigned integer")
    }
    fn f64(&self, column: usize) -> Result<f64, DatasetError> {
        self.parse(column, "a number")
    }
    fn f32(&self, column: usize) -> Result<f32, DatasetError> {
        self.parse(column, "a number")
    }
}

/// Whether a CSV file's last line may be torn (missing its newline); it is
/// then ignored.
#[derive(Clone, Copy, Debug)]
struct Torn(bool);

/// Reads CSV text (the file `path`) with a header containing at least
/// `required` (any order, extra columns ignored) and maps each data row
/// through `parse`.
fn read_csv<T>(
    path: &Path,
    text: &[u8],
    required: &[&str],
    torn: Torn,
    mut parse: impl FnMut(&Row) -> Result<T, DatasetError>,
) -> Result<Vec<T>, DatasetError> {
    let text = if torn.0 && !text.ends_with(b"\n") {
        match text.iter().rposition(|&b| b == b'\n') {
            Some(end) => &text[..end + 1],
            None => text,
        }
    } else {
        text
    };
    let mut lines = text.lines();
    let header = match lines.next() {
        Some(line) => line.map_err(|e| error(path, Some(1), e.to_string()))?,
        None => return Err(error(path, None, "empty file (no header)")),
    };
    let columns: Vec<&str> = header.split(',').map(str::trim).collect();
    let mut index = Vec::with_capacity(required.len());
    for name in required {
        let position = columns.iter().position(|c| c == name).ok_or_else(|| {
            error(
                path,
                Some(1),
                format!("missing column '{name}' (header: {header})"),
            )
        })?;
        index.push(position);
    }
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let line_no = i + 2;
        let line = line.map_err(|e| error(path, Some(line_no), e.to_string()))?;
        if line.trim().is_empty() {
            continue;
        }
        let all: Vec<&str> = line.split(',').collect();
        if all.len() != columns.len() {
            return Err(error(
                path,
                Some(line_no),
                format!("{} fields, header has {}", all.len(), columns.len()),
            ));
        }
        let row = Row {
            path,
            line: line_no,
            fields: index.iter().map(|&c| all[c]).collect(),
            names: required,
            header: &columns,
            all: &all,
        };
        out.push(parse(&row)?);
    }
    Ok(out)
}

/// One frame as a dataset holds it: the CME buffer, the sensor samples
/// since the previous frame, the ground truth and the picture.
#[derive(Clone, Copy, Debug)]
pub struct FrameRecord<'a> {
    /// Frame number, from 0.
    pub index: u32,
    /// Frame timestamp (centre of the exposure), µs.
    pub t_us: Micros,
    /// This frame's VideoCore CME buffer (all zeros for the first frame).
    pub cme: &'a [u8],
    /// Gyro samples with t in (previous frame time, this frame time].
    pub gyro: &'a [GyroSample],
    /// Sonar readings since the previous frame.
    pub range: &'a [RangeSample],
    /// Ground truth at the frame time.
    pub truth: TruthRow,
    /// The frame, 8-bit gray, `width*height`, row-major.
    pub frame: &'a [u8],
}

/// Writes a dataset directory step by step.
pub struct DatasetWriter {
    dir: PathBuf,
    meta: Meta,
    write_frames: bool,
    frames_written: u32,
    imv: BufWriter<File>,
    frames_csv: BufWriter<File>,
    gyro_csv: BufWriter<File>,
    range_csv: BufWriter<File>,
    truth_csv: BufWriter<File>,
    luma: Option<BufWriter<File>>,
}

impl DatasetWriter {
    /// Creates `dir` (and `dir/frames` with `write_frames`) and the files
    /// with their headers. `meta.frames` is set by [`finish`](Self::finish).
    pub fn create(dir: &Path, meta: Meta, write_frames: bool) -> Result<Self, DatasetError> {
        let io = |p: &Path, e: std::io::Error| error(p, None, e.to_string());
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        if write_frames {
            let frames_dir = dir.join("frames");
            std::fs::create_dir_all(&frames_dir).map_err(|e| io(&frames_dir, e))?;
        }
        let open = |name: &str, header: &[&str]| -> Result<BufWriter<File>, DatasetError> {
            let path = dir.join(name);
            let mut w = BufWriter::new(File::create(&path).map_err(|e| io(&path, e))?);
            if !header.is_empty() {
                writeln!(w, "{}", header.join(",")).map_err(|e| io(&path, e))?;
            }
            Ok(w)
        };
        Ok(Self {
            imv: open("vectors.imv", &[])?,
            frames_csv: open("frames.csv", &FRAMES_HEADER)?,
            gyro_csv: open("gyro.csv", &GYRO_HEADER)?,
            range_csv: open("range.csv", &RANGE_HEADER)?,
            truth_csv: open("truth.csv", &TRUTH_HEADER)?,
            dir: dir.to_path_buf(),
            meta,
            write_frames,
            frames_written: 0,
            luma: None,
        })
    }

    /// Also writes every frame's luma plane into `luma.raw`.
    pub fn with_luma(mut self) -> Result<Self, DatasetError> {
        let path = self.dir.join(LUMA_FILE);
        let file = File::create(&path).map_err(|e| error(&path, None, e.to_string()))?;
        self.luma = Some(BufWriter::new(file));
        Ok(self)
    }

    /// Appends one frame.
    pub fn write_step(&mut self, step: &FrameRecord<'_>) -> Result<(), DatasetError> {
        let io = |name: &str, e: std::io::Error| error(&self.dir.join(name), None, e.to_string());
        self.imv
            .write_all(step.cme)
            .map_err(|e| io("vectors.imv", e))?;
        writeln!(self.frames_csv, "{},{}", step.index, step.t_us)
            .map_err(|e| io("frames.csv", e))?;
        for g in step.gyro {
            writeln!(
                self.gyro_csv,
                "{},{},{},{}",
                g.t_us, g.rate[0], g.rate[1], g.rate[2]
            )
            .map_err(|e| io("gyro.csv", e))?;
        }
        for r in step.range {
            writeln!(self.range_csv, "{},{}", r.t_us, r.distance_m)
                .map_err(|e| io("range.csv", e))?;
        }
        let t = &step.truth;
        writeln!(
            self.truth_csv,
            "{},{},{},{},{},{},{},{},{},{},{}",
            t.frame,
            t.t_us,
            t.pose.x,
            t.pose.y,
            t.pose.altitude,
            t.pose.roll,
            t.pose.pitch,
            t.pose.yaw,
            t.vx,
            t.vy,
            t.yaw_rate
        )
        .map_err(|e| io("truth.csv", e))?;
        if let Some(luma) = &mut self.luma {
            luma.write_all(step.frame).map_err(|e| io(LUMA_FILE, e))?;
        }
        if self.write_frames {
            let name = format!("frames/{:06}.pgm", step.index);
            let path = self.dir.join(&name);
            let mut pgm = Vec::with_capacity(step.frame.len() + 20);
            pgm.extend_from_slice(
                format!("P5\n{} {}\n255\n", self.meta.width, self.meta.height).as_bytes(),
            );
            pgm.extend_from_slice(step.frame);
            std::fs::write(&path, pgm).map_err(|e| io(&name, e))?;
        }
        self.frames_written += 1;
        Ok(())
    }

    /// Flushes every file and writes `meta.json` with the frame count.
    pub fn finish(mut self) -> Result<Meta, DatasetError> {
        let io = |name: &str, e: std::io::Error| error(&self.dir.join(name), None, e.to_string());
        self.imv.flush().map_err(|e| io("vectors.imv", e))?;
        self.frames_csv.flush().map_err(|e| io("frames.csv", e))?;
        self.gyro_csv.flush().map_err(|e| io("gyro.csv", e))?;
        self.range_csv.flush().map_err(|e| io("range.csv", e))?;
        self.truth_csv.flush().map_err(|e| io("truth.csv", e))?;
        if let Some(luma) = &mut self.luma {
            luma.flush().map_err(|e| io(LUMA_FILE, e))?;
        }
        self.meta.frames = self.frames_written;
        let json = serde_json::to_string_pretty(&self.meta)
            .map_err(|e| error(&self.dir.join("meta.json"), None, e.to_string()))?;
        std::fs::write(self.dir.join("meta.json"), json + "\n").map_err(|e| io("meta.json", e))?;
        Ok(self.meta)
    }
}
