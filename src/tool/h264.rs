//! `piflow h264 FILE [--mvs OUT] [--passes N] [--json]`: reads the motion
//! vectors of an H.264 stream, writes them in libavcodec's `export_mvs`
//! layout for comparison (`tests/interop/test_h264_ffmpeg.py`) and times
//! the estimator (`tests/interop/bench_h264.py` sets it against
//! libavcodec on the same stream).

use std::fmt;
use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::estimation::flow::h264::{access_units, Decoder, ExportedVector, H264Error, H264Flow};
use crate::estimation::flow::{FlowError, FlowEstimator, MotionField, Payload};

/// Command-line options of `piflow h264`.
#[derive(clap::Args, Debug)]
pub struct H264Args {
    /// Annex B H.264 stream.
    pub file: PathBuf,
    /// Write the vectors here, in the `.mvs` layout of
    /// `tests/interop/h264_streams.py`.
    #[arg(long)]
    pub mvs: Option<PathBuf>,
    /// Timed passes over the stream (0: no timing).
    #[arg(long, default_value_t = 20)]
    pub passes: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Why `piflow h264` failed.
#[derive(Debug)]
pub enum H264ToolError {
    /// Reading the stream or writing the vectors failed.
    Io {
        /// The file.
        file: PathBuf,
        /// What happened.
        error: io::Error,
    },
    /// An access unit could not be read.
    Stream {
        /// Index of the access unit.
        unit: usize,
        /// What was wrong with it.
        error: H264Error,
    },
}

impl fmt::Display for H264ToolError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { file, error } => write!(f, "{}: {error}", file.display()),
            Self::Stream { unit, error } => write!(f, "access unit {unit}: {error}"),
        }
    }
}

impl std::error::Error for H264ToolError {}

/// Each picture's exported vectors.
fn vectors(units: &[&[u8]]) -> Result<Vec<Vec<ExportedVector>>, H264ToolError> {
    let mut decoder = Decoder::new();
    let mut out = Vec::new();
    for (unit, au) in units.iter().enumerate() {
        let kind = decoder
            .decode(au)
            .map_err(|error| H264ToolError::Stream { unit, error })?;
        if kind != crate::estimation::flow::h264::PictureKind::None {
            let mut v = Vec::new();
            decoder.exported_vectors(&mut v);
            out.push(v);
        }
    }
    Ok(out)
}

/// Writes the `.mvs` file: b"PFMV", u32 pictures, per picture a u32 count
/// and per vector i16 dst_x, i16 dst_y, u8 w, u8 h, i16 mx, i16 my (LE).
fn write_mvs(path: &Path, pictures: &[Vec<ExportedVector>]) -> io::Result<()> {
    let mut w = BufWriter::new(fs::File::create(path)?);
    w.write_all(b"PFMV")?;
    w.write_all(&(pictures.len() as u32).to_le_bytes())?;
    for p in pictures {
        w.write_all(&(p.len() as u32).to_le_bytes())?;
        for v in p {
            for x in [v.dst[0], v.dst[1]] {
                w.write_all(&x.to_le_bytes())?;
            }
            w.write_all(&[v.w, v.h])?;
            for x in v.mv {
                w.write_all(&x.to_le_bytes())?;
            }
        }
    }
    w.flush()
}

/// µs per access unit of each timed pass of the estimator (parse and
/// motion field), sorted; one untimed pass first.
fn time_passes(units: &[&[u8]], passes: usize) -> Result<Vec<f64>, H264ToolError> {
    let mut flow = H264Flow::new();
    let mut field = MotionField::new(0, 0);
    let mut per_unit = Vec::with_capacity(passes);
    for pass in 0..passes + usize::from(passes > 0) {
        let start = Instant::now();
        for (unit, au) in units.iter().enumerate() {
            flow.estimate(Payload::H264(au), &mut field)
                .map_err(|e| match e {
                    FlowError::H264(error) => H264ToolError::Stream { unit, error },
                    _ => H264ToolError::Stream {
                        unit,
                        error: H264Error::Unsupported("payload"),
                    },
                })?;
        }
        if pass > 0 {
            per_unit.push(start.elapsed().as_secs_f64() * 1e6 / units.len().max(1) as f64);
        }
    }
    per_unit.sort_by(f64::total_cmp);
    Ok(per_unit)
}

/// `piflow h264`.
pub fn run(args: &H264Args) -> Result<(), H264ToolError> {
    let stream = fs::read(&args.file).map_err(|error| H264ToolError::Io {
        file: args.file.clone(),
        error,
    })?;
    let units: Vec<&[u8]> = access_units(&stream).collect();
    let pictures = vectors(&units)?;
    if let Some(path) = &args.mvs {
        write_mvs(path, &pictures).map_err(|error| H264ToolError::Io {
            file: path.clone(),
            error,
        })?;
    }
    let times = time_passes(&units, args.passes)?;
    let count: usize = pictures.iter().map(Vec::len).sum();
    let (min, median) = match times.as_slice() {
        [] => (f64::NAN, f64::NAN),
        t => (t[0], t[t.len() / 2]),
    };
    if args.json {
        println!(
            "{{\"pictures\":{},\"vectors\":{count},\"passes\":{},\"us_per_picture_min\":{min:.3},\"us_per_picture_median\":{median:.3}}}",
            pictures.len(),
            times.len()
        );
    } else {
        println!(
            "{}: {} pictures, {count} vectors; {:.2} µs per picture (best of {} passes), median {:.2}",
            args.file.display(),
            pictures.len(),
            min,
            times.len(),
            median
        );
    }
    Ok(())
}
