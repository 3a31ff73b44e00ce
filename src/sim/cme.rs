//! Emulation of the VideoCore H.264 encoder's coarse motion estimation (CME).
//!
//! Output format (as `raspivid -x` writes it): one 4-byte entry per 16×16
//! macroblock `{i8 x, i8 y, u16 sad}` little-endian, `cols = ceil(w/16) + 1`
//! entries per row (the last column is padding, all zeros), `rows =
//! ceil(h/16)`. The vector points from the macroblock in the current frame
//! to its best match in the previous frame (`prev = cur + v`), even
//! displacements only, |x|, |y| ≤ 64; the SAD is that of the 16×16 block at
//! the chosen displacement. The first frame carries no vectors (all zeros).
//!
//! The search is hierarchical, like the hardware's:
//! 1. a 1/8-resolution exhaustive search over ±64 px of a few large regions
//!    gives regional predictors;
//! 2. per macroblock, at half resolution (where one pixel is an even
//!    full-resolution displacement), the best of the predictors — zero, the
//!    block's previous vector, its left/top/top-right neighbours, its
//!    region's — is refined by an 8-neighbour descent;
//! 3. the result is checked at full resolution among its 3×3 even
//!    neighbours and the full-resolution SAD is reported.
//!
//! The search alone finds the true displacement of nearly every textured
//! block (≥ 99.7 % within 2 px on the simulated runs), far better than the
//! hardware. With a [`CmeFaults`] model (see [`CmeEmulator::with_faults`];
//! the rig takes it from the noise level) the output is made as imperfect
//! as the VideoCore's: isolated wrong vectors, patches of blocks sharing a
//! wrong vector and zero-vector lock-ins in weak texture, some of them with
//! a SAD that looks like a good match (~12 % wrong vectors at `nominal`,
//! ~28 % at `harsh`, none at `none`).
//!
//! Differences from the real VideoCore: the real encoder's search pattern,
//! predictor set, cost (it adds a rate term for the vector), its treatment
//! of frame borders and of sizes that are not multiples of 16 are not
//! documented and are not reproduced; here frames are padded to whole
//! macroblocks by edge replication and candidate blocks are clamped to stay
//! inside the padded frame. Its failures are modelled statistically, not
//! by their mechanism: their rates do not depend on the scene (except the
//! zero lock-in's preference for weak texture), wrong vectors are uniform
//! in the search range and do not feed back into the search's predictors.

mod faults;

pub use faults::{
    CmeFaults, CLUSTER_SIDE, HIDDEN_SAD_PROBABILITY, HIDDEN_SAD_SCALE, TEXTURE_FLOOR,
};

use faults::{write_entry, FaultInjector};

/// Search range of the hardware, full-resolution pixels.
pub const MAX_DISPLACEMENT: i32 = 64;

/// A gray image with a stride, padded to whole macroblocks.
#[derive(Clone, Default)]
struct Plane {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

impl std::fmt::Debug for Plane {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Plane({}×{})", self.width, self.height)
    }
}

impl Plane {
    fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            pixels: vec![0; width * height],
        }
    }

    /// Copies `frame` (`fw`×`fh`) into the plane, replicating the last
    /// column/row into the padding.
    fn load_padded(&mut self, frame: &[u8], fw: usize, fh: usize) {
        for y in 0..self.height {
            let src = &frame[y.min(fh - 1) * fw..][..fw];
            let dst = &mut self.pixels[y * self.width..][..self.width];
            dst[..fw].copy_from_slice(src);
            let last = src[fw - 1];
            dst[fw..].fill(last);
        }
    }

    /// Fills `self` with the 2×2 box average of `fine`.
    fn downsample_from(&mut self, fine: &Plane) {
        for y in 0..self.height {
            let r0 = &fine.pixels[(2 * y).min(fine.height - 1) * fine.width..][..fine.width];
            let r1 = &fine.pixels[(2 * y + 1).min(fine.height - 1) * fine.width..][..fine.width];
            let dst = &mut self.pixels[y * self.width..][..self.width];
            for (x, d) in dst.iter_mut().enumerate() {
                let (a, b) = (2 * x, (2 * x + 1).min(fine.width - 1));
                let sum = r0[a] as u16 + r0[b] as u16 + r1[a] as u16 + r1[b] as u16;
                *d = ((sum + 2) >> 2) as u8;
            }
        }
    }

    /// SAD of the `n`×`n` block at (x, y) in `self` against (x+dx, y+dy) in `other`.
    /// The caller keeps both blocks inside the planes.
    #[inline]
    fn sad(&self, other: &Plane, x: usize, y: usize, dx: i32, dy: i32, n: usize) -> u32 {
        let ox = (x as i32 + dx) as usize;
        let oy = (y as i32 + dy) as usize;
        let mut total = 0u32;
        for row in 0..n {
            let a = &self.pixels[(y + row) * self.width + x..][..n];
            let b = &other.pixels[(oy + row) * other.width + ox..][..n];
            total += a
                .iter()
                .zip(b)
                .map(|(&p, &q)| p.abs_diff(q) as u32)
                .sum::<u32>();
        }
        total
    }
}

/// The three pyramid levels used by the search: full, 1/2, 1/8 resolution.
#[derive(Clone, Debug, Default)]
struct Pyramid {
    full: Plane,
    half: Plane,
    quarter: Plane,
    eighth: Plane,
}

impl Pyramid {
    fn new(width: usize, height: usize) -> Self {
        Self {
            full: Plane::new(width, height),
            half: Plane::new(width / 2, height / 2),
            quarter: Plane::new(width / 4, height / 4),
            eighth: Plane::new(width / 8, height / 8),
        }
    }

    fn load(&mut self, frame: &[u8], fw: usize, fh: usize) {
        self.full.load_padded(frame, fw, fh);
        self.half.downsample_from(&self.full);
        self.quarter.downsample_from(&self.half);
        self.eighth.downsample_from(&self.quarter);
    }
}

/// Regions per axis of the coarse search.
const REGIONS: usize = 3;
/// Maximum descent steps of the half-resolution refinement.
const MAX_DESCENT: usize = 16;

/// Turns consecutive gray frames into VideoCore-format CME buffers.
#[derive(Clone)]
pub struct CmeEmulator {
    width: usize,
    height: usize,
    cols: usize,
    rows: usize,
    cur: Pyramid,
    prev: Pyramid,
    has_prev: bool,
    /// Last frame's vectors per macroblock, half-resolution units.
    vectors: Vec<[i32; 2]>,
    /// This frame's vectors per macroblock, half-resolution units.
    next_vectors: Vec<[i32; 2]>,
    regional: [[i32; 2]; REGIONS * REGIONS],
    faults: FaultInjector,
}

impl std::fmt::Debug for CmeEmulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CmeEmulator")
            .field("size", &(self.width, self.height))
            .field("grid", &(self.cols, self.rows))
            .field("has_prev", &self.has_prev)
            .field("faults", &self.faults.faults())
            .finish_non_exhaustive()
    }
}

impl CmeEmulator {
    /// An emulator for `width`×`height` frames (both ≥ 16), without
    /// injected failures.
    pub fn new(width: u32, height: u32) -> Self {
        let (cols, rows) = crate::estimation::flow::cme::grid(width, height);
        let (pw, ph) = ((cols - 1) * 16, rows * 16);
        Self {
            width: width as usize,
            height: height as usize,
            cols,
            rows,
            cur: Pyramid::new(pw, ph),
            prev: Pyramid::new(pw, ph),
            has_prev: false,
            vectors: vec![[0, 0]; (cols - 1) * rows],
            next_vectors: vec![[0, 0]; (cols - 1) * rows],
            regional: [[0, 0]; REGIONS * REGIONS],
            faults: FaultInjector::new(CmeFaults::NONE, 0, 0),
        }
    }

    /// The same emulator with the hardware's failure modes injected at the
    /// rates `faults`, drawn from `seed` (see [`CmeFaults`]).
    pub fn with_faults(mut self, faults: CmeFaults, seed: u64) -> Self {
        let blocks = (self.cols - 1) * self.rows;
        self.faults = FaultInjector::new(faults, seed, blocks);
        self
    }

    /// Size of one output buffer in bytes.
    pub fn frame_bytes(&self) -> usize {
        self.cols * self.rows * 4
    }

    /// Processes the next frame (`width*height` gray) and writes its buffer
    /// into `out` (`frame_bytes()` long).
    pub fn process(&mut self, frame: &[u8], out: &mut [u8]) {
        self.cur.load(frame, self.width, self.height);
        out.fill(0);
        if self.has_prev {
            self.coarse_search();
            for by in 0..self.rows {
                for bx in 0..self.cols - 1 {
                    let (v, sad) = self.search_block(bx, by);
                    write_entry(out, self.cols, bx, by, v, sad);
                }
            }
            self.inject_faults(out);
            std::mem::swap(&mut self.vectors, &mut self.next_vectors);
        }
        std::mem::swap(&mut self.cur, &mut self.prev);
        self.has_prev = true;
    }

    /// Exhaustive 1/8-resolution search of each region's translation.
    /// Regions tile the image minus a margin as wide as the search range,
    /// so every candidate stays inside the frame.
    fn coarse_search(&mut self) {
        let (cur, prev) = (&self.cur.eighth, &self.prev.eighth);
        let range = (MAX_DISPLACEMENT / 8) as usize;
        let margin = [
            range.min(cur.width.saturating_sub(REGIONS) / 2),
            range.min(cur.height.saturating_sub(REGIONS) / 2),
        ];
        let inner = [cur.width - 2 * margin[0], cur.height - 2 * margin[1]];
        for ry in 0..REGIONS {
            for rx in 0..REGIONS {
                let x =
                    margin[0] + rx * inner[0] / REGIONS..margin[0] + (rx + 1) * inner[0] / REGIONS;
                let y =
                    margin[1] + ry * inner[1] / REGIONS..margin[1] + (ry + 1) * inner[1] / REGIONS;
                let best = best_region_shift(cur, prev, x, y, margin);
                self.regional[ry * REGIONS + rx] = [best[0] * 4, best[1] * 4];
            }
        }
    }

    /// Clamps a half-resolution displacement for block (bx, by) to the range
    /// and to candidate blocks inside the frame.
    fn clamp_half(&self, bx: usize, by: usize, d: [i32; 2]) -> [i32; 2] {
        let half = &self.cur.half;
        let limit = MAX_DISPLACEMENT / 2;
        let (x, y) = (bx as i32 * 8, by as i32 * 8);
        [
            d[0].clamp((-x).max(-limit), (half.width as i32 - 8 - x).min(limit)),
            d[1].clamp((-y).max(-limit), (half.height as i32 - 8 - y).min(limit)),
        ]
    }

    fn half_cost(&self, bx: usize, by: usize, d: [i32; 2]) -> u32 {
        self.cur
            .half
            .sad(&self.prev.half, bx * 8, by * 8, d[0], d[1], 8)
    }

    /// Best even displacement and its full-resolution SAD for one macroblock.
    fn search_block(&mut self, bx: usize, by: usize) -> ([i32; 2], u32) {
        let (candidates, count) = self.predictors(bx, by);
        let mut best = ([0, 0], u32::MAX);
        for &c in &candidates[..count] {
            let c = self.clamp_half(bx, by, c);
            let cost = self.half_cost(bx, by, c);
            if cost < best.1 {
                best = (c, cost);
            }
        }
        let half = self.descend(bx, by, best);
        let (full, sad) = self.refine_full(bx, by, half);
        self.next_vectors[by * (self.cols - 1) + bx] = [full[0] / 2, full[1] / 2];
        (full, sad)
    }

    /// Half-resolution starting points for block (bx, by): zero, its vector
    /// in the previous frame, its region's coarse shift and the vectors of
    /// its left, top and top-right neighbours found in this frame.
    fn predictors(&self, bx: usize, by: usize) -> ([[i32; 2]; 6], usize) {
        let blocks_x = self.cols - 1;
        let index = by * blocks_x + bx;
        let region_x = (bx * REGIONS / blocks_x).min(REGIONS - 1);
        let region_y = (by * REGIONS / self.rows).min(REGIONS - 1);
        let mut candidates = [[0, 0]; 6];
        candidates[1] = self.vectors[index];
        candidates[2] = self.regional[region_y * REGIONS + region_x];
        let mut count = 3;
        let mut push = |v: [i32; 2]| {
            candidates[count] = v;
            count += 1;
        };
        if bx > 0 {
            push(self.next_vectors[index - 1]);
        }
        if by > 0 {
            push(self.next_vectors[index - blocks_x]);
            if bx + 1 < blocks_x {
                push(self.next_vectors[index - blocks_x + 1]);
            }
        }
        (candidates, count)
    }

    /// 8-neighbour descent at half resolution from `start` (displacement, cost).
    fn descend(&self, bx: usize, by: usize, start: ([i32; 2], u32)) -> [i32; 2] {
        let (mut best, mut best_cost) = start;
        for _ in 0..MAX_DESCENT {
            let centre = best;
            for (dx, dy) in NEIGHBOURS {
                let c = self.clamp_half(bx, by, [centre[0] + dx, centre[1] + dy]);
                if c == centre {
                    continue;
                }
                let cost = self.half_cost(bx, by, c);
                if cost < best_cost {
                    (best, best_cost) = (c, cost);
                }
            }
            if best == centre {
                break;
            }
        }
        best
    }

    /// Full-resolution SAD of block (bx, by) at the even displacement `d`
    /// (kept inside the frame by the caller).
    fn full_sad(&self, bx: usize, by: usize, d: [i32; 2]) -> u32 {
        self.cur
            .full
            .sad(&self.prev.full, bx * 16, by * 16, d[0], d[1], 16)
    }

    /// Checks the 3×3 even neighbours of a half-resolution result at full resolution.
    fn refine_full(&self, bx: usize, by: usize, half: [i32; 2]) -> ([i32; 2], u32) {
        let mut best = ([half[0] * 2, half[1] * 2], u32::MAX);
        for (dx, dy) in [(0, 0)].into_iter().chain(NEIGHBOURS) {
            let c = self.clamp_half(bx, by, [half[0] + dx, half[1] + dy]);
            let d = [c[0] * 2, c[1] * 2];
            let sad = self.full_sad(bx, by, d);
            if sad < best.1 {
                best = (d, sad);
            }
        }
        best
    }
}

/// The shift (within ±`margin`) minimising the SAD of the region `x`×`y`
/// of `cur` against `prev`; ties prefer the smaller shift.
fn best_region_shift(
    cur: &Plane,
    prev: &Plane,
    x: std::ops::Range<usize>,
    y: std::ops::Range<usize>,
    margin: [usize; 2],
) -> [i32; 2] {
    let (mx, my) = (margin[0] as i32, margin[1] as i32);
    let (mut best_sad, mut best) = (u32::MAX, [0i32, 0]);
    for dy in -my..=my {
        for dx in -mx..=mx {
            let mut sad = 0u32;
            for row in y.clone() {
                let a = &cur.pixels[row * cur.width..][x.clone()];
                let start =
                    (row as i32 + dy) as usize * prev.width + (x.start as i32 + dx) as usize;
                let b = &prev.pixels[start..start + x.len()];
                sad += a
                    .iter()
                    .zip(b)
                    .map(|(&p, &q)| p.abs_diff(q) as u32)
                    .sum::<u32>();
            }
            let shorter = dx.abs() + dy.abs() < best[0].abs() + best[1].abs();
            if sad < best_sad || sad == best_sad && shorter {
                (best_sad, best) = (sad, [dx, dy]);
            }
        }
    }
    best
}

/// The 8-neighbourhood, in half-resolution pixels.
const NEIGHBOURS: [(i32, i32); 8] = [
    (-1, 0),
    (1, 0),
    (0, -1),
    (0, 1),
    (-1, -1),
    (1, -1),
    (-1, 1),
    (1, 1),
];
