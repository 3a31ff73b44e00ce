//! A recorded H.264 stream as a video backend.
//!
//! `FILE` is an Annex B elementary stream (what `raspivid -o`,
//! `libcamera-vid -o`, `ffmpeg -f h264` and the V4L2 encoders write);
//! `FILE.pts` beside it gives each picture's capture time in the
//! "timecode format v2" text that `raspivid --save-pts` and `libcamera-vid
//! --save-pts` write (and `mkvmerge --timestamps` reads): a first line
//! `# timecode format v2` (or `# timestamp format v2`), then one time in
//! milliseconds per picture, in stream order, decimals allowed. Lines
//! that are empty or start with `#` are skipped. Times must not decrease.
//!
//! The stream is played once, one access unit per frame; the flow
//! estimator ([`crate::estimation::flow::h264::H264Flow`]) reads the
//! vectors from it.

use std::fmt;
use std::path::{Path, PathBuf};

use super::{PayloadKind, SourceError, VideoBackend, VideoFrame};
use crate::estimation::flow::h264::{access_units, Decoder, PictureKind};
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
use crate::estimation::time::Micros;

/// Why a timestamp file was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum PtsError {
    /// The first line is not a v2 header.
    Header,
    /// A line is not a time in milliseconds (1-based line number).
    Line(usize),
    /// A time is earlier than the one before (1-based line number).
    Decreasing(usize),
}

impl fmt::Display for PtsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Header => f.write_str("first line is not \"# timecode format v2\""),
            Self::Line(n) => write!(f, "line {n}: not a time in milliseconds"),
            Self::Decreasing(n) => write!(f, "line {n}: time earlier than the line before"),
        }
    }
}

/// Parses a "timecode format v2" file into µs.
pub fn parse_pts(text: &str) -> Result<Vec<Micros>, PtsError> {
    let mut lines = text.lines().enumerate();
    let header = lines.next().map(|(_, l)| l.trim().to_ascii_lowercase());
    if !header.is_some_and(|h| h == "# timecode format v2" || h == "# timestamp format v2") {
        return Err(PtsError::Header);
    }
    let mut times: Vec<Micros> = Vec::new();
    for (i, line) in lines {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let ms: f64 = line.parse().map_err(|_| PtsError::Line(i + 1))?;
        if !(0.0..1e15).contains(&ms) {
            return Err(PtsError::Line(i + 1));
        }
        let t = (ms * 1000.0).round() as Micros;
        if times.last().is_some_and(|&last| t < last) {
            return Err(PtsError::Decreasing(i + 1));
        }
        times.push(t);
    }
    Ok(times)
}

/// The timestamp file of `stream`: `STREAM.pts`.
pub fn pts_path(stream: &Path) -> PathBuf {
    let mut name = stream.as_os_str().to_owned();
    name.push(".pts");
    PathBuf::from(name)
}

/// Plays an H.264 file and its timestamps.
pub struct H264FileBackend {
    stream: Vec<u8>,
    /// Byte ranges of the access units holding a picture.
    units: Units,
    times: Vec<Micros>,
    width: u32,
    height: u32,
    index: usize,
}

impl H264FileBackend {
    /// Loads `path` and `path.pts`.
    pub fn open(path: &Path) -> Result<Self, SourceError> {
        let err = |what: String| SourceError(format!("h264: {}: {what}", path.display()));
        let stream = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        let pts = pts_path(path);
        let text = std::fs::read_to_string(&pts)
            .map_err(|e| SourceError(format!("h264: {}: {e}", pts.display())))?;
        let times =
            parse_pts(&text).map_err(|e| SourceError(format!("h264: {}: {e}", pts.display())))?;
        Self::new(stream, times).map_err(err)
    }

    /// Plays `stream` with `times` (µs, one per picture).
    pub fn new(stream: Vec<u8>, times: Vec<Micros>) -> Result<Self, String> {
        let (units, (width, height)) = pictures(&stream)?;
        if units.len() != times.len() {
            return Err(format!(
                "{} pictures but {} timestamps",
                units.len(),
                times.len()
            ));
        }
        Ok(Self {
            stream,
            units,
            times,
            width,
            height,
            index: 0,
        })
    }

    /// Number of pictures.
    pub fn len(&self) -> usize {
        self.units.len()
    }

    /// The stream has no picture.
    pub fn is_empty(&self) -> bool {
        self.units.is_empty()
    }
}

/// Byte ranges of access units in a stream.
pub type Units = Vec<(usize, usize)>;

/// The access units of `stream` that hold a picture, and the frame size;
/// decodes the whole stream once, so that a stream the estimator cannot
/// read is refused before it plays.
pub fn pictures(stream: &[u8]) -> Result<(Units, (u32, u32)), String> {
    let mut decoder = Decoder::new();
    let mut units = Vec::new();
    let base = stream.as_ptr() as usize;
    for (i, au) in access_units(stream).enumerate() {
        let kind = decoder
            .decode(au)
            .map_err(|e| format!("access unit {i}: {e}"))?;
        if kind != PictureKind::None {
            let start = au.as_ptr() as usize - base;
            units.push((start, start + au.len()));
        }
    }
    if units.is_empty() {
        return Err("no picture in the stream".into());
    }
    Ok((units, decoder.frame_size()))
}

impl VideoBackend for H264FileBackend {
    fn kind(&self) -> PayloadKind {
        PayloadKind::H264
    }

    fn max_frame_bytes(&self) -> usize {
        self.units.iter().map(|(a, b)| b - a).max().unwrap_or(0)
    }

    fn next(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<bool, SourceError> {
        let (Some(&(start, end)), Some(&t)) =
            (self.units.get(self.index), self.times.get(self.index))
        else {
            return Ok(false);
        };
        self.index += 1;
        video.fill(t, self.width, self.height, &self.stream[start..end]);
        samples.clear_samples();
        samples.t_us = t;
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timecode_files_parse_to_microseconds() {
        let t = parse_pts("# timecode format v2\n0\n33.367\n\n# note\n66.7\n").unwrap();
        assert_eq!(t, vec![0, 33_367, 66_700]);
        assert!(parse_pts("# timestamp format v2\n1\n").is_ok());
    }

    #[test]
    fn bad_timecode_files_name_the_line() {
        assert_eq!(parse_pts("0\n33\n"), Err(PtsError::Header));
        assert_eq!(
            parse_pts("# timecode format v2\n0\nx\n"),
            Err(PtsError::Line(3))
        );
        assert_eq!(
            parse_pts("# timecode format v2\n0\n-5\n"),
            Err(PtsError::Line(3))
        );
        assert_eq!(
            parse_pts("# timecode format v2\n9\n3\n"),
            Err(PtsError::Decreasing(3))
        );
        assert_eq!(
            parse_pts("# timecode format v2\nNaN\n"),
            Err(PtsError::Line(2))
        );
    }

    #[test]
    fn the_pts_file_sits_beside_the_stream() {
        assert_eq!(
            pts_path(Path::new("/a/b.h264")),
            PathBuf::from("/a/b.h264.pts")
        );
    }

    #[test]
    fn a_stream_without_pictures_is_refused() {
        assert!(H264FileBackend::new(vec![0, 0, 1, 9, 0x10], vec![]).is_err());
    }
}
