//! Motion fields and every way to get one.
//!
//! A [`MotionField`] is a set of point correspondences between the previous
//! and the current frame, in raw (distorted) image pixels. Every flow source
//! (VideoCore CME buffers, H.264 bitstream vectors, CPU block matching,
//! Lucas-Kanade, the simulator) produces one, and the rest of the pipeline
//! does not care which.

pub mod block;
pub mod cme;
#[cfg(feature = "std")]
pub mod h264;
pub mod lk;
pub mod luma;
pub mod px4flow;
#[cfg(test)]
mod testing;

/// Largest number of vectors a field can hold (1280×720 in 16×16 blocks,
/// including the CME padding column, is 81×45 = 3645).
pub const MAX_VECTORS: usize = 4096;

/// One correspondence: a point in the current frame and where the same
/// ground point was seen in the previous frame. Raw image pixels, origin at
/// the centre of the top-left pixel, x right, y down.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FlowVector {
    /// Block centre (or feature point) in the current frame.
    pub cur: [f32; 2],
    /// The matching point in the previous frame.
    pub prev: [f32; 2],
    /// Match cost, source-specific (SAD of the 16×16 block for CME).
    pub cost: u32,
}

/// The correspondences between two consecutive frames.
#[derive(Clone, Debug, Default)]
pub struct MotionField {
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// The correspondences; may be empty (no motion information).
    pub vectors: heapless::Vec<FlowVector, MAX_VECTORS>,
    /// The smallest displacement the vectors resolve (px): 2 for CME, ¼ for
    /// H.264, ½ for PX4Flow's search, 0 for the sub-pixel estimators.
    pub step_px: f32,
}

impl MotionField {
    /// An empty field for frames of the given size.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            vectors: heapless::Vec::new(),
            step_px: 0.0,
        }
    }

    /// Removes all vectors, keeping the frame size (no allocation).
    pub fn clear(&mut self) {
        self.vectors.clear();
    }
}

/// The motion a caller expects a pair of frames to show, in raw pixels: the
/// point `p` of the current frame was at `p + offset_at(p)` in the previous
/// one. A similarity about `centre`, the last measured frame's motion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpectedMotion {
    /// The point the offsets are taken about (px; the principal point).
    pub centre: [f32; 2],
    /// The offset `prev − cur` at `centre` (px).
    pub offset: [f32; 2],
    /// Its change per pixel away from `centre` (rotation and scale), row-major.
    pub linear: [[f32; 2]; 2],
}

impl ExpectedMotion {
    /// The expected `prev − cur` at the current frame's point `p` (px).
    pub fn offset_at(&self, p: [f32; 2]) -> [f32; 2] {
        let d = [p[0] - self.centre[0], p[1] - self.centre[1]];
        let [m0, m1] = self.linear;
        [
            self.offset[0] + m0[0] * d[0] + m0[1] * d[1],
            self.offset[1] + m1[0] * d[0] + m1[1] * d[1],
        ]
    }
}

/// What a video backend captured for one frame, borrowed from its buffer.
#[derive(Clone, Copy, Debug)]
pub enum Payload<'a> {
    /// A VideoCore CME buffer (`{i8 x, i8 y, u16 sad}` per macroblock, one
    /// padding column; see [`cme`]).
    Cme {
        /// The buffer.
        bytes: &'a [u8],
        /// Frame width in pixels.
        width: u32,
        /// Frame height in pixels.
        height: u32,
    },
    /// One H.264 access unit (Annex B).
    H264(&'a [u8]),
    /// An 8-bit luma plane, row-major, `width` bytes per row.
    Luma {
        /// The pixels.
        pixels: &'a [u8],
        /// Frame width in pixels.
        width: u32,
        /// Frame height in pixels.
        height: u32,
    },
}

impl Payload<'_> {
    /// The name of the payload's kind, for messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Cme { .. } => "CME vectors",
            Self::H264(_) => "H.264 access unit",
            Self::Luma { .. } => "luma plane",
        }
    }
}

/// A flow estimator could not turn a payload into a motion field.
#[derive(Clone, Debug, PartialEq)]
pub enum FlowError {
    /// The estimator does not take this kind of payload.
    Unsupported {
        /// The estimator.
        estimator: &'static str,
        /// The payload's kind ([`Payload::kind`]).
        payload: &'static str,
    },
    /// A CME buffer does not fit the frame size.
    Cme(cme::CmeError),
    /// An H.264 access unit could not be read.
    #[cfg(feature = "std")]
    H264(h264::H264Error),
    /// A luma plane does not fit the estimator, or its settings are wrong.
    Luma(luma::LumaError),
}

impl core::fmt::Display for FlowError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Unsupported { estimator, payload } => {
                write!(f, "the {estimator} flow estimator cannot read a {payload}")
            }
            Self::Cme(e) => write!(f, "CME buffer: {e}"),
            #[cfg(feature = "std")]
            Self::H264(e) => write!(f, "H.264: {e}"),
            Self::Luma(e) => write!(f, "luma: {e}"),
        }
    }
}

/// Turns what a video backend captured into a [`MotionField`]. Created
/// once with its buffers; [`FlowEstimator::estimate`] allocates nothing.
pub trait FlowEstimator: Send {
    /// Fills `field` with the motion between the previous payload and this
    /// one (empty when there is none, e.g. the first frame).
    fn estimate(&mut self, payload: Payload<'_>, field: &mut MotionField) -> Result<(), FlowError>;

    /// Forgets the previous frame (a frame without motion information came
    /// in between): the next payload starts a new pair.
    fn reset(&mut self) {}

    /// The motion the caller expects the next pair to show (the last frame
    /// it measured well); `None` when it does not know. Estimators that
    /// search start there: the vehicle's motion changes little from one
    /// frame to the next.
    fn expect(&mut self, _expected: Option<ExpectedMotion>) {}

    /// What the bitstream decoder counted, for estimators that read H.264.
    #[cfg(feature = "std")]
    fn h264_stats(&self) -> Option<h264::H264Stats> {
        None
    }
}

/// The flow estimators a frame source can run (`--flow`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FlowKind {
    /// The VideoCore's CME vectors (CME buffers).
    #[default]
    Cme,
    /// CPU block matching, coarse to fine ([`block`]; luma planes).
    Sad,
    /// CPU pyramidal Lucas-Kanade ([`lk`]; luma planes).
    Lk,
}

impl FlowKind {
    /// Every kind, in `--flow` order.
    pub const ALL: [FlowKind; 3] = [FlowKind::Cme, FlowKind::Sad, FlowKind::Lk];

    /// The name `--flow` takes.
    pub fn name(self) -> &'static str {
        match self {
            Self::Cme => "cme",
            Self::Sad => "sad",
            Self::Lk => "lk",
        }
    }

    /// Whether the estimator reads luma planes (the others read CME buffers).
    pub fn reads_luma(self) -> bool {
        self != Self::Cme
    }

    /// Creates the estimator for `width × height` frames (allocates its
    /// buffers once); `max_sad` is the CME vectors' SAD limit.
    pub fn create(
        self,
        width: u32,
        height: u32,
        max_sad: u16,
    ) -> Result<alloc::boxed::Box<dyn FlowEstimator>, FlowError> {
        use alloc::boxed::Box;
        Ok(match self {
            Self::Cme => Box::new(cme::CmeFlow::new(max_sad)),
            Self::Sad => Box::new(block::BlockFlow::new(
                width,
                height,
                block::BlockConfig::default(),
            )?),
            Self::Lk => Box::new(lk::LkFlow::new(width, height, lk::LkConfig::default())?),
        })
    }
}

impl core::fmt::Display for FlowKind {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

impl core::str::FromStr for FlowKind {
    type Err = &'static str;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or("unknown flow estimator: expected cme, sad or lk")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expected_offset_turns_about_the_centre() {
        let turn = 0.1f32;
        let expected = ExpectedMotion {
            centre: [100.0, 50.0],
            offset: [3.0, -2.0],
            linear: [
                [turn.cos() - 1.0, -turn.sin()],
                [turn.sin(), turn.cos() - 1.0],
            ],
        };
        assert_eq!(expected.offset_at([100.0, 50.0]), [3.0, -2.0]);
        // 10 px right of the centre: turned by 0.1 rad, then shifted.
        let o = expected.offset_at([110.0, 50.0]);
        let want = [10.0 * turn.cos() - 10.0 + 3.0, 10.0 * turn.sin() - 2.0];
        assert!(
            (o[0] - want[0]).abs() < 1e-5 && (o[1] - want[1]).abs() < 1e-5,
            "{o:?}"
        );
    }
}
