//! The VideoCore CME's failure modes, injected into the emulator's output.
//!
//! The emulator's search finds the true displacement of nearly every
//! textured macroblock; the hardware does not (the reference thesis kept
//! only ~82 % of the vectors as RANSAC inliers outdoors). After the search,
//! three failure modes overwrite some of a frame's entries, at the rates of
//! [`CmeFaults`], deterministically for a seed:
//! - **isolated wrong vectors**: a block reports a displacement drawn
//!   uniformly from the even values in ±64 (what a search trapped in a
//!   false minimum reports);
//! - **clustered failures**: a patch of neighbouring blocks reports one
//!   shared wrong vector, as the hardware's predictor propagation carries
//!   a bad vector from block to block;
//! - **zero lock-in**: a block reports the zero vector, more often where
//!   its texture is weak (the hardware's cost favours the zero/predicted
//!   vector, which wins where the SAD barely discriminates).
//!
//! A wrong vector usually reports its true SAD, which is higher than that
//! of a good match, but with probability [`HIDDEN_SAD_PROBABILITY`] it
//! reports a SAD like the block's good match, so a SAD threshold removes
//! some wrong vectors but not all. A zero lock-in reports the SAD at zero.
//! The faults change only the output: the search's predictors (the
//! previous frame's vectors, the neighbours') stay those it found.

use super::{CmeEmulator, MAX_DISPLACEMENT};
use crate::sim::rng::Rng;

/// How often each failure mode strikes, as fractions of macroblocks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CmeFaults {
    /// Blocks with an isolated wrong vector.
    pub isolated: f64,
    /// Blocks covered by clustered failures (before patches overlap or
    /// are cut by the frame border).
    pub clustered: f64,
    /// Blocks locked on the zero vector (frame average; weak texture is
    /// hit more often).
    pub zero_lock: f64,
}

impl CmeFaults {
    /// No injected failures: the emulator's own search only.
    pub const NONE: Self = Self {
        isolated: 0.0,
        clustered: 0.0,
        zero_lock: 0.0,
    };
    /// Typical outdoor conditions: ~12 % wrong vectors in all.
    pub const NOMINAL: Self = Self {
        isolated: 0.05,
        clustered: 0.065,
        zero_lock: 0.02,
    };
    /// Bad conditions: ~28 % wrong vectors in all.
    pub const HARSH: Self = Self {
        isolated: 0.12,
        clustered: 0.165,
        zero_lock: 0.04,
    };

    /// Whether any failure mode is active.
    pub fn any(&self) -> bool {
        self.isolated > 0.0 || self.clustered > 0.0 || self.zero_lock > 0.0
    }
}

/// Probability that a wrong vector reports a SAD like the block's good
/// match (scaled by [`HIDDEN_SAD_SCALE`]) instead of its own: failures the
/// SAD does not reveal (repetitive texture, the hardware's cost differing
/// from the full-resolution SAD).
pub const HIDDEN_SAD_PROBABILITY: f64 = 0.35;
/// Range of the factor applied to the good match's SAD by a hidden failure.
pub const HIDDEN_SAD_SCALE: (f64, f64) = (0.8, 1.3);
/// Smallest and largest side of a clustered-failure patch, macroblocks.
pub const CLUSTER_SIDE: (usize, usize) = (2, 4);
/// Texture floor of the zero lock-in weight, mean absolute gradient in gray
/// levels per pixel: a flat block is at most this much more likely to lock
/// than a block of unit gradient.
pub const TEXTURE_FLOOR: f32 = 1.0;

/// Purpose number of the injector's random substream of the scenario seed.
const CME_FAULT_STREAM: u64 = 7;

/// Mean area of a clustered-failure patch, macroblocks.
fn mean_cluster_area() -> f64 {
    let mean_side = (CLUSTER_SIDE.0 + CLUSTER_SIDE.1) as f64 / 2.0;
    mean_side * mean_side
}

/// The injector's state: rates, its random stream, per-block scratch.
#[derive(Clone, Debug)]
pub(super) struct FaultInjector {
    faults: CmeFaults,
    rng: Rng,
    /// Zero lock-in weight per macroblock (1 / texture), this frame.
    lock_weight: Vec<f32>,
}

impl FaultInjector {
    /// An injector for `blocks` macroblocks drawing from the scenario `seed`.
    pub(super) fn new(faults: CmeFaults, seed: u64, blocks: usize) -> Self {
        Self {
            faults,
            rng: Rng::substream(seed, CME_FAULT_STREAM),
            lock_weight: if faults.any() {
                vec![0.0; blocks]
            } else {
                Vec::new()
            },
        }
    }

    pub(super) fn faults(&self) -> CmeFaults {
        self.faults
    }

    /// A displacement drawn uniformly from the even values in ±64.
    fn random_vector(&mut self) -> [i32; 2] {
        let values = (MAX_DISPLACEMENT + 1) as u64;
        [0; 2].map(|_| 2 * (self.rng.next_u64() % values) as i32 - MAX_DISPLACEMENT)
    }

    /// Whether this failure hides behind a good-looking SAD, and the factor.
    fn hidden_sad(&mut self) -> Option<f64> {
        (self.rng.uniform() < HIDDEN_SAD_PROBABILITY)
            .then(|| self.rng.range(HIDDEN_SAD_SCALE.0, HIDDEN_SAD_SCALE.1))
    }

    /// A side length of a clustered-failure patch.
    fn cluster_side(&mut self) -> usize {
        let span = (CLUSTER_SIDE.1 - CLUSTER_SIDE.0 + 1) as u64;
        CLUSTER_SIDE.0 + (self.rng.next_u64() % span) as usize
    }
}

/// The entry `(x, y, sad)` of block (bx, by) in a buffer `cols` wide.
fn read_entry(out: &[u8], cols: usize, bx: usize, by: usize) -> ([i32; 2], u32) {
    let e = &out[(by * cols + bx) * 4..][..4];
    let sad = u16::from_le_bytes([e[2], e[3]]) as u32;
    ([e[0] as i8 as i32, e[1] as i8 as i32], sad)
}

/// Writes the entry of block (bx, by) in a buffer `cols` wide.
pub(super) fn write_entry(
    out: &mut [u8],
    cols: usize,
    bx: usize,
    by: usize,
    v: [i32; 2],
    sad: u32,
) {
    let e = &mut out[(by * cols + bx) * 4..][..4];
    e[0] = v[0] as i8 as u8;
    e[1] = v[1] as i8 as u8;
    e[2..4].copy_from_slice(&(sad.min(u16::MAX as u32) as u16).to_le_bytes());
}

impl CmeEmulator {
    /// Overwrites entries of this frame's buffer `out` with the hardware's
    /// failure modes: zero lock-ins, then isolated wrong vectors, then
    /// clustered failures (a later mode replaces an earlier one).
    pub(super) fn inject_faults(&mut self, out: &mut [u8]) {
        let faults = self.faults.faults();
        if !faults.any() {
            return;
        }
        if faults.zero_lock > 0.0 {
            self.inject_zero_locks(out, faults.zero_lock);
        }
        let blocks_x = self.cols - 1;
        for by in 0..self.rows {
            for bx in 0..blocks_x {
                if self.faults.rng.uniform() < faults.isolated {
                    let v = self.faults.random_vector();
                    let hidden = self.faults.hidden_sad();
                    self.write_wrong(out, bx, by, v, hidden);
                }
            }
        }
        let seed_probability = faults.clustered / mean_cluster_area();
        for by in 0..self.rows {
            for bx in 0..blocks_x {
                if self.faults.rng.uniform() < seed_probability {
                    self.inject_cluster(out, bx, by);
                }
            }
        }
    }

    /// A patch of random size around block (bx, by) sharing one wrong vector.
    fn inject_cluster(&mut self, out: &mut [u8], bx: usize, by: usize) {
        let (w, h) = (self.faults.cluster_side(), self.faults.cluster_side());
        let x0 = bx.saturating_sub((self.faults.rng.next_u64() % w as u64) as usize);
        let y0 = by.saturating_sub((self.faults.rng.next_u64() % h as u64) as usize);
        let v = self.faults.random_vector();
        let hidden = self.faults.hidden_sad();
        for y in y0..(y0 + h).min(self.rows) {
            for x in x0..(x0 + w).min(self.cols - 1) {
                self.write_wrong(out, x, y, v, hidden);
            }
        }
    }

    /// Writes the wrong vector `v` (kept inside the frame) for block
    /// (bx, by), with its own SAD or, if `hidden`, the good match's scaled.
    fn write_wrong(&self, out: &mut [u8], bx: usize, by: usize, v: [i32; 2], hidden: Option<f64>) {
        let half = self.clamp_half(bx, by, [v[0] / 2, v[1] / 2]);
        let v = [half[0] * 2, half[1] * 2];
        let (_, good_sad) = read_entry(out, self.cols, bx, by);
        let sad = match hidden {
            Some(scale) => (good_sad as f64 * scale).round() as u32,
            None => self.full_sad(bx, by, v),
        };
        write_entry(out, self.cols, bx, by, v, sad);
    }

    /// Locks blocks on the zero vector with probability `rate` on average,
    /// inversely proportional to the block's texture.
    fn inject_zero_locks(&mut self, out: &mut [u8], rate: f64) {
        let blocks_x = self.cols - 1;
        let mut total = 0.0f64;
        for by in 0..self.rows {
            for bx in 0..blocks_x {
                let weight = 1.0 / self.texture(bx, by).max(TEXTURE_FLOOR);
                self.faults.lock_weight[by * blocks_x + bx] = weight;
                total += weight as f64;
            }
        }
        let scale = rate * self.faults.lock_weight.len() as f64 / total;
        for by in 0..self.rows {
            for bx in 0..blocks_x {
                let p = scale * self.faults.lock_weight[by * blocks_x + bx] as f64;
                if self.faults.rng.uniform() < p {
                    let sad = self.full_sad(bx, by, [0, 0]);
                    write_entry(out, self.cols, bx, by, [0, 0], sad);
                }
            }
        }
    }

    /// Mean absolute horizontal + vertical gradient of block (bx, by) in
    /// the current frame, gray levels per pixel.
    fn texture(&self, bx: usize, by: usize) -> f32 {
        let plane = &self.cur.full;
        let (x, y) = (bx * 16, by * 16);
        let mut sum = 0u32;
        for row in y..y + 16 {
            let line = &plane.pixels[row * plane.width + x..][..16];
            let below = &plane.pixels[(row + 1).min(plane.height - 1) * plane.width + x..][..16];
            for (pair, &b) in line.windows(2).zip(below) {
                sum += pair[0].abs_diff(pair[1]) as u32 + pair[0].abs_diff(b) as u32;
            }
        }
        sum as f32 / (16.0 * 15.0)
    }
}
