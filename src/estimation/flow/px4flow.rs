//! PX4Flow's block-matching algorithm (the PX4Flow firmware's `flow.c`),
//! written from its description as the baseline the CPU estimators are
//! measured against.
//!
//! On an N×N grid of 8×8 tiles of the *previous* frame (N = 5 on the
//! PX4Flow, spaced as the firmware spaces them): tiles with too little
//! texture (the sum of absolute row and column differences of their
//! central 4×4) are skipped; the others are searched exhaustively over
//! ±`search` px in the current frame (SAD), kept if the best SAD is below
//! `value_threshold`, then refined to half a pixel among the 8 neighbours
//! (pixels averaged with truncation, as the firmware's `UHADD8`). The
//! half-pixel offsets vote in per-axis histograms; the flow is the
//! weighted mean of the 5 bins around each peak. Quality is the share of
//! tiles kept (0–255), 0 with 10 tiles or fewer.
//!
//! One difference from the firmware: it files each vote under the
//! sub-pixel direction of an unrelated tile (`subdirs[i]`, `i` being the
//! tile's x coordinate); here each tile votes with its own.

use super::luma::{Block8, FramePair, Image, LumaError};
use super::{FlowError, FlowEstimator, FlowVector, MotionField, Payload};

/// Tile edge, px.
pub const TILE: usize = 8;

/// Settings of [`Px4Flow`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Px4FlowConfig {
    /// Tiles per axis.
    pub blocks: usize,
    /// Search radius, px.
    pub search: usize,
    /// Least texture of a tile (`BFLOW_F_THLD`).
    pub feature_threshold: u32,
    /// Largest SAD of a match (`BFLOW_V_THLD`).
    pub value_threshold: u32,
}

impl Default for Px4FlowConfig {
    /// The PX4Flow's: 5×5 tiles, ±4 px, thresholds 30 and 5000.
    fn default() -> Self {
        Self {
            blocks: 5,
            search: 4,
            feature_threshold: 30,
            value_threshold: 5000,
        }
    }
}

/// The global flow of one frame pair.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Px4Result {
    /// Image motion from the previous to the current frame, px (0 when
    /// quality is 0).
    pub flow: [f32; 2],
    /// 0–255.
    pub quality: u8,
}

/// PX4Flow's algorithm as a flow estimator: the field holds the accepted
/// tiles' half-pixel vectors, [`Px4Flow::last`] the histogram vote.
#[derive(Clone, Debug)]
pub struct Px4Flow {
    config: Px4FlowConfig,
    frames: FramePair,
    /// The last frame pair's result; `None` before the second frame.
    pub last: Option<Px4Result>,
}

impl Px4Flow {
    /// An estimator for `width × height` frames.
    pub fn new(width: u32, height: u32, config: Px4FlowConfig) -> Result<Self, FlowError> {
        let margin = 2 * (config.search + 1) + TILE;
        if !(1..=64).contains(&config.blocks) || !(1..=32).contains(&config.search) {
            return Err(FlowError::Luma(LumaError::Config(
                "PX4Flow blocks outside 1..=64 or search outside 1..=32",
            )));
        }
        if (width as usize) < margin + config.blocks || (height as usize) < margin + config.blocks {
            return Err(FlowError::Luma(LumaError::Unsupported { width, height }));
        }
        let frames = FramePair::new(width, height, 1).map_err(FlowError::Luma)?;
        Ok(Self {
            config,
            frames,
            last: None,
        })
    }
}

impl FlowEstimator for Px4Flow {
    fn estimate(&mut self, payload: Payload<'_>, field: &mut MotionField) -> Result<(), FlowError> {
        if self.frames.take("PX4Flow", 0.5, payload, field)? {
            let prev = self.frames.prev().level(0);
            let cur = self.frames.cur().level(0);
            self.last = Some(compute_flow(&self.config, prev, cur, field));
        }
        Ok(())
    }

    fn reset(&mut self) {
        self.frames.reset();
    }
}

/// Tile corners along an edge of `len` px, spaced as the firmware does.
fn tile_corners(len: usize, config: &Px4FlowConfig) -> impl Iterator<Item = usize> {
    let lo = config.search + 1;
    let hi = len - (config.search + 1) - TILE;
    let step = (hi - lo) / config.blocks + 1;
    (lo..hi).step_by(step)
}

/// Texture of the tile at (x, y): absolute differences of neighbouring
/// rows and columns of its central 4×4.
fn texture(image: &Image, x: usize, y: usize) -> u32 {
    let px = |c: usize, r: usize| i32::from(image.data[(y + 2 + r) * image.width + x + 2 + c]);
    let mut acc = 0u32;
    for a in 0..3 {
        for b in 0..4 {
            acc += (px(b, a) - px(b, a + 1)).unsigned_abs();
            acc += (px(a, b) - px(a + 1, b)).unsigned_abs();
        }
    }
    acc
}

/// Half-pixel neighbours, firmware order: +x, +x+y, +y, −x+y, −x, −x−y,
/// −y, +x−y (in half pixels).
const HALF: [[i32; 2]; 8] = [
    [1, 0],
    [1, 1],
    [0, 1],
    [-1, 1],
    [-1, 0],
    [-1, -1],
    [0, -1],
    [1, -1],
];

/// The pixel of `image` half a pixel away from (x, y) in direction `d`
/// (integer averages truncated, diagonals averaged twice).
fn half_pixel(image: &Image, x: usize, y: usize, d: [i32; 2]) -> u32 {
    let at = |dx: i32, dy: i32| {
        let xx = (x as i32 + dx) as usize;
        let yy = (y as i32 + dy) as usize;
        u32::from(image.data[yy * image.width + xx])
    };
    let avg = |a: u32, b: u32| (a + b) >> 1;
    let centre = at(0, 0);
    match d {
        [dx, 0] => avg(centre, at(dx, 0)),
        [0, dy] => avg(centre, at(0, dy)),
        [dx, dy] => {
            // Two horizontal half-pels, one on this row and one on the
            // row towards dy, averaged.
            avg(avg(centre, at(dx, 0)), avg(at(0, dy), at(dx, dy)))
        }
    }
}

/// SADs of the tile of `prev` at (x, y) against `cur` half a pixel around
/// (x + o.x, y + o.y), in the 8 directions.
fn subpixel_sads(prev: &Image, cur: &Image, x: usize, y: usize, o: [i32; 2]) -> [u32; 8] {
    let mut acc = [0u32; 8];
    let (cx, cy) = ((x as i32 + o[0]) as usize, (y as i32 + o[1]) as usize);
    for r in 0..TILE {
        for c in 0..TILE {
            let p = u32::from(prev.data[(y + r) * prev.width + x + c]);
            for (k, d) in HALF.iter().enumerate() {
                acc[k] += p.abs_diff(half_pixel(cur, cx + c, cy + r, *d));
            }
        }
    }
    acc
}

/// Exhaustive full-pixel search of one tile: best offset and SAD.
fn search(prev: &Image, cur: &Image, x: usize, y: usize, radius: usize) -> ([i32; 2], u32) {
    let r = radius as i32;
    let mut best = ([0, 0], u32::MAX);
    // The same packed SAD as the block matcher's (the tile stays inside).
    let Some(tile) = Block8::load(prev, x, y) else {
        return best;
    };
    for dy in -r..=r {
        for dx in -r..=r {
            let (cx, cy) = ((x as i32 + dx) as usize, (y as i32 + dy) as usize);
            let s = tile.sad(cur, cx, cy).unwrap_or(u32::MAX);
            if s < best.1 {
                best = ([dx, dy], s);
            }
        }
    }
    best
}

/// Histogram of half-pixel votes per axis (at most 2·(2·64+1)+1 bins).
struct Histogram {
    bins: [[u16; 2 * 65 + 1]; 2],
    len: usize,
    centre: i32,
}

impl Histogram {
    fn new(search: usize) -> Self {
        let width = 2 * search + 1;
        Self {
            bins: [[0; 2 * 65 + 1]; 2],
            len: 2 * width + 1,
            centre: width as i32,
        }
    }

    fn vote(&mut self, axis: usize, half_pixels: i32) {
        self.bins[axis][(self.centre + half_pixels) as usize] += 1;
    }

    /// The weighted mean of the bins within 2 of the peak, px.
    fn peak(&self, axis: usize) -> f32 {
        let bins = &self.bins[axis][..self.len];
        let mut peak = 0;
        for (i, &b) in bins.iter().enumerate() {
            if b > bins[peak] {
                peak = i;
            }
        }
        let lo = peak.saturating_sub(2);
        let hi = (peak + 2).min(self.len - 1);
        let (mut value, mut weight) = (0.0f32, 0.0f32);
        for (h, &b) in bins.iter().enumerate().take(hi + 1).skip(lo) {
            value += (h as f32) * f32::from(b);
            weight += f32::from(b);
        }
        (value / weight - self.centre as f32) / 2.0
    }
}

/// The firmware's `compute_flow` on one frame pair.
fn compute_flow(
    config: &Px4FlowConfig,
    prev: &Image,
    cur: &Image,
    field: &mut MotionField,
) -> Px4Result {
    let mut hist = Histogram::new(config.search);
    let mut count = 0usize;
    for y in tile_corners(prev.height, config) {
        for x in tile_corners(prev.width, config) {
            if texture(prev, x, y) < config.feature_threshold {
                continue;
            }
            let (o, dist) = search(prev, cur, x, y, config.search);
            if dist >= config.value_threshold {
                continue;
            }
            let subs = subpixel_sads(prev, cur, x, y, o);
            let mut half = [0, 0];
            let mut min = dist;
            for (k, &s) in subs.iter().enumerate() {
                if s < min {
                    (min, half) = (s, HALF[k]);
                }
            }
            hist.vote(0, 2 * o[0] + half[0]);
            hist.vote(1, 2 * o[1] + half[1]);
            count += 1;
            let centre = [x as f32 + 3.5, y as f32 + 3.5];
            let v = FlowVector {
                cur: [
                    centre[0] + o[0] as f32 + 0.5 * half[0] as f32,
                    centre[1] + o[1] as f32 + 0.5 * half[1] as f32,
                ],
                prev: centre,
                cost: min,
            };
            // The grid is at most 64×64 tiles: within MAX_VECTORS.
            let _ = field.vectors.push(v);
        }
    }
    if count <= 10 {
        return Px4Result::default();
    }
    let quality = (count * 255 / (config.blocks * config.blocks)).min(255) as u8;
    Px4Result {
        flow: [hist.peak(0), hist.peak(1)],
        quality,
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::{field_of_pair, shifted_pair, Motion};
    use super::*;

    fn run(shift: [f64; 2], config: Px4FlowConfig) -> (Px4Result, MotionField) {
        let (w, h) = (128, 128);
        let (prev, cur) = shifted_pair(w, h, Motion::shift(shift));
        let mut flow = Px4Flow::new(w as u32, h as u32, config).unwrap();
        let field = field_of_pair(&mut flow, &prev, &cur, w, h);
        (flow.last.unwrap(), field)
    }

    #[test]
    fn half_pixel_shifts_are_voted_out() {
        // prev = cur shifted: the flow prev → cur is minus the shift.
        for (shift, flow) in [([1.5, -2.0], [-1.5, 2.0]), ([-3.0, 0.5], [3.0, -0.5])] {
            let (result, field) = run(shift, Px4FlowConfig::default());
            assert_eq!(result.quality, 255, "{shift:?}");
            let off = (result.flow[0] - flow[0])
                .abs()
                .max((result.flow[1] - flow[1]).abs());
            assert!(off <= 0.25, "{shift:?}: {:?}", result.flow);
            assert_eq!(field.vectors.len(), 25);
        }
    }

    #[test]
    fn the_firmware_grid_and_few_tiles_give_no_flow() {
        let corners: heapless::Vec<usize, 8> =
            tile_corners(64, &Px4FlowConfig::default()).collect();
        assert_eq!(corners.as_slice(), [5, 15, 25, 35, 45]);
        let config = Px4FlowConfig {
            blocks: 3,
            ..Px4FlowConfig::default()
        };
        let (result, _) = run([1.0, 1.0], config);
        assert_eq!(result, Px4Result::default(), "9 tiles ≤ 10");
    }
}
