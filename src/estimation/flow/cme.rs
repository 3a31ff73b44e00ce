//! VideoCore CME (coarse motion estimation) buffers and `.imv` motion files.
//!
//! The H.264 encoder of the VideoCore emits, per frame, one entry per 16×16
//! macroblock plus one padding column: `cols = ceil(w/16) + 1`,
//! `rows = ceil(h/16)`, 4 bytes per entry `{i8 x, i8 y, u16 sad}`
//! little-endian, row-major. A `raspivid -x` / picamera motion file is these
//! buffers concatenated without a header.

use core::fmt;

use super::{FlowError, FlowEstimator, FlowVector, MotionField, Payload};

/// Bytes per macroblock entry.
pub const ENTRY_BYTES: usize = 4;
/// Macroblock edge length in pixels.
pub const BLOCK: u32 = 16;
/// The CME's vector step (px): it reports even displacements only.
pub const STEP_PX: f32 = 2.0;

/// Macroblock columns (including the padding column) and rows of a frame.
pub fn grid(width: u32, height: u32) -> (usize, usize) {
    (
        width.div_ceil(BLOCK) as usize + 1,
        height.div_ceil(BLOCK) as usize,
    )
}

/// Size in bytes of one frame's CME buffer.
pub fn frame_bytes(width: u32, height: u32) -> usize {
    let (cols, rows) = grid(width, height);
    cols * rows * ENTRY_BYTES
}

/// One macroblock entry as the encoder writes it.
///
/// Sign convention: the vector points from the macroblock in the *current*
/// frame to its best match in the *previous* frame, in pixels:
/// `prev = centre + (x, y)`. A camera panning right makes the ground move
/// left in the image, so the match in the previous frame lies to the right
/// and `x > 0`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CmeVector {
    /// Horizontal displacement to the match in the previous frame (px).
    pub x: i8,
    /// Vertical displacement to the match in the previous frame (px).
    pub y: i8,
    /// Sum of absolute differences of the 16×16 match.
    pub sad: u16,
}

impl CmeVector {
    /// Decodes one little-endian 4-byte entry.
    pub fn from_bytes(b: [u8; ENTRY_BYTES]) -> Self {
        Self {
            x: b[0] as i8,
            y: b[1] as i8,
            sad: u16::from_le_bytes([b[2], b[3]]),
        }
    }
}

/// Why a CME buffer or `.imv` file was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CmeError {
    /// The frame size gives an empty macroblock grid.
    EmptyFrame { width: u32, height: u32 },
    /// A single-frame buffer has the wrong length.
    FrameSize { expected: usize, found: usize },
    /// A motion file is not a whole number of frame buffers.
    FileLength {
        frame_bytes: usize,
        found: usize,
        remainder: usize,
    },
}

impl fmt::Display for CmeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::EmptyFrame { width, height } => {
                write!(f, "frame size {width}x{height} has no macroblocks")
            }
            Self::FrameSize { expected, found } => write!(
                f,
                "CME buffer has {found} bytes, expected {expected} for this frame size"
            ),
            Self::FileLength {
                frame_bytes,
                found,
                remainder,
            } => write!(
                f,
                "motion file has {found} bytes, not a multiple of the {frame_bytes}-byte \
                 frame buffer ({remainder} bytes left over: truncated or wrong frame size)"
            ),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for CmeError {}

/// One frame's CME buffer, validated against the frame size.
#[derive(Clone, Copy, Debug)]
pub struct CmeFrame<'a> {
    width: u32,
    height: u32,
    cols: usize,
    rows: usize,
    bytes: &'a [u8],
}

impl<'a> CmeFrame<'a> {
    /// Wraps a buffer for frames of `width`×`height`, checking its length.
    pub fn parse(bytes: &'a [u8], width: u32, height: u32) -> Result<Self, CmeError> {
        let expected = frame_bytes(width, height);
        if expected == 0 || width == 0 {
            return Err(CmeError::EmptyFrame { width, height });
        }
        if bytes.len() != expected {
            return Err(CmeError::FrameSize {
                expected,
                found: bytes.len(),
            });
        }
        let (cols, rows) = grid(width, height);
        Ok(Self {
            width,
            height,
            cols,
            rows,
            bytes,
        })
    }

    /// Macroblock columns without the padding column.
    pub fn block_cols(&self) -> usize {
        self.cols - 1
    }

    /// Macroblock rows.
    pub fn block_rows(&self) -> usize {
        self.rows
    }

    /// The entry of macroblock (`col`, `row`); `col` may address the padding
    /// column. `None` outside the grid.
    pub fn get(&self, col: usize, row: usize) -> Option<CmeVector> {
        if col >= self.cols || row >= self.rows {
            return None;
        }
        let at = (row * self.cols + col) * ENTRY_BYTES;
        let entry = self.bytes.get(at..at + ENTRY_BYTES)?;
        Some(CmeVector::from_bytes([
            entry[0], entry[1], entry[2], entry[3],
        ]))
    }

    /// Whether any macroblock has a non-zero vector or SAD. The first
    /// buffer of a stream comes all-zero (no reference frame); later, an
    /// all-zero buffer means two identical frames (a still, noiseless
    /// scene), and a hovering camera gives zero vectors with non-zero SAD.
    pub fn has_vectors(&self) -> bool {
        self.blocks().any(|(_, v)| v != CmeVector::default())
    }

    /// Iterates the macroblocks (padding column skipped) with their centres
    /// in the current frame (pixels, origin at the top-left pixel's centre).
    pub fn blocks(&self) -> impl Iterator<Item = ([f32; 2], CmeVector)> + '_ {
        let block_cols = self.block_cols();
        (0..self.rows).flat_map(move |row| {
            (0..block_cols).filter_map(move |col| {
                let v = self.get(col, row)?;
                Some((block_centre(col, row), v))
            })
        })
    }

    /// Frame width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Frame height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }
}

/// Centre of macroblock (`col`, `row`) in pixels.
pub fn block_centre(col: usize, row: usize) -> [f32; 2] {
    let half = (BLOCK as f32 - 1.0) * 0.5;
    [
        (col as u32 * BLOCK) as f32 + half,
        (row as u32 * BLOCK) as f32 + half,
    ]
}

/// Outcome of turning one CME buffer into a [`MotionField`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Selection {
    /// The buffer carries no motion information (the stream's first, with
    /// no reference frame); the field is left empty.
    NoMotionInfo,
    /// Vectors were selected.
    Vectors {
        /// Vectors put into the field.
        kept: usize,
        /// Vectors dropped because their SAD exceeded the threshold.
        over_sad: usize,
        /// Vectors dropped because their block centre lies outside the frame.
        outside: usize,
    },
}

/// Fills `field` with the usable vectors of `frame`: skips the padding
/// column, the blocks whose centre falls outside the image, and every vector
/// whose SAD exceeds `max_sad`. The `first` buffer of a stream, when it is
/// all-zero, leaves the field empty and reports [`Selection::NoMotionInfo`];
/// any later all-zero buffer is a still scene (every vector zero).
pub fn select(
    frame: &CmeFrame<'_>,
    max_sad: u16,
    first: bool,
    field: &mut MotionField,
) -> Selection {
    field.clear();
    field.width = frame.width;
    field.height = frame.height;
    field.step_px = STEP_PX;
    if first && !frame.has_vectors() {
        return Selection::NoMotionInfo;
    }
    let (mut kept, mut over_sad, mut outside) = (0, 0, 0);
    let (w, h) = (frame.width as f32, frame.height as f32);
    for (centre, v) in frame.blocks() {
        if centre[0] > w - 1.0 || centre[1] > h - 1.0 {
            outside += 1;
            continue;
        }
        if v.sad > max_sad {
            over_sad += 1;
            continue;
        }
        let vector = FlowVector {
            cur: centre,
            prev: [centre[0] + f32::from(v.x), centre[1] + f32::from(v.y)],
            cost: u32::from(v.sad),
        };
        if field.vectors.push(vector).is_err() {
            break;
        }
        kept += 1;
    }
    Selection::Vectors {
        kept,
        over_sad,
        outside,
    }
}

/// A `.imv` motion file: per-frame CME buffers concatenated, no header.
#[derive(Clone, Copy, Debug)]
pub struct ImvFile<'a> {
    width: u32,
    height: u32,
    frame_bytes: usize,
    bytes: &'a [u8],
}

impl<'a> ImvFile<'a> {
    /// Checks that `bytes` is a whole number of frame buffers.
    pub fn parse(bytes: &'a [u8], width: u32, height: u32) -> Result<Self, CmeError> {
        let frame_bytes = frame_bytes(width, height);
        if frame_bytes == 0 || width == 0 {
            return Err(CmeError::EmptyFrame { width, height });
        }
        let remainder = bytes.len() % frame_bytes;
        if remainder != 0 {
            return Err(CmeError::FileLength {
                frame_bytes,
                found: bytes.len(),
                remainder,
            });
        }
        Ok(Self {
            width,
            height,
            frame_bytes,
            bytes,
        })
    }

    /// Number of frames in the file.
    pub fn len(&self) -> usize {
        self.bytes.len() / self.frame_bytes
    }

    /// Whether the file holds no frame.
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// The buffer of frame `index`.
    pub fn frame(&self, index: usize) -> Option<CmeFrame<'a>> {
        let start = index.checked_mul(self.frame_bytes)?;
        let chunk = self.bytes.get(start..start + self.frame_bytes)?;
        CmeFrame::parse(chunk, self.width, self.height).ok()
    }

    /// Iterates the frames in order.
    pub fn frames(&self) -> impl Iterator<Item = CmeFrame<'a>> + '_ {
        (0..self.len()).filter_map(|i| self.frame(i))
    }
}

/// The VideoCore's motion vectors as a flow estimator: each CME buffer is
/// parsed and its vectors selected ([`select`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CmeFlow {
    /// Vectors with a larger SAD are dropped (BFLOW_V_THLD).
    pub max_sad: u16,
    /// What the last selection did; `None` before the first buffer.
    pub last: Option<Selection>,
}

impl CmeFlow {
    /// An estimator dropping vectors whose SAD exceeds `max_sad`.
    pub fn new(max_sad: u16) -> Self {
        Self {
            max_sad,
            last: None,
        }
    }
}

impl FlowEstimator for CmeFlow {
    fn estimate(&mut self, payload: Payload<'_>, field: &mut MotionField) -> Result<(), FlowError> {
        let Payload::Cme {
            bytes,
            width,
            height,
        } = payload
        else {
            field.clear();
            return Err(FlowError::Unsupported {
                estimator: "CME",
                payload: payload.kind(),
            });
        };
        let frame = CmeFrame::parse(bytes, width, height).map_err(FlowError::Cme)?;
        let first = self.last.is_none();
        self.last = Some(select(&frame, self.max_sad, first, field));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn buffer(width: u32, height: u32, entry: impl Fn(usize, usize) -> [u8; 4]) -> Vec<u8> {
        let (cols, rows) = grid(width, height);
        let mut out = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                out.extend_from_slice(&entry(c, r));
            }
        }
        out
    }

    #[test]
    fn sizes_follow_the_videocore_layout() {
        assert_eq!(grid(480, 480), (31, 30));
        assert_eq!(frame_bytes(480, 480), 31 * 30 * 4);
        assert_eq!(grid(1280, 720), (81, 45));
        assert_eq!(grid(641, 479), (42, 30));
    }

    #[test]
    fn entries_decode_little_endian_signed() {
        let v = CmeVector::from_bytes([0xfe, 0x40, 0x34, 0x12]);
        assert_eq!(
            v,
            CmeVector {
                x: -2,
                y: 64,
                sad: 0x1234
            }
        );
    }

    #[test]
    fn wrong_sizes_name_expected_and_found() {
        let err = CmeFrame::parse(&[0u8; 100], 480, 480).unwrap_err();
        assert_eq!(
            err,
            CmeError::FrameSize {
                expected: 3720,
                found: 100
            }
        );
        let text = err.to_string();
        assert!(text.contains("3720") && text.contains("100"), "{text}");
        assert_eq!(
            CmeFrame::parse(&[], 0, 480).unwrap_err(),
            CmeError::EmptyFrame {
                width: 0,
                height: 480
            }
        );
    }

    #[test]
    fn truncated_motion_file_is_rejected() {
        let bytes = vec![0u8; 3720 * 2 + 17];
        let err = ImvFile::parse(&bytes, 480, 480).unwrap_err();
        assert_eq!(
            err,
            CmeError::FileLength {
                frame_bytes: 3720,
                found: 3720 * 2 + 17,
                remainder: 17
            }
        );
        assert!(err.to_string().contains("3720"));
    }

    #[test]
    fn motion_file_splits_into_frames() {
        let mut bytes = buffer(64, 32, |_, _| [0; 4]);
        bytes.extend(buffer(64, 32, |c, r| [c as u8, r as u8, 1, 0]));
        let file = ImvFile::parse(&bytes, 64, 32).unwrap();
        assert_eq!(file.len(), 2);
        assert!(!file.frame(0).unwrap().has_vectors());
        let second = file.frame(1).unwrap();
        assert!(second.has_vectors());
        assert_eq!(second.get(3, 1).unwrap().x, 3);
        assert!(file.frame(2).is_none());
        assert_eq!(file.frames().count(), 2);
    }

    #[test]
    fn sign_convention_prev_is_centre_plus_vector() {
        // Every block says: my match in the previous frame is 6 px right, 2 px up.
        let bytes = buffer(64, 32, |_, _| [6, (-2i8) as u8, 50, 0]);
        let frame = CmeFrame::parse(&bytes, 64, 32).unwrap();
        let mut field = MotionField::default();
        let sel = select(&frame, 1000, false, &mut field);
        assert_eq!(
            sel,
            Selection::Vectors {
                kept: 8,
                over_sad: 0,
                outside: 0
            }
        );
        let first = field.vectors[0];
        assert_eq!(first.cur, [7.5, 7.5]);
        assert_eq!(first.prev, [13.5, 5.5]);
        assert_eq!(first.cost, 50);
        let last = field.vectors[7];
        assert_eq!(last.cur, [55.5, 23.5]);
    }

    #[test]
    fn padding_column_is_skipped() {
        // Padding column (index 4 for 64 px) holds garbage that must not appear.
        let bytes = buffer(64, 32, |c, _| {
            if c == 4 {
                [99, 99, 9, 9]
            } else {
                [2, 0, 10, 0]
            }
        });
        let frame = CmeFrame::parse(&bytes, 64, 32).unwrap();
        let mut field = MotionField::default();
        select(&frame, u16::MAX, false, &mut field);
        assert_eq!(field.vectors.len(), 8);
        assert!(field.vectors.iter().all(|v| v.prev[0] - v.cur[0] == 2.0));
    }

    #[test]
    fn only_the_first_all_zero_frame_has_no_motion() {
        let zero = buffer(64, 32, |_, _| [0; 4]);
        let frame = CmeFrame::parse(&zero, 64, 32).unwrap();
        let mut field = MotionField::default();
        field.vectors.push(FlowVector::default()).unwrap();
        assert_eq!(
            select(&frame, u16::MAX, true, &mut field),
            Selection::NoMotionInfo
        );
        assert!(field.vectors.is_empty());
        // Two identical frames later in the stream: a still scene.
        assert_eq!(
            select(&frame, u16::MAX, false, &mut field),
            Selection::Vectors {
                kept: 8,
                over_sad: 0,
                outside: 0
            }
        );
        assert!(field.vectors.iter().all(|v| v.cur == v.prev));

        let hover = buffer(64, 32, |_, _| [0, 0, 120, 0]);
        let frame = CmeFrame::parse(&hover, 64, 32).unwrap();
        select(&frame, u16::MAX, true, &mut field);
        assert_eq!(field.vectors.len(), 8);
        assert!(field.vectors.iter().all(|v| v.cur == v.prev));
    }

    #[test]
    fn sad_threshold_and_partial_blocks() {
        // 40×20: 3 columns (last one partial, centre 39.5 > 39) + padding, 2 rows
        // (second partial, centre 23.5 > 19).
        let bytes = buffer(40, 20, |c, _| [0, 0, if c == 0 { 250 } else { 10 }, 0]);
        let frame = CmeFrame::parse(&bytes, 40, 20).unwrap();
        let mut field = MotionField::default();
        assert_eq!(
            select(&frame, 200, false, &mut field),
            Selection::Vectors {
                kept: 1,
                over_sad: 1,
                outside: 4
            }
        );
        assert_eq!(field.vectors[0].cur, [23.5, 7.5]);
    }
}
