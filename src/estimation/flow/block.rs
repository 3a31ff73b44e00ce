//! Block matching on the CPU: the SAD of square blocks on a grid over the
//! whole frame, coarse to fine, with an equiangular sub-pixel refinement.
//!
//! Each block of the current frame is searched for in the previous frame.
//! With one level the search is exhaustive over ±`radius` px. With more,
//! the coarsest level is tiled with blocks searched exhaustively over
//! ±`radius` (once per tile, not per grid block: at 480×480 and 4 levels,
//! 49 tiles for 900 blocks; with an expected motion, see
//! [`FlowEstimator::expect`], over ±`TRACKING_RADIUS` about each tile's
//! expected offset instead), and each grid block starts from its tile's
//! offset, doubled at each finer level and refined there by a cross
//! search (±1 px in x and y, moving while a neighbour is better). At full size the SADs one pixel
//! either side of the best offset give the sub-pixel offset per axis
//! (equiangular fit: SAD is V-shaped about its minimum, and a parabola
//! through it is biased towards whole pixels). `cost` is the best
//! full-size SAD. Blocks flat beside structured ones are then dropped
//! (see [`BlockConfig::min_eigen`]): their match is wherever the search
//! started.

use alloc::vec;
use alloc::vec::Vec;

use super::luma::{sad, Block8, FramePair, Image, LumaError, Pyramid};
use super::{ExpectedMotion, FlowError, FlowEstimator, FlowVector, MotionField, Payload};

/// Settings of [`BlockFlow`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlockConfig {
    /// Block edge, px (at every level).
    pub block: usize,
    /// Grid spacing at full size, px.
    pub step: usize,
    /// Pyramid levels (1 = exhaustive search at full size).
    pub levels: usize,
    /// Search radius at the coarsest level, px of that level.
    pub radius: usize,
    /// Smallest eigenvalue of a block's structure matrix, per pixel,
    /// (gray levels/px)², that keeps its vector however flat the rest of
    /// the frame is (0 keeps every block).
    pub min_eigen: f32,
    /// Share of the blocks, the most structured, kept in any frame however
    /// flat they are.
    pub keep_share: f32,
}

impl Default for BlockConfig {
    /// 8×8 blocks every 16 px, 4 levels, ±4 px at the coarsest: motion up
    /// to ±39 px per frame at full size (more where the cross searches
    /// walk on); blocks kept with an eigenvalue of 64 (gray levels/px)²,
    /// or among the 25 % most structured.
    fn default() -> Self {
        Self {
            block: 8,
            step: 16,
            levels: 4,
            radius: 4,
            min_eigen: 64.0,
            keep_share: 0.25,
        }
    }
}

impl BlockConfig {
    /// An exhaustive search over ±`radius` at full size.
    pub fn exhaustive(radius: usize) -> Self {
        Self {
            levels: 1,
            radius,
            ..Self::default()
        }
    }

    /// Largest motion per frame it can find, px at full size.
    pub fn reach(&self) -> usize {
        (self.radius << (self.levels - 1)) + (1 << (self.levels - 1)) - 1
    }

    fn validate(&self) -> Result<(), LumaError> {
        if !(4..=32).contains(&self.block) {
            return Err(LumaError::Config("block edge outside 4..=32"));
        }
        if !(1..=256).contains(&self.step) {
            return Err(LumaError::Config("grid step outside 1..=256"));
        }
        if !(1..=32).contains(&self.radius) {
            return Err(LumaError::Config("search radius outside 1..=32"));
        }
        if !(self.min_eigen >= 0.0 && self.min_eigen.is_finite()) {
            return Err(LumaError::Config(
                "smallest eigenvalue not a finite value ≥ 0",
            ));
        }
        if !(0.0..=1.0).contains(&self.keep_share) {
            return Err(LumaError::Config("share of blocks kept outside 0..=1"));
        }
        Ok(())
    }
}

/// Block matching as a flow estimator for luma planes.
#[derive(Clone, Debug)]
pub struct BlockFlow {
    config: BlockConfig,
    frames: FramePair,
    /// The coarsest level's tile offsets (allocated once).
    top: Vec<[i32; 2]>,
    /// The motion the next pair is expected to show (see
    /// [`FlowEstimator::expect`]).
    expected: Option<ExpectedMotion>,
    /// Each vector's structure eigenvalue (allocated once).
    eigen: Vec<f32>,
    /// Scratch copy of `eigen` for ranking it (allocated once).
    ranked: Vec<f32>,
}

impl BlockFlow {
    /// An estimator for `width × height` frames (allocates its pyramids).
    pub fn new(width: u32, height: u32, config: BlockConfig) -> Result<Self, FlowError> {
        config.validate().map_err(FlowError::Luma)?;
        let frames = FramePair::new(width, height, config.levels).map_err(FlowError::Luma)?;
        let top = vec![[0; 2]; max_tiles(width, height, &config)];
        let blocks = max_blocks(width, height, &config);
        Ok(Self {
            config,
            frames,
            top,
            expected: None,
            eigen: Vec::with_capacity(blocks),
            ranked: Vec::with_capacity(blocks),
        })
    }

    /// The settings.
    pub fn config(&self) -> &BlockConfig {
        &self.config
    }

    /// Luma planes refused so far (wrong size).
    pub fn rejected(&self) -> u32 {
        self.frames.rejected
    }
}

impl FlowEstimator for BlockFlow {
    fn estimate(&mut self, payload: Payload<'_>, field: &mut MotionField) -> Result<(), FlowError> {
        if self.frames.take("block matching", 0.0, payload, field)? {
            let (cur, prev) = (self.frames.cur(), self.frames.prev());
            match_grid(
                &self.config,
                self.expected,
                cur,
                prev,
                &mut self.top,
                &mut self.eigen,
                field,
            );
            keep_structured(&self.config, &self.eigen, &mut self.ranked, field);
        }
        Ok(())
    }

    fn reset(&mut self) {
        self.frames.reset();
    }

    /// The coarsest level searches each tile within ±1 px of that level
    /// about its expected offset.
    fn expect(&mut self, expected: Option<ExpectedMotion>) {
        self.expected = expected;
    }
}

/// Search radius (px of the coarsest level) about an expected offset:
/// ±8 px at full size with 4 levels, less than the period of a brick
/// row seen from 2 m, so the tiles cannot lock one period off.
const TRACKING_RADIUS: i32 = 1;

/// Grid anchors (block centre, rounded down, at full size) along an edge
/// of `len` px: blocks fully inside, spread evenly.
pub fn anchors(len: usize, block: usize, step: usize) -> impl Iterator<Item = usize> {
    let span = len.saturating_sub(block);
    let count = span / step + 1;
    let first = (span - (count - 1) * step) / 2;
    (0..count).map(move |i| first + i * step + block / 2)
}

/// Matches every grid block of `cur` in `prev`, appending to `field` and
/// each vector's structure eigenvalue to `eigen` (cleared first). With
/// more than one level, the coarsest is searched once per block of a grid
/// tiling that level (`top`: one offset per tile), and each grid block
/// starts from the offset of the tile holding it.
fn match_grid(
    config: &BlockConfig,
    expected: Option<ExpectedMotion>,
    cur: &Pyramid,
    prev: &Pyramid,
    top: &mut [[i32; 2]],
    eigen: &mut Vec<f32>,
    field: &mut MotionField,
) {
    eigen.clear();
    let b = config.block;
    let levels = config.levels;
    let tiles = if levels > 1 {
        search_tiles(
            config,
            expected,
            cur.level(levels - 1),
            prev.level(levels - 1),
            top,
        )
    } else {
        0
    };
    let full = cur.level(0);
    for ay in anchors(full.height, b, config.step) {
        for ax in anchors(full.width, b, config.step) {
            let start = if levels > 1 {
                let Some(t) = tile_of(cur.level(levels - 1), [ax, ay], levels - 1, b) else {
                    continue;
                };
                if t >= tiles {
                    continue;
                }
                Some(top[t])
            } else {
                None
            };
            let Some((offset, cost)) = match_block(config, cur, prev, [ax, ay], start) else {
                continue;
            };
            let centre = [
                (ax - b / 2) as f32 + (b as f32 - 1.0) * 0.5,
                (ay - b / 2) as f32 + (b as f32 - 1.0) * 0.5,
            ];
            let v = FlowVector {
                cur: centre,
                prev: [centre[0] + offset[0], centre[1] + offset[1]],
                cost,
            };
            if eigen.len() == eigen.capacity() || field.vectors.push(v).is_err() {
                return;
            }
            eigen.push(structure_eigen(full, [ax, ay], b));
        }
    }
}

/// Drops the vectors of `field` (one per entry of `eigen`) whose block is
/// flatter than [`BlockConfig::min_eigen`], unless it is among the
/// [`BlockConfig::keep_share`] most structured of the frame, or the frame
/// is evenly textured ([`EVEN_CONTRAST`]). A flat block beside structured
/// ones (a brick face) matches wherever its search started, so its vector
/// reads the coarse levels' whole-pixel motion rather than its own: at
/// 1 px per frame, mostly none. `ranked` is scratch of `eigen`'s capacity.
fn keep_structured(
    config: &BlockConfig,
    eigen: &[f32],
    ranked: &mut Vec<f32>,
    field: &mut MotionField,
) {
    let n = eigen.len().min(field.vectors.len());
    if n == 0 || config.min_eigen <= 0.0 {
        return;
    }
    ranked.clear();
    ranked.extend_from_slice(&eigen[..n]);
    let kept = libm::ceilf(config.keep_share * n as f32) as usize;
    let floor = match kept.min(n) {
        0 => config.min_eigen,
        k => {
            let (_, kth, _) = ranked.select_nth_unstable_by(n - k, f32::total_cmp);
            config.min_eigen.min(*kth)
        }
    };
    let (_, flattest, _) = ranked.select_nth_unstable_by(n / 10, f32::total_cmp);
    if floor < EVEN_CONTRAST * *flattest {
        return;
    }
    let mut write = 0;
    for (read, &e) in eigen.iter().enumerate().take(n) {
        if e >= floor {
            field.vectors[write] = field.vectors[read];
            write += 1;
        }
    }
    field.vectors.truncate(write);
}

/// Smallest eigenvalue of the structure matrix (sums of products of the
/// central-difference gradients) of the block under a full-size anchor,
/// per pixel, (gray levels/px)²; 0 where the block touches the edge.
fn structure_eigen(image: &Image, anchor: [usize; 2], b: usize) -> f32 {
    let Some(t) = corner(image, anchor, 0, b) else {
        return 0.0;
    };
    if t[0] == 0 || t[1] == 0 || t[0] + b + 1 > image.width || t[1] + b + 1 > image.height {
        return 0.0;
    }
    let (mut xx, mut xy, mut yy) = (0i32, 0i32, 0i32);
    for y in t[1]..t[1] + b {
        let left = &image.row(t[0] - 1, y)[..b];
        let right = &image.row(t[0] + 1, y)[..b];
        let up = &image.row(t[0], y - 1)[..b];
        let down = &image.row(t[0], y + 1)[..b];
        for (((&l, &r), &u), &d) in left.iter().zip(right).zip(up).zip(down) {
            let gx = i32::from(r) - i32::from(l);
            let gy = i32::from(d) - i32::from(u);
            xx += gx * gx;
            xy += gx * gy;
            yy += gy * gy;
        }
    }
    let (a, c, h) = (xx as f32, yy as f32, xy as f32);
    let root = libm::sqrtf(0.25 * (a - c) * (a - c) + h * h);
    // Central differences are twice the gradient.
    (0.5 * (a + c) - root) / (4 * b * b) as f32
}

/// Tiles of `b × b` covering a level, row-major: (columns, rows).
fn tile_grid(image: &Image, b: usize) -> (usize, usize) {
    (image.width / b, image.height / b)
}

/// The tile holding a full-size anchor at `level`.
fn tile_of(image: &Image, anchor: [usize; 2], level: usize, b: usize) -> Option<usize> {
    let (cols, rows) = tile_grid(image, b);
    if cols == 0 || rows == 0 {
        return None;
    }
    let col = ((anchor[0] >> level) / b).min(cols - 1);
    let row = ((anchor[1] >> level) / b).min(rows - 1);
    Some(row * cols + col)
}

/// Searches every tile of the coarsest level: over ±`radius` about zero,
/// or with an `expected` motion over ±[`TRACKING_RADIUS`] about the tile's
/// expected offset. The number of tiles written into `top` (a tile whose
/// search fails keeps the centre of its search).
fn search_tiles(
    config: &BlockConfig,
    expected: Option<ExpectedMotion>,
    cur: &Image,
    prev: &Image,
    top: &mut [[i32; 2]],
) -> usize {
    let b = config.block;
    let shift = config.levels - 1;
    let scale = (1u32 << shift) as f32;
    let (cols, rows) = tile_grid(cur, b);
    let n = (cols * rows).min(top.len());
    for (i, slot) in top.iter_mut().enumerate().take(n) {
        let t = [(i % cols) * b, (i / cols) * b];
        let tpl = Template::new(cur, t, b);
        let (centre, radius) = match expected {
            Some(e) => {
                let middle = t.map(|v| (v << shift) as f32 + 0.5 * b as f32 * scale);
                let o = e.offset_at(middle);
                (
                    o.map(|v| libm::roundf(v / scale) as i32),
                    TRACKING_RADIUS.min(config.radius as i32),
                )
            }
            None => ([0, 0], config.radius as i32),
        };
        *slot = search(&tpl, prev, centre, radius).map_or(centre, |(o, _)| o);
    }
    n
}

/// A frame whose blocks to keep are less than this many times as
/// structured as its flattest tenth is evenly textured (weak texture,
/// noise, blur): none of its blocks is flat beside the others, the coarse
/// levels carry them all, and all are kept.
const EVEN_CONTRAST: f32 = 3.0;

/// Grid blocks of a frame.
fn max_blocks(width: u32, height: u32, config: &BlockConfig) -> usize {
    let (b, step) = (config.block, config.step);
    anchors(width as usize, b, step).count() * anchors(height as usize, b, step).count()
}

/// Most tiles of the coarsest level a frame can have.
fn max_tiles(width: u32, height: u32, config: &BlockConfig) -> usize {
    let shift = config.levels - 1;
    ((width as usize >> shift) / config.block) * ((height as usize >> shift) / config.block)
}

/// The block's top-left corner at a level: under the anchor, moved inside
/// the image where a coarse level is too small for it.
fn corner(image: &Image, anchor: [usize; 2], level: usize, b: usize) -> Option<[usize; 2]> {
    if image.width < b || image.height < b {
        return None;
    }
    let x = (anchor[0] >> level).saturating_sub(b / 2);
    let y = (anchor[1] >> level).saturating_sub(b / 2);
    Some([x.min(image.width - b), y.min(image.height - b)])
}

/// The block being matched: its corner in the current frame's level and,
/// for 8×8 blocks, its pixels packed once for all the offsets tried.
#[derive(Clone, Copy, Debug)]
struct Template<'a> {
    cur: &'a Image,
    t: [usize; 2],
    b: usize,
    packed: Option<Block8>,
}

impl<'a> Template<'a> {
    fn new(cur: &'a Image, t: [usize; 2], b: usize) -> Self {
        let packed = (b == 8).then(|| Block8::load(cur, t[0], t[1])).flatten();
        Self { cur, t, b, packed }
    }

    /// SAD of the template against `prev` at `t + o`; `None` outside.
    #[inline]
    fn sad_at(&self, prev: &Image, o: [i32; 2]) -> Option<u32> {
        let (t, b) = (self.t, self.b);
        let x = t[0] as i64 + i64::from(o[0]);
        let y = t[1] as i64 + i64::from(o[1]);
        if x < 0 || y < 0 || x as usize + b > prev.width || y as usize + b > prev.height {
            return None;
        }
        let (x, y) = (x as usize, y as usize);
        match &self.packed {
            Some(block) => block.sad(prev, x, y),
            None => Some(sad(self.cur, t[0], t[1], prev, x, y, b)),
        }
    }
}

/// The best offset within ±`r` of `centre` (the centre wins ties, then
/// raster order).
fn search(tpl: &Template<'_>, prev: &Image, centre: [i32; 2], r: i32) -> Option<([i32; 2], u32)> {
    // Ties (flat blocks, periodic texture) go to the offset nearest the
    // predicted one, the centre itself first.
    let mut best: Option<([i32; 2], u32, i32)> = None;
    for dy in -r..=r {
        for dx in -r..=r {
            let o = [centre[0] + dx, centre[1] + dy];
            let distance = dx * dx + dy * dy;
            if let Some(s) = tpl.sad_at(prev, o) {
                if best.is_none_or(|(_, bs, bd)| s < bs || (s == bs && distance < bd)) {
                    best = Some((o, s, distance));
                }
            }
        }
    }
    best.map(|(o, s, _)| (o, s))
}

/// The SADs one pixel left, right, up and down of an offset.
type Cross = [Option<u32>; 4];

/// The four steps of the cross, in [`Cross`] order.
const STEPS: [[i32; 2]; 4] = [[-1, 0], [1, 0], [0, -1], [0, 1]];

/// The cross about `at`; `known` is the arm (index, SAD) already
/// measured (the offset the search just came from).
fn cross_of(tpl: &Template<'_>, prev: &Image, at: [i32; 2], known: Option<(usize, u32)>) -> Cross {
    core::array::from_fn(|k| match known {
        Some((arm, s)) if arm == k => Some(s),
        _ => tpl.sad_at(prev, [at[0] + STEPS[k][0], at[1] + STEPS[k][1]]),
    })
}

/// Cross search from `start`: the SADs at ±1 in x and y; moves to the
/// best of them while one is lower than the centre (at most 8 moves).
/// The final offset, its SAD and its cross.
fn descend(tpl: &Template<'_>, prev: &Image, start: [i32; 2]) -> Option<([i32; 2], u32, Cross)> {
    let mut at = start;
    let mut best = tpl.sad_at(prev, at)?;
    let mut known = None;
    for _ in 0..8 {
        let cross = cross_of(tpl, prev, at, known);
        let mut next: Option<(usize, u32)> = None;
        for (k, s) in cross.iter().enumerate() {
            if let Some(s) = *s {
                if s < best && next.is_none_or(|(_, n)| s < n) {
                    next = Some((k, s));
                }
            }
        }
        let Some((k, s)) = next else {
            return Some((at, best, cross));
        };
        // The arm back (left ↔ right, up ↔ down) is the offset just left.
        known = Some((k ^ 1, best));
        (at, best) = ([at[0] + STEPS[k][0], at[1] + STEPS[k][1]], s);
    }
    Some((at, best, cross_of(tpl, prev, at, known)))
}

/// Offset (sub-pixel, full size) and SAD of one block: from the tile's
/// offset `start` at the coarsest level (exhaustive ±`radius` at full size
/// without one), down the finer levels by cross search.
fn match_block(
    config: &BlockConfig,
    cur: &Pyramid,
    prev: &Pyramid,
    anchor: [usize; 2],
    start: Option<[i32; 2]>,
) -> Option<([f32; 2], u32)> {
    let b = config.block;
    let (offset, best, cross) = match start {
        None => {
            let (c, p) = (cur.level(0), prev.level(0));
            let tpl = Template::new(c, corner(c, anchor, 0, b)?, b);
            let (o, s) = search(&tpl, p, [0, 0], config.radius as i32)?;
            (o, s, cross_of(&tpl, p, o, None))
        }
        Some(top) => {
            let mut offset = top;
            let mut last = None;
            for level in (0..config.levels - 1).rev() {
                offset = [offset[0] * 2, offset[1] * 2];
                let (c, p) = (cur.level(level), prev.level(level));
                let tpl = Template::new(c, corner(c, anchor, level, b)?, b);
                let (o, s, cross) = descend(&tpl, p, offset)?;
                offset = o;
                last = Some((s, cross));
            }
            let (s, cross) = last?;
            (offset, s, cross)
        }
    };
    let sub = |lo: Option<u32>, hi: Option<u32>| match (lo, hi) {
        (Some(l), Some(h)) => vee_minimum(l, best, h),
        _ => 0.0,
    };
    let (sx, sy) = (sub(cross[0], cross[1]), sub(cross[2], cross[3]));
    Some(([offset[0] as f32 + sx, offset[1] as f32 + sy], best))
}

/// Sub-pixel position of the minimum of a V-shaped cost (SAD) sampled at
/// −1 (`l`), 0 (`m`) and 1 (`h`): the crossing of two lines of equal and
/// opposite slope through the samples (equiangular fit), within ±0.5; 0
/// when `m` is not the lowest.
pub fn vee_minimum(l: u32, m: u32, h: u32) -> f32 {
    if m > l || m > h {
        return 0.0;
    }
    let rise = l.max(h) - m;
    if rise == 0 {
        return 0.0;
    }
    (0.5 * (l as f32 - h as f32) / rise as f32).clamp(-0.5, 0.5)
}

#[cfg(test)]
mod tests {
    use super::super::testing::{
        error_stats, field_of_pair, pair_of, shifted_pair, texture, without_and_with_expectation,
        Motion,
    };
    use super::*;

    fn run(config: BlockConfig, motion: Motion) -> MotionField {
        let (w, h) = (480, 384);
        let (prev, cur) = shifted_pair(w, h, motion);
        let mut flow = BlockFlow::new(w as u32, h as u32, config).unwrap();
        field_of_pair(&mut flow, &prev, &cur, w, h)
    }

    /// Median error below `median` px, at least `share` within 0.3 px.
    fn check(config: BlockConfig, motion: Motion, median: f64, share: f64) {
        let field = run(config, motion);
        // Blocks whose match lies outside the frame may be dropped.
        let n = field.vectors.len();
        assert!(n * 4 >= 30 * 24 * 3, "{motion:?}: {n} vectors");
        let (m, within) = error_stats(&field, motion, 0.3);
        assert!(
            m < median && within >= share,
            "{motion:?}: median {m} px, {within} within 0.3 px"
        );
    }

    #[test]
    fn ties_go_to_the_offset_nearest_the_prediction() {
        // Vertical stripes with a period of 6 px, moved 1 px right: +1,
        // -5 and +7 match equally well.
        let (w, h) = (64, 32);
        let stripes = |shift: usize| Image {
            width: w,
            height: h,
            data: (0..w * h)
                .map(|i| if (i % w + 6 - shift) % 6 < 3 { 40 } else { 200 })
                .collect(),
        };
        let (prev, cur) = (stripes(0), stripes(1));
        let tpl = Template::new(&cur, [24, 12], 8);
        let (offset, sad) = search(&tpl, &prev, [0, 0], 7).unwrap();
        assert_eq!((offset, sad), ([-1, 0], 0));
        // Predicted near another of them, the search keeps to it.
        let (offset, _) = search(&tpl, &prev, [4, 0], 7).unwrap();
        assert_eq!(offset, [5, 0]);
    }

    #[test]
    fn sub_pixel_shifts_are_found_by_exhaustive_search() {
        for shift in [[0.0, 0.0], [1.3, -2.6], [-3.5, 0.25]] {
            check(BlockConfig::exhaustive(4), Motion::shift(shift), 0.15, 0.8);
        }
    }

    #[test]
    fn coarse_to_fine_finds_fast_motion_and_rotation() {
        let config = BlockConfig::default();
        assert_eq!(config.reach(), 39);
        // Blocks within 17 px of the border have their match outside.
        check(config, Motion::shift([17.4, -11.8]), 0.2, 0.65);
        check(config, Motion::rotation(0.03, [2.0, 1.0]), 0.12, 0.8);
        check(config, Motion::shift([0.4, 0.7]), 0.15, 0.9);
        // Beyond an exhaustive ±4 search.
        let motion = Motion::shift([17.4, -11.8]);
        let (m, _) = error_stats(&run(BlockConfig::exhaustive(4), motion), motion, 0.3);
        assert!(m > 3.0, "{m}");
    }

    #[test]
    fn an_expected_motion_centres_the_coarse_search_on_each_tile() {
        // Beyond the 39-px reach from zero, and turning; expected 5 px off
        // (the last frame's motion).
        let motion = Motion::rotation(0.04, [46.0, -31.0]);
        let mut flow = BlockFlow::new(480, 384, BlockConfig::default()).unwrap();
        let [(blind, _), (m, within)] =
            without_and_with_expectation(&mut flow, motion, (480, 384), [3.0, -4.0], 0.3);
        assert!(blind > 3.0, "found from zero: median error {blind} px");
        assert!(
            m < 0.2 && within > 0.6,
            "median {m} px, {within} within 0.3 px"
        );
    }

    #[test]
    fn flat_blocks_beside_structured_ones_are_dropped() {
        // Textured patches 32 px wide on a flat floor, 64 px apart, their
        // edges blurred (a smooth window).
        let patches = |x: f64, y: f64| {
            let window = |v: f64| {
                let u = v.rem_euclid(64.0) / 32.0;
                if u < 1.0 {
                    libm::sin(core::f64::consts::PI * u).powi(2)
                } else {
                    0.0
                }
            };
            128.0 + (texture(x, y) - 128.0) * window(x) * window(y)
        };
        let motion = Motion::shift([0.8, -0.6]);
        let (w, h) = (480, 384);
        let (prev, cur) = pair_of(w, h, motion, patches);
        let median = |config: BlockConfig| {
            let mut flow = BlockFlow::new(w as u32, h as u32, config).unwrap();
            let field = field_of_pair(&mut flow, &prev, &cur, w, h);
            (error_stats(&field, motion, 0.3).0, field.vectors.len())
        };
        let every_block = BlockConfig {
            min_eigen: 0.0,
            ..BlockConfig::default()
        };
        let (all, n_all) = median(every_block);
        let (kept, n_kept) = median(BlockConfig::default());
        // Every flat block reads the coarse levels' whole-pixel motion: none.
        assert!(all > 0.5, "every block: median error {all} px");
        assert!(
            kept < 0.2 && n_kept * 8 > n_all,
            "{n_kept} kept: median error {kept} px"
        );
    }

    #[test]
    fn an_evenly_textured_frame_keeps_its_flat_blocks() {
        let mut field = MotionField::new(64, 64);
        let v = FlowVector {
            cur: [0.0; 2],
            prev: [0.0; 2],
            cost: 0,
        };
        let even: Vec<f32> = (0..100).map(|i| 10.0 + 0.1 * i as f32).collect();
        let mut uneven = even.clone();
        uneven[60..].iter_mut().for_each(|e| *e = 100.0);
        let config = BlockConfig::default();
        let mut ranked = Vec::with_capacity(100);
        for (eigen, kept) in [(&even, 100), (&uneven, 40)] {
            field.vectors.clear();
            (0..100).for_each(|_| field.vectors.push(v).unwrap());
            keep_structured(&config, eigen, &mut ranked, &mut field);
            assert_eq!(field.vectors.len(), kept);
        }
    }

    #[test]
    fn the_first_frame_gives_an_empty_field_and_other_payloads_are_refused() {
        let mut flow = BlockFlow::new(64, 64, BlockConfig::exhaustive(2)).unwrap();
        let mut field = MotionField::new(0, 0);
        let plane = [9u8; 64 * 64];
        let luma = Payload::Luma {
            pixels: &plane,
            width: 64,
            height: 64,
        };
        flow.estimate(luma, &mut field).unwrap();
        assert!(field.vectors.is_empty());
        assert_eq!((field.width, field.height), (64, 64));
        let e = flow.estimate(Payload::H264(&[]), &mut field).unwrap_err();
        assert!(matches!(e, FlowError::Unsupported { .. }), "{e:?}");
        let short = Payload::Luma {
            pixels: &plane[..100],
            width: 64,
            height: 64,
        };
        assert!(flow.estimate(short, &mut field).is_err());
        assert_eq!(flow.rejected(), 1);
        flow.estimate(luma, &mut field).unwrap();
        assert!(field.vectors.iter().all(|v| v.cur == v.prev), "flat, still");
    }

    #[test]
    fn settings_out_of_range_are_refused() {
        for config in [
            BlockConfig {
                block: 2,
                ..BlockConfig::default()
            },
            BlockConfig {
                radius: 0,
                ..BlockConfig::default()
            },
            BlockConfig {
                levels: 7,
                ..BlockConfig::default()
            },
        ] {
            assert!(BlockFlow::new(640, 480, config).is_err(), "{config:?}");
        }
    }

    #[test]
    fn packed_and_generic_templates_give_the_same_sads() {
        let (w, h) = (96, 64);
        let (prev, cur) = shifted_pair(w, h, Motion::shift([1.3, -0.7]));
        let image = |pixels: Vec<u8>| Image {
            width: w,
            height: h,
            data: pixels,
        };
        let (prev, cur) = (image(prev), image(cur));
        for t in [[0, 0], [40, 30], [w - 8, h - 8]] {
            let packed = Template::new(&cur, t, 8);
            assert!(packed.packed.is_some());
            let generic = Template {
                packed: None,
                ..packed
            };
            for dy in -10..=10 {
                for dx in -10..=10 {
                    let o = [dx, dy];
                    assert_eq!(
                        packed.sad_at(&prev, o),
                        generic.sad_at(&prev, o),
                        "{t:?} {o:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn vee_minimum_is_exact_for_vees() {
        // s(x) = 100 |x − 0.3| + 1000 at −1, 0, 1.
        let s = |x: f32| (100.0 * (x - 0.3).abs() + 1000.0) as u32;
        let m = vee_minimum(s(-1.0), s(0.0), s(1.0));
        assert!((m - 0.3).abs() < 0.01, "{m}");
        assert_eq!(vee_minimum(5, 5, 5), 0.0);
        assert_eq!(vee_minimum(5, 6, 9), 0.0, "not a minimum");
    }
}
