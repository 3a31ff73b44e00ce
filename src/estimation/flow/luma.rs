//! Luma planes for the CPU flow estimators: validation, image pyramids and
//! the frame pair an estimator keeps between calls.
//!
//! Buffers are allocated once, when an estimator is created for a frame
//! size (`alloc`, creation time only); every later frame is written into
//! them in place. A frame of another size is refused and counted.

use alloc::vec;
use alloc::vec::Vec;
use core::fmt;

use super::{FlowError, MotionField, Payload};

/// Most pyramid levels an estimator builds.
pub const MAX_LEVELS: usize = 6;

/// Smallest frame edge an estimator takes, px.
pub const MIN_EDGE: u32 = 32;

/// Smallest edge of the coarsest pyramid level, px.
pub const MIN_COARSE_EDGE: u32 = 8;

/// Largest frame edge an estimator takes, px.
pub const MAX_EDGE: u32 = 4096;

/// Why a luma plane was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LumaError {
    /// The plane is not `width × height` bytes.
    PlaneSize {
        /// Bytes expected.
        expected: usize,
        /// Bytes found.
        found: usize,
    },
    /// The frame size is not the one the estimator was created for.
    FrameSize {
        /// The estimator's frame size.
        expected: (u32, u32),
        /// The payload's.
        found: (u32, u32),
    },
    /// A frame edge is outside [`MIN_EDGE`]..=[`MAX_EDGE`], or the
    /// configuration asks for levels the frame is too small for.
    Unsupported {
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
    },
    /// An estimator setting is out of its range.
    Config(&'static str),
}

impl fmt::Display for LumaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::PlaneSize { expected, found } => {
                write!(f, "luma plane has {found} bytes, expected {expected}")
            }
            Self::FrameSize { expected, found } => write!(
                f,
                "frame is {}x{}, the estimator was made for {}x{}",
                found.0, found.1, expected.0, expected.1
            ),
            Self::Unsupported { width, height } => write!(
                f,
                "frame size {width}x{height} unsupported (edges {MIN_EDGE}..={MAX_EDGE}, \
                 at least {MIN_COARSE_EDGE} px at the coarsest pyramid level)"
            ),
            Self::Config(what) => write!(f, "flow estimator setting out of range: {what}"),
        }
    }
}

/// One 8-bit image, row-major, `width` bytes per row.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// The pixels.
    pub data: Vec<u8>,
}

impl Image {
    /// A black image (allocates).
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height],
        }
    }

    /// Row `y`, from column `x` on.
    #[inline]
    pub fn row(&self, x: usize, y: usize) -> &[u8] {
        &self.data[y * self.width + x..(y + 1) * self.width]
    }

    /// Fills this image with `src` halved: each pixel the rounded mean of
    /// a 2×2 block (odd last rows and columns dropped).
    pub fn downsample_from(&mut self, src: &Image) {
        let w = self.width;
        for y in 0..self.height {
            let top = &src.data[2 * y * src.width..][..2 * w];
            let bottom = &src.data[(2 * y + 1) * src.width..][..2 * w];
            let out = &mut self.data[y * w..(y + 1) * w];
            for (x, o) in out.iter_mut().enumerate() {
                let s = u16::from(top[2 * x])
                    + u16::from(top[2 * x + 1])
                    + u16::from(bottom[2 * x])
                    + u16::from(bottom[2 * x + 1]);
                *o = ((s + 2) >> 2) as u8;
            }
        }
    }
}

/// An image pyramid: level 0 the frame, each next level half the size.
#[derive(Clone, Debug)]
pub struct Pyramid {
    levels: heapless::Vec<Image, MAX_LEVELS>,
}

impl Pyramid {
    /// Allocates `levels` levels (1..=[`MAX_LEVELS`]) for frames of
    /// `width × height`; the coarsest must keep [`MIN_COARSE_EDGE`] px.
    pub fn new(width: u32, height: u32, levels: usize) -> Result<Self, LumaError> {
        let unsupported = LumaError::Unsupported { width, height };
        let edges = MIN_EDGE..=MAX_EDGE;
        if !edges.contains(&width)
            || !edges.contains(&height)
            || !(1..=MAX_LEVELS).contains(&levels)
        {
            return Err(unsupported);
        }
        let shift = levels - 1;
        if (width >> shift) < MIN_COARSE_EDGE || (height >> shift) < MIN_COARSE_EDGE {
            return Err(unsupported);
        }
        let mut out = heapless::Vec::new();
        for l in 0..levels {
            let image = Image::new((width as usize) >> l, (height as usize) >> l);
            out.push(image).map_err(|_| unsupported)?;
        }
        Ok(Self { levels: out })
    }

    /// Level `l` (0 = full size).
    #[inline]
    pub fn level(&self, l: usize) -> &Image {
        &self.levels[l]
    }

    /// Number of levels.
    pub fn len(&self) -> usize {
        self.levels.len()
    }

    /// Whether the pyramid has no level (never, once built).
    pub fn is_empty(&self) -> bool {
        self.levels.is_empty()
    }

    /// Copies `pixels` (exactly level 0's size) in and rebuilds the levels.
    fn fill(&mut self, pixels: &[u8]) {
        self.levels[0].data.copy_from_slice(pixels);
        for l in 1..self.levels.len() {
            let (fine, coarse) = self.levels.split_at_mut(l);
            coarse[0].downsample_from(&fine[l - 1]);
        }
    }
}

/// The previous and current frame's pyramids, swapped on each frame.
#[derive(Clone, Debug)]
pub struct FramePair {
    width: u32,
    height: u32,
    prev: Pyramid,
    cur: Pyramid,
    have_prev: bool,
    /// Payloads refused (wrong size); each also returned as an error.
    pub rejected: u32,
}

impl FramePair {
    /// Two pyramids of `levels` levels for `width × height` frames.
    pub fn new(width: u32, height: u32, levels: usize) -> Result<Self, LumaError> {
        let prev = Pyramid::new(width, height, levels)?;
        Ok(Self {
            width,
            height,
            cur: prev.clone(),
            prev,
            have_prev: false,
            rejected: 0,
        })
    }

    /// Frame width and height.
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Takes the next frame: checks it, makes the current frame the
    /// previous one and builds the new one's pyramid. `Ok(true)` when a
    /// previous frame exists (a pair to match). A refused frame changes
    /// nothing but the counter.
    pub fn push(&mut self, pixels: &[u8], width: u32, height: u32) -> Result<bool, LumaError> {
        if let Err(e) = self.check(pixels, width, height) {
            self.rejected = self.rejected.saturating_add(1);
            return Err(e);
        }
        core::mem::swap(&mut self.prev, &mut self.cur);
        self.cur.fill(pixels);
        let pair = self.have_prev;
        self.have_prev = true;
        Ok(pair)
    }

    /// What every luma estimator does first: clears `field`, takes the
    /// luma plane of `payload` (another kind is refused in the name of
    /// `estimator`) and gives the field its size and the estimator's vector
    /// step `step_px`. `Ok(true)` when there is a pair to match (see
    /// [`FramePair::push`]).
    pub fn take(
        &mut self,
        estimator: &'static str,
        step_px: f32,
        payload: Payload<'_>,
        field: &mut MotionField,
    ) -> Result<bool, FlowError> {
        field.clear();
        let Payload::Luma {
            pixels,
            width,
            height,
        } = payload
        else {
            return Err(FlowError::Unsupported {
                estimator,
                payload: payload.kind(),
            });
        };
        (field.width, field.height, field.step_px) = (width, height, step_px);
        self.push(pixels, width, height).map_err(FlowError::Luma)
    }

    /// Forgets the previous frame (the next push starts a new pair).
    pub fn reset(&mut self) {
        self.have_prev = false;
    }

    fn check(&self, pixels: &[u8], width: u32, height: u32) -> Result<(), LumaError> {
        if (width, height) != (self.width, self.height) {
            return Err(LumaError::FrameSize {
                expected: (self.width, self.height),
                found: (width, height),
            });
        }
        let expected = width as usize * height as usize;
        if pixels.len() != expected {
            return Err(LumaError::PlaneSize {
                expected,
                found: pixels.len(),
            });
        }
        Ok(())
    }

    /// The previous frame's pyramid.
    pub fn prev(&self) -> &Pyramid {
        &self.prev
    }

    /// The current frame's pyramid.
    pub fn cur(&self) -> &Pyramid {
        &self.cur
    }
}

/// Sum of absolute differences of an `n × n` block of `a` at (`ax`, `ay`)
/// and of `b` at (`bx`, `by`) (top-left corners, inside both images).
/// Rows are summed as slices, which the compiler vectorises (`psadbw` on
/// x86-64, `vabal` with `+neon`); 8- and 16-pixel blocks have fixed-width
/// rows, without a scalar tail.
#[inline]
pub fn sad(a: &Image, ax: usize, ay: usize, b: &Image, bx: usize, by: usize, n: usize) -> u32 {
    match n {
        8 => sad_fixed::<8>(a, ax, ay, b, bx, by),
        16 => sad_fixed::<16>(a, ax, ay, b, bx, by),
        _ => {
            let mut total = 0u32;
            for r in 0..n {
                let ra = &a.row(ax, ay + r)[..n];
                let rb = &b.row(bx, by + r)[..n];
                total += row_sad(ra, rb);
            }
            total
        }
    }
}

/// [`sad`] for `N × N` blocks.
#[inline]
fn sad_fixed<const N: usize>(
    a: &Image,
    ax: usize,
    ay: usize,
    b: &Image,
    bx: usize,
    by: usize,
) -> u32 {
    let mut total = 0u32;
    for r in 0..N {
        let (Some(ra), Some(rb)) = (
            a.row(ax, ay + r).first_chunk::<N>(),
            b.row(bx, by + r).first_chunk::<N>(),
        ) else {
            // The caller keeps blocks inside; a row cut short counts as
            // the worst match.
            return u32::MAX;
        };
        let mut s = 0u16;
        for i in 0..N {
            s += u16::from(ra[i].abs_diff(rb[i]));
        }
        total += u32::from(s);
    }
    total
}

/// SAD of two equal-length rows.
#[inline]
fn row_sad(a: &[u8], b: &[u8]) -> u32 {
    let mut s = 0u32;
    for (&x, &y) in a.iter().zip(b) {
        s += u32::from(x.abs_diff(y));
    }
    s
}

/// An 8×8 block of one image, its rows packed into words: loaded once,
/// then matched against many positions of another image without
/// re-reading it (the block matcher's and PX4Flow's inner loop).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Block8 {
    rows: [u64; 8],
}

impl Block8 {
    /// The block of `image` with top-left corner (`x`, `y`); `None` when it
    /// does not fit inside.
    #[inline]
    pub fn load(image: &Image, x: usize, y: usize) -> Option<Self> {
        Some(Self {
            rows: block_rows(image, x, y)?,
        })
    }

    /// SAD of this block against `image`'s block at (`x`, `y`); `None`
    /// when that block does not fit inside. Equal to [`sad`].
    #[inline]
    pub fn sad(&self, image: &Image, x: usize, y: usize) -> Option<u32> {
        Some(sad_words(&self.rows, &block_rows(image, x, y)?))
    }
}

/// The eight rows of the 8×8 block at (`x`, `y`), eight pixels a word
/// (little-endian); `None` outside. One bounds check for the block.
#[inline]
fn block_rows(image: &Image, x: usize, y: usize) -> Option<[u64; 8]> {
    if x + 8 > image.width || y + 8 > image.height {
        return None;
    }
    let w = image.width;
    let start = y * w + x;
    let span = image.data.get(start..start + 7 * w + 8)?;
    let mut rows = [0; 8];
    for (r, word) in rows.iter_mut().enumerate() {
        *word = u64::from_le_bytes(*span.get(r * w..)?.first_chunk::<8>()?);
    }
    Some(rows)
}

/// SAD of two 8×8 blocks in words: two rows per `psadbw` (SSE2, part of
/// the x86-64 baseline).
#[cfg(target_arch = "x86_64")]
#[inline]
fn sad_words(a: &[u64; 8], b: &[u64; 8]) -> u32 {
    use core::arch::x86_64::{
        _mm_add_epi64, _mm_cvtsi128_si32, _mm_sad_epu8, _mm_set_epi64x, _mm_setzero_si128,
        _mm_srli_si128,
    };
    // SAFETY: the intrinsics need SSE2 only, which every x86-64 CPU has
    // (the target's baseline), and touch no memory.
    unsafe {
        let mut acc = _mm_setzero_si128();
        for r in (0..8).step_by(2) {
            let x = _mm_set_epi64x(a[r + 1] as i64, a[r] as i64);
            let y = _mm_set_epi64x(b[r + 1] as i64, b[r] as i64);
            acc = _mm_add_epi64(acc, _mm_sad_epu8(x, y));
        }
        let total = _mm_add_epi64(acc, _mm_srli_si128::<8>(acc));
        _mm_cvtsi128_si32(total) as u32
    }
}

/// SAD of two 8×8 blocks in words (plain loops elsewhere; `+neon`
/// vectorises them).
#[cfg(not(target_arch = "x86_64"))]
#[inline]
fn sad_words(a: &[u64; 8], b: &[u64; 8]) -> u32 {
    sad_words_portable(a, b)
}

/// [`sad_words`] one pixel at a time: the other targets' path, and what
/// the SIMD one is tested against.
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
#[inline]
fn sad_words_portable(a: &[u64; 8], b: &[u64; 8]) -> u32 {
    let mut total = 0;
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (x.to_le_bytes(), y.to_le_bytes());
        for i in 0..8 {
            total += u32::from(x[i].abs_diff(y[i]));
        }
    }
    total
}

/// The same SAD one pixel at a time, without slices: the reference the
/// vectorised path is tested against.
pub fn sad_reference(
    a: &Image,
    ax: usize,
    ay: usize,
    b: &Image,
    bx: usize,
    by: usize,
    n: usize,
) -> u32 {
    let mut total = 0u32;
    for r in 0..n {
        for c in 0..n {
            let pa = i32::from(a.data[(ay + r) * a.width + ax + c]);
            let pb = i32::from(b.data[(by + r) * b.width + bx + c]);
            total += (pa - pb).unsigned_abs();
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(width: usize, height: usize, seed: u32) -> Image {
        let mut image = Image::new(width, height);
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        for p in &mut image.data {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            *p = (s >> 24) as u8;
        }
        image
    }

    #[test]
    fn vectorised_sad_equals_the_reference() {
        let (a, b) = (noise(64, 48, 1), noise(64, 48, 2));
        for n in [4, 8, 15, 16] {
            for (ax, ay, bx, by) in [(0, 0, 3, 5), (17, 9, 30, 20), (64 - n, 48 - n, 1, 2)] {
                assert_eq!(
                    sad(&a, ax, ay, &b, bx, by, n),
                    sad_reference(&a, ax, ay, &b, bx, by, n),
                    "n {n} at {ax},{ay} / {bx},{by}"
                );
            }
        }
    }

    #[test]
    fn packed_block_sad_equals_the_reference() {
        let (a, b) = (noise(64, 48, 3), noise(64, 48, 4));
        for (ax, ay, bx, by) in [
            (0, 0, 3, 5),
            (17, 9, 30, 20),
            (56, 40, 1, 2),
            (5, 3, 56, 40),
        ] {
            let block = Block8::load(&a, ax, ay).unwrap();
            assert_eq!(
                block.sad(&b, bx, by),
                Some(sad_reference(&a, ax, ay, &b, bx, by, 8)),
                "at {ax},{ay} / {bx},{by}"
            );
        }
        assert!(Block8::load(&a, 57, 0).is_none());
        assert!(Block8::load(&a, 0, 41).is_none());
        let block = Block8::load(&a, 0, 0).unwrap();
        assert_eq!(block.sad(&b, 0, 41), None);
        assert_eq!(block.sad(&b, 57, 0), None);
    }

    #[test]
    fn simd_block_sad_equals_the_portable_one() {
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let mut word = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for _ in 0..500 {
            let a: [u64; 8] = core::array::from_fn(|_| word());
            let b: [u64; 8] = core::array::from_fn(|_| word());
            assert_eq!(sad_words(&a, &b), sad_words_portable(&a, &b));
        }
        let (zero, full) = ([0u64; 8], [u64::MAX; 8]);
        assert_eq!(sad_words(&zero, &full), 64 * 255);
        assert_eq!(sad_words_portable(&full, &zero), 64 * 255);
    }

    #[test]
    fn pyramid_levels_are_rounded_2x2_means() {
        let mut p = Pyramid::new(64, 34, 3).unwrap();
        let mut pixels = vec![0u8; 64 * 34];
        pixels[0] = 1;
        pixels[1] = 2;
        pixels[64] = 3;
        pixels[65] = 4;
        p.fill(&pixels);
        assert_eq!((p.level(1).width, p.level(1).height), (32, 17));
        assert_eq!(p.level(1).data[0], 3); // (10 + 2) / 4
        assert!(Pyramid::new(64, 34, 4).is_err(), "coarsest 4 px high");
        assert!(Pyramid::new(31, 64, 1).is_err());
    }

    #[test]
    fn frame_pair_refuses_and_counts_wrong_planes() {
        let mut pair = FramePair::new(32, 32, 1).unwrap();
        let plane = vec![7u8; 32 * 32];
        assert_eq!(pair.push(&plane, 32, 32), Ok(false));
        assert_eq!(
            pair.push(&plane[1..], 32, 32),
            Err(LumaError::PlaneSize {
                expected: 1024,
                found: 1023
            })
        );
        assert!(matches!(
            pair.push(&plane, 32, 31),
            Err(LumaError::FrameSize { .. })
        ));
        assert_eq!(pair.rejected, 2);
        assert_eq!(pair.push(&plane, 32, 32), Ok(true));
        pair.reset();
        assert_eq!(pair.push(&plane, 32, 32), Ok(false));
    }
}
