//! Block matching on the CPU: the SAD of square blocks on a grid over the
//! whole frame, coarse to fine, with a parabolic sub-pixel refinement.
//!
//! Each block of the current frame is searched for in the previous frame:
//! over ±`radius` px at the coarsest pyramid level, then ±1 px around the
//! doubled offset at each finer level (with one level this is an
//! exhaustive search over ±`radius`). At full size the SADs one pixel
//! either side of the best offset give the sub-pixel offset per axis
//! (equiangular fit: SAD is V-shaped about its minimum, and a parabola
//! through it is biased towards whole pixels). `cost` is the best
//! full-size SAD.

use super::luma::{sad, FramePair, Image, LumaError, Pyramid};
use super::{FlowError, FlowEstimator, FlowVector, MotionField, Payload};

/// Settings of [`BlockFlow`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockConfig {
    /// Block edge, px (at every level).
    pub block: usize,
    /// Grid spacing at full size, px.
    pub step: usize,
    /// Pyramid levels (1 = exhaustive search at full size).
    pub levels: usize,
    /// Search radius at the coarsest level, px of that level.
    pub radius: usize,
}

impl Default for BlockConfig {
    /// 8×8 blocks every 16 px, 4 levels, ±4 px at the coarsest: motion up
    /// to ±39 px per frame at full size.
    fn default() -> Self {
        Self {
            block: 8,
            step: 16,
            levels: 4,
            radius: 4,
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
        Ok(())
    }
}

/// Block matching as a flow estimator for luma planes.
#[derive(Clone, Debug)]
pub struct BlockFlow {
    config: BlockConfig,
    frames: FramePair,
}

impl BlockFlow {
    /// An estimator for `width × height` frames (allocates its pyramids).
    pub fn new(width: u32, height: u32, config: BlockConfig) -> Result<Self, FlowError> {
        config.validate().map_err(FlowError::Luma)?;
        let frames = FramePair::new(width, height, config.levels).map_err(FlowError::Luma)?;
        Ok(Self { config, frames })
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
        field.clear();
        let Payload::Luma {
            pixels,
            width,
            height,
        } = payload
        else {
            return Err(FlowError::Unsupported {
                estimator: "block matching",
                payload: payload.kind(),
            });
        };
        (field.width, field.height) = (width, height);
        if self
            .frames
            .push(pixels, width, height)
            .map_err(FlowError::Luma)?
        {
            match_grid(&self.config, self.frames.cur(), self.frames.prev(), field);
        }
        Ok(())
    }

    fn reset(&mut self) {
        self.frames.reset();
    }
}

/// Grid anchors (block centre, rounded down, at full size) along an edge
/// of `len` px: blocks fully inside, spread evenly.
pub fn anchors(len: usize, block: usize, step: usize) -> impl Iterator<Item = usize> {
    let span = len.saturating_sub(block);
    let count = span / step + 1;
    let first = (span - (count - 1) * step) / 2;
    (0..count).map(move |i| first + i * step + block / 2)
}

/// Matches every grid block of `cur` in `prev`, appending to `field`.
fn match_grid(config: &BlockConfig, cur: &Pyramid, prev: &Pyramid, field: &mut MotionField) {
    let full = cur.level(0);
    let b = config.block;
    for ay in anchors(full.height, b, config.step) {
        for ax in anchors(full.width, b, config.step) {
            let Some((offset, cost)) = match_block(config, cur, prev, [ax, ay]) else {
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
            if field.vectors.push(v).is_err() {
                return;
            }
        }
    }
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

/// SAD of the template at `t` against `prev` at `t + o`; `None` outside.
fn sad_at(cur: &Image, prev: &Image, t: [usize; 2], o: [i32; 2], b: usize) -> Option<u32> {
    let x = t[0] as i64 + i64::from(o[0]);
    let y = t[1] as i64 + i64::from(o[1]);
    if x < 0 || y < 0 || x as usize + b > prev.width || y as usize + b > prev.height {
        return None;
    }
    Some(sad(cur, t[0], t[1], prev, x as usize, y as usize, b))
}

/// The best offset within ±`r` of `centre` (raster order breaks ties).
fn search(
    cur: &Image,
    prev: &Image,
    t: [usize; 2],
    centre: [i32; 2],
    r: i32,
    b: usize,
) -> Option<([i32; 2], u32)> {
    // The centre first: ties (flat blocks) keep the predicted offset.
    let mut best = sad_at(cur, prev, t, centre, b).map(|s| (centre, s));
    for dy in -r..=r {
        for dx in -r..=r {
            let o = [centre[0] + dx, centre[1] + dy];
            if let Some(s) = sad_at(cur, prev, t, o, b) {
                if best.is_none_or(|(_, bs)| s < bs) {
                    best = Some((o, s));
                }
            }
        }
    }
    best
}

/// Offset (sub-pixel, full size) and SAD of one block, coarse to fine.
fn match_block(
    config: &BlockConfig,
    cur: &Pyramid,
    prev: &Pyramid,
    anchor: [usize; 2],
) -> Option<([f32; 2], u32)> {
    let b = config.block;
    let mut offset = [0i32; 2];
    let mut radius = config.radius as i32;
    let mut best = 0;
    for level in (0..config.levels).rev() {
        let (c, p) = (cur.level(level), prev.level(level));
        let t = corner(c, anchor, level, b)?;
        (offset, best) = search(c, p, t, offset, radius, b)?;
        if level > 0 {
            offset = [offset[0] * 2, offset[1] * 2];
            radius = 1;
        }
    }
    let (c, p) = (cur.level(0), prev.level(0));
    let t = corner(c, anchor, 0, b)?;
    let along = |axis: usize| {
        let mut lo = offset;
        let mut hi = offset;
        lo[axis] -= 1;
        hi[axis] += 1;
        let (l, h) = (sad_at(c, p, t, lo, b)?, sad_at(c, p, t, hi, b)?);
        Some(vee_minimum(l, best, h))
    };
    let sub = [along(0).unwrap_or(0.0), along(1).unwrap_or(0.0)];
    Some(([offset[0] as f32 + sub[0], offset[1] as f32 + sub[1]], best))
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
    use super::super::testing::{error_stats, shifted_pair, Motion};
    use super::*;

    fn run(config: BlockConfig, motion: Motion) -> MotionField {
        let (w, h) = (320, 256);
        let (prev, cur) = shifted_pair(w, h, motion);
        let mut flow = BlockFlow::new(w as u32, h as u32, config).unwrap();
        let mut field = MotionField::new(0, 0);
        for frame in [&prev, &cur] {
            let payload = Payload::Luma {
                pixels: frame,
                width: w as u32,
                height: h as u32,
            };
            flow.estimate(payload, &mut field).unwrap();
        }
        field
    }

    /// Median error below `median` px, at least `share` within 0.3 px.
    fn check(config: BlockConfig, motion: Motion, median: f64, share: f64) {
        let field = run(config, motion);
        assert_eq!(field.vectors.len(), 20 * 16, "{motion:?}");
        let (m, within) = error_stats(&field, motion, 0.3);
        assert!(
            m < median && within >= share,
            "{motion:?}: median {m} px, {within} within 0.3 px"
        );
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
    fn vee_minimum_is_exact_for_vees() {
        // s(x) = 100 |x − 0.3| + 1000 at −1, 0, 1.
        let s = |x: f32| (100.0 * (x - 0.3).abs() + 1000.0) as u32;
        let m = vee_minimum(s(-1.0), s(0.0), s(1.0));
        assert!((m - 0.3).abs() < 0.01, "{m}");
        assert_eq!(vee_minimum(5, 5, 5), 0.0);
        assert_eq!(vee_minimum(5, 6, 9), 0.0, "not a minimum");
    }
}
