//! Motion fields and every way to get one.
//!
//! A [`MotionField`] is a set of point correspondences between the previous
//! and the current frame, in raw (distorted) image pixels. Every flow source
//! (VideoCore CME buffers, H.264 bitstream vectors, CPU block matching,
//! Lucas-Kanade, the simulator) produces one, and the rest of the pipeline
//! does not care which.

pub mod cme;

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
}

impl MotionField {
    /// An empty field for frames of the given size.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            vectors: heapless::Vec::new(),
        }
    }

    /// Removes all vectors, keeping the frame size (no allocation).
    pub fn clear(&mut self) {
        self.vectors.clear();
    }
}
