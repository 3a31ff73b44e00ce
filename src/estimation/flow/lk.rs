//! Pyramidal Lucas-Kanade on a grid, with a forward-backward check.
//!
//! Each grid point of the current frame is tracked into the previous
//! frame, coarsest level first, from its expected offset (see
//! [`FlowEstimator::expect`]; zero without one): a `(2·radius+1)²` window of the current
//! frame (bilinear, 7-bit weights, gray ×32 in 16-bit integers) and its central
//! differences give the 2×2 structure matrix; each iteration samples the
//! previous frame at the running estimate and solves for the step, until it
//! is below `epsilon` px (at full size; [`COARSE_EPSILON`] at the coarser
//! levels, whose remainder the next level corrects) or after `iterations`
//! steps. The point found is
//! tracked back the same way; when it does not come back within `fb_max`
//! px of where it started, the point is dropped. Points whose smallest
//! structure eigenvalue is below `min_eigen` (flat windows) are dropped too.
//! `cost` is the sum of absolute gray differences over the final window.
//!
//! The window sums are integer (exact, whatever the vector width the
//! compiler picks); only the 2×2 solve is floating point, in a fixed order.

use alloc::vec;
use alloc::vec::Vec;

use super::block::anchors;
use super::luma::{FramePair, Image, LumaError, Pyramid};
use super::{ExpectedMotion, FlowError, FlowEstimator, FlowVector, MotionField, Payload};

/// Fractional bits of the bilinear weights (positions to 1/128 px; the
/// weighted sum of four 8-bit pixels fits 16 bits).
const W_BITS: u16 = 7;
/// Gray levels are kept ×32 (5 fractional bits).
const VALUE_BITS: u16 = 5;
/// Convergence step at the levels above the finest, px of that level.
pub const COARSE_EPSILON: f32 = 0.1;
/// Largest window radius.
pub const MAX_RADIUS: usize = 15;

/// Settings of [`LkFlow`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LkConfig {
    /// Grid spacing at full size, px.
    pub step: usize,
    /// Window radius, px (the window is `2·radius+1` wide).
    pub radius: usize,
    /// Pyramid levels (OpenCV's `maxLevel` + 1).
    pub levels: usize,
    /// Most iterations per level.
    pub iterations: u32,
    /// Stop iterating when a step is shorter than this, px.
    pub epsilon: f32,
    /// Largest forward-backward distance kept, px; `None` skips the check.
    pub fb_max: Option<f32>,
    /// Smallest eigenvalue of the structure matrix, per window pixel,
    /// (gray levels/px)².
    pub min_eigen: f32,
}

impl Default for LkConfig {
    /// Points every 24 px, 15×15 windows, 4 levels, ≤ 10 iterations of
    /// 0.01 px, forward-backward within 0.5 px.
    fn default() -> Self {
        Self {
            step: 24,
            radius: 7,
            levels: 4,
            iterations: 10,
            epsilon: 0.01,
            fb_max: Some(0.5),
            min_eigen: 1.0,
        }
    }
}

impl LkConfig {
    fn validate(&self) -> Result<(), LumaError> {
        if !(1..=MAX_RADIUS).contains(&self.radius) {
            return Err(LumaError::Config("LK window radius outside 1..=15"));
        }
        if !(1..=256).contains(&self.step) {
            return Err(LumaError::Config("grid step outside 1..=256"));
        }
        if !(1..=100).contains(&self.iterations) {
            return Err(LumaError::Config("LK iterations outside 1..=100"));
        }
        let positive = |v: f32| v.is_finite() && v >= 0.0;
        if !positive(self.epsilon) || !positive(self.min_eigen) || !self.fb_max.is_none_or(positive)
        {
            return Err(LumaError::Config("LK thresholds must be finite and ≥ 0"));
        }
        Ok(())
    }
}

/// Window rows of the default 15×15 window are kept 16 wide (a zero
/// column after the window): whole vectors of 8 or 16 lanes per row,
/// without a scalar tail, on every target.
const FAST_PITCH: usize = 16;

/// Window buffers, allocated once. Gray ×32 and its differences fit
/// `i16` (|·| ≤ 8160 and ≤ 16320), which halves the memory traffic and
/// lets the products run as `i16 × i16 → i32` lanes. The window arrays
/// have `pitch` elements a row; the columns past the window hold zeros
/// (no gradient, no mismatch), so that the sums are those of the window.
#[derive(Clone, Debug)]
struct Scratch {
    /// Elements per row of `t`, `ix`, `iy`, `j` (≥ the window's `n`).
    pitch: usize,
    /// Template with a one-pixel border, `(n+2)²`.
    template: Vec<i16>,
    /// Template interior, `n × pitch`.
    t: Vec<i16>,
    /// Its x and y differences (2·gradient), `n × pitch` each.
    ix: Vec<i16>,
    iy: Vec<i16>,
    /// The sampled target window, `n × pitch`.
    j: Vec<i16>,
}

impl Scratch {
    /// Buffers for windows of `radius`, rows `pitch` wide.
    fn new(radius: usize, pitch: usize) -> Self {
        let n = 2 * radius + 1;
        let pitch = pitch.max(n);
        Self {
            pitch,
            template: vec![0; (n + 2) * (n + 2)],
            t: vec![0; n * pitch],
            ix: vec![0; n * pitch],
            iy: vec![0; n * pitch],
            j: vec![0; n * pitch],
        }
    }

    /// The row width for windows of `radius`: [`FAST_PITCH`] for the
    /// 15×15 window, the window's own width otherwise.
    fn pitch_for(radius: usize) -> usize {
        let n = 2 * radius + 1;
        if n == FAST_PITCH - 1 {
            FAST_PITCH
        } else {
            n
        }
    }
}

/// Pyramidal Lucas-Kanade as a flow estimator for luma planes.
#[derive(Clone, Debug)]
pub struct LkFlow {
    config: LkConfig,
    frames: FramePair,
    scratch: Scratch,
    /// Points dropped by the forward-backward check, in total.
    pub fb_rejected: u64,
    /// Where the points' searches start (see [`FlowEstimator::expect`]).
    expected: Option<ExpectedMotion>,
}

impl LkFlow {
    /// An estimator for `width × height` frames (allocates its buffers).
    pub fn new(width: u32, height: u32, config: LkConfig) -> Result<Self, FlowError> {
        config.validate().map_err(FlowError::Luma)?;
        let frames = FramePair::new(width, height, config.levels).map_err(FlowError::Luma)?;
        Ok(Self {
            config,
            frames,
            scratch: Scratch::new(config.radius, Scratch::pitch_for(config.radius)),
            fb_rejected: 0,
            expected: None,
        })
    }

    /// The settings.
    pub fn config(&self) -> &LkConfig {
        &self.config
    }

    /// Luma planes refused so far (wrong size).
    pub fn rejected(&self) -> u32 {
        self.frames.rejected
    }

    /// Grid points keep `radius + 3` px from the edges: the window, its
    /// border for the differences and the bilinear neighbour stay inside.
    fn grid_edge(&self) -> usize {
        2 * self.config.radius + 6
    }

    /// The grid points of a frame, px.
    pub fn points(&self) -> impl Iterator<Item = [f32; 2]> + '_ {
        let (w, h) = self.frames.size();
        let edge = self.grid_edge();
        let step = self.config.step;
        anchors(h as usize, edge, step)
            .flat_map(move |y| anchors(w as usize, edge, step).map(move |x| [x as f32, y as f32]))
    }

    fn track_grid(&mut self, field: &mut MotionField) {
        let (w, h) = self.frames.size();
        let edge = self.grid_edge();
        for y in anchors(h as usize, edge, self.config.step) {
            for x in anchors(w as usize, edge, self.config.step) {
                let p = [x as f32, y as f32];
                let Some(v) = self.track_point(p) else {
                    continue;
                };
                if field.vectors.push(v).is_err() {
                    return;
                }
            }
        }
    }

    /// Tracks `p` into the previous frame and back.
    fn track_point(&mut self, p: [f32; 2]) -> Option<FlowVector> {
        let (cfg, s) = (&self.config, &mut self.scratch);
        let (cur, prev) = (self.frames.cur(), self.frames.prev());
        let guess = self.expected.map_or([0.0; 2], |e| e.offset_at(p));
        let (q, cost) = track(cfg, s, cur, prev, p, guess)?;
        if let Some(fb_max) = cfg.fb_max {
            let back = track(cfg, s, prev, cur, q, [p[0] - q[0], p[1] - q[1]]);
            let ok = back.is_some_and(|(b, _)| {
                let (dx, dy) = (b[0] - p[0], b[1] - p[1]);
                dx * dx + dy * dy <= fb_max * fb_max
            });
            if !ok {
                self.fb_rejected += 1;
                return None;
            }
        }
        Some(FlowVector {
            cur: p,
            prev: q,
            cost,
        })
    }
}

impl FlowEstimator for LkFlow {
    fn estimate(&mut self, payload: Payload<'_>, field: &mut MotionField) -> Result<(), FlowError> {
        if self.frames.take("Lucas-Kanade", 0.0, payload, field)? {
            self.track_grid(field);
        }
        Ok(())
    }

    fn reset(&mut self) {
        self.frames.reset();
    }

    /// The pyramid starts every point at its expected offset: a periodic
    /// texture then cannot pull a point one period off, as it can from
    /// zero when the motion is near half a period.
    fn expect(&mut self, expected: Option<ExpectedMotion>) {
        self.expected = expected;
    }
}

/// Tracks `p` of `from` into `to`, starting from the full-size offset
/// `guess`; the point found and the final window's SAD (gray levels).
fn track(
    cfg: &LkConfig,
    s: &mut Scratch,
    from: &Pyramid,
    to: &Pyramid,
    p: [f32; 2],
    guess: [f32; 2],
) -> Option<([f32; 2], u32)> {
    let top = cfg.levels - 1;
    let scale = 1.0 / (1u32 << top) as f32;
    let mut offset = [guess[0] * scale, guess[1] * scale];
    let mut cost = 0;
    for level in (0..cfg.levels).rev() {
        let f = 1.0 / (1u32 << level) as f32;
        let image = from.level(level);
        let mut pl = [p[0] * f, p[1] * f];
        if level > 0 {
            // Near the edge of a coarse level, a window just inside stands
            // in for the point's own.
            let lo = cfg.radius as f32 + 2.0;
            pl[0] = pl[0].clamp(lo, (image.width as f32 - lo - 1.0).max(lo));
            pl[1] = pl[1].clamp(lo, (image.height as f32 - lo - 1.0).max(lo));
        }
        // Coarse levels stop at COARSE_EPSILON: the next level, twice as
        // fine, corrects what is left.
        let epsilon = if level > 0 {
            cfg.epsilon.max(COARSE_EPSILON)
        } else {
            cfg.epsilon
        };
        match track_level(cfg, s, image, to.level(level), pl, offset, epsilon) {
            Some((o, c)) => (offset, cost) = (o, c),
            // A window outside a coarse level: the finer ones take over.
            None if level > 0 => {}
            None => return None,
        }
        if level > 0 {
            offset = [offset[0] * 2.0, offset[1] * 2.0];
        }
    }
    Some(([p[0] + offset[0], p[1] + offset[1]], cost))
}

/// One level: the offset of `pl` from `from` into `to`, from `offset` on.
fn track_level(
    cfg: &LkConfig,
    s: &mut Scratch,
    from: &Image,
    to: &Image,
    pl: [f32; 2],
    mut offset: [f32; 2],
    epsilon: f32,
) -> Option<([f32; 2], u32)> {
    let r = cfg.radius as f32;
    let n = 2 * cfg.radius + 1;
    if !sample(
        from,
        [pl[0] - r - 1.0, pl[1] - r - 1.0],
        n + 2,
        &mut s.template,
    ) {
        return None;
    }
    let g = gradients(s, n);
    let min_eigen = cfg.min_eigen as f64 * (4096 * n * n) as f64;
    if g.min_eigenvalue() < min_eigen {
        return None;
    }
    let mut cost = 0;
    for _ in 0..cfg.iterations {
        let corner = [pl[0] + offset[0] - r, pl[1] + offset[1] - r];
        if !sample_window(to, corner, n, s.pitch, &mut s.j) {
            return None;
        }
        let (bx, by, sad) = mismatch(s);
        cost = sad;
        let step = g.solve(bx, by)?;
        offset = [offset[0] + step[0], offset[1] + step[1]];
        if step[0] * step[0] + step[1] * step[1] < epsilon * epsilon {
            break;
        }
    }
    Some((offset, cost))
}

/// The structure matrix Σ∇∇ᵀ of the template (differences ×64).
#[derive(Clone, Copy, Debug)]
struct Structure {
    xx: f64,
    xy: f64,
    yy: f64,
}

impl Structure {
    fn min_eigenvalue(&self) -> f64 {
        let d = self.xx - self.yy;
        0.5 * (self.xx + self.yy - libm::sqrt(d * d + 4.0 * self.xy * self.xy))
    }

    /// The step that cancels the mismatch `(bx, by)` = Σ(J − T)·∇ (×2048):
    /// −2·G⁻¹·b in px.
    fn solve(&self, bx: i64, by: i64) -> Option<[f32; 2]> {
        let det = self.xx * self.yy - self.xy * self.xy;
        if det <= f64::EPSILON {
            return None;
        }
        let (bx, by) = (bx as f64, by as f64);
        let sx = -2.0 * (self.yy * bx - self.xy * by) / det;
        let sy = -2.0 * (self.xx * by - self.xy * bx) / det;
        Some([sx as f32, sy as f32])
    }
}

/// Splits the bordered template into interior and differences (rows of
/// `s.pitch`, zeros past the window); the sums.
fn gradients(s: &mut Scratch, n: usize) -> Structure {
    if s.pitch == FAST_PITCH && n + 1 == FAST_PITCH {
        return gradients_fast(s);
    }
    let (m, pitch) = (n + 2, s.pitch);
    let (mut xx, mut xy, mut yy) = (0i64, 0i64, 0i64);
    for r in 0..n {
        let above = &s.template[r * m..][..m];
        let row = &s.template[(r + 1) * m..][..m];
        let below = &s.template[(r + 2) * m..][..m];
        let at = r * pitch;
        let (t, ix, iy) = (
            &mut s.t[at..at + pitch],
            &mut s.ix[at..at + pitch],
            &mut s.iy[at..at + pitch],
        );
        for c in 0..n {
            t[c] = row[c + 1];
            ix[c] = row[c + 2] - row[c];
            iy[c] = below[c + 1] - above[c + 1];
        }
        for c in n..pitch {
            (t[c], ix[c], iy[c]) = (0, 0, 0);
        }
        for (gx, gy) in ix[..n]
            .chunks(GRADIENT_CHUNK)
            .zip(iy[..n].chunks(GRADIENT_CHUNK))
        {
            let (cxx, cxy, cyy) = structure_sums(gx, gy);
            xx += i64::from(cxx);
            xy += i64::from(cxy);
            yy += i64::from(cyy);
        }
    }
    Structure {
        xx: xx as f64,
        xy: xy as f64,
        yy: yy as f64,
    }
}

/// [`gradients`] of the 15×15 window: fixed-width rows, no bounds checks
/// in the loops (the same values).
fn gradients_fast(s: &mut Scratch) -> Structure {
    const N: usize = FAST_PITCH - 1;
    const M: usize = N + 2;
    let (mut xx, mut xy, mut yy) = (0i64, 0i64, 0i64);
    let rows = s.t.chunks_exact_mut(FAST_PITCH);
    let grads =
        s.ix.chunks_exact_mut(FAST_PITCH)
            .zip(s.iy.chunks_exact_mut(FAST_PITCH));
    for (r, (t, (ix, iy))) in rows.zip(grads).enumerate().take(N) {
        let bordered = |k: usize| s.template.get(k * M..).and_then(|v| v.first_chunk::<M>());
        let (Some(above), Some(row), Some(below)) = (bordered(r), bordered(r + 1), bordered(r + 2))
        else {
            continue;
        };
        let (Some(t), Some(ix), Some(iy)) = (
            t.first_chunk_mut::<FAST_PITCH>(),
            ix.first_chunk_mut::<FAST_PITCH>(),
            iy.first_chunk_mut::<FAST_PITCH>(),
        ) else {
            continue;
        };
        for c in 0..N {
            t[c] = row[c + 1];
            ix[c] = row[c + 2] - row[c];
            iy[c] = below[c + 1] - above[c + 1];
        }
        (t[N], ix[N], iy[N]) = (0, 0, 0);
        for (gx, gy) in ix
            .chunks_exact(GRADIENT_CHUNK)
            .zip(iy.chunks_exact(GRADIENT_CHUNK))
        {
            let (cxx, cxy, cyy) = structure_sums(gx, gy);
            xx += i64::from(cxx);
            xy += i64::from(cxy);
            yy += i64::from(cyy);
        }
    }
    Structure {
        xx: xx as f64,
        xy: xy as f64,
        yy: yy as f64,
    }
}

/// Differences summed in `i32` before widening: 8 squares of at most
/// 16320² stay below 2³¹.
const GRADIENT_CHUNK: usize = 8;

/// Σgx², Σgx·gy, Σgy² of at most [`GRADIENT_CHUNK`] differences.
#[inline]
fn structure_sums(gx: &[i16], gy: &[i16]) -> (i32, i32, i32) {
    let (mut xx, mut xy, mut yy) = (0i32, 0i32, 0i32);
    for (&x, &y) in gx.iter().zip(gy) {
        let (x, y) = (i32::from(x), i32::from(y));
        xx += x * x;
        xy += x * y;
        yy += y * y;
    }
    (xx, xy, yy)
}

/// Elements summed in `i32` before widening: 16 products of at most
/// 8160 × 16320 stay below 2³¹.
const CHUNK: usize = 16;

/// Σ(J − T)·Ix, Σ(J − T)·Iy and Σ|J − T| in gray levels.
fn mismatch(s: &Scratch) -> (i64, i64, u32) {
    if s.pitch == FAST_PITCH {
        return mismatch_rows::<FAST_PITCH>(s);
    }
    let (mut bx, mut by, mut sad) = (0i64, 0i64, 0u64);
    let chunks = s.j.chunks(CHUNK).zip(s.t.chunks(CHUNK));
    for ((j, t), (gx, gy)) in chunks.zip(s.ix.chunks(CHUNK).zip(s.iy.chunks(CHUNK))) {
        let (cx, cy, ca) = mismatch_chunk(j, t, gx, gy);
        bx += i64::from(cx);
        by += i64::from(cy);
        sad += u64::from(ca);
    }
    (bx, by, (sad >> VALUE_BITS).min(u64::from(u32::MAX)) as u32)
}

/// [`mismatch`] over rows of exactly `P` ≤ [`CHUNK`] elements: fixed-width
/// loops the compiler turns into whole vectors.
fn mismatch_rows<const P: usize>(s: &Scratch) -> (i64, i64, u32) {
    let (mut bx, mut by, mut sad) = (0i64, 0i64, 0u64);
    let rows = s.j.chunks_exact(P).zip(s.t.chunks_exact(P));
    let grads = s.ix.chunks_exact(P).zip(s.iy.chunks_exact(P));
    for ((j, t), (gx, gy)) in rows.zip(grads) {
        let (Some(j), Some(t), Some(gx), Some(gy)) = (
            j.first_chunk::<P>(),
            t.first_chunk::<P>(),
            gx.first_chunk::<P>(),
            gy.first_chunk::<P>(),
        ) else {
            continue;
        };
        let (cx, cy, ca) = mismatch_chunk(j, t, gx, gy);
        bx += i64::from(cx);
        by += i64::from(cy);
        sad += u64::from(ca);
    }
    (bx, by, (sad >> VALUE_BITS).min(u64::from(u32::MAX)) as u32)
}

/// Σ(J − T)·Ix, Σ(J − T)·Iy and Σ|J − T| of at most [`CHUNK`] elements.
#[inline(always)]
fn mismatch_chunk(j: &[i16], t: &[i16], gx: &[i16], gy: &[i16]) -> (i32, i32, u32) {
    let (mut cx, mut cy, mut ca) = (0i32, 0i32, 0u32);
    for i in 0..j.len().min(t.len()).min(gx.len()).min(gy.len()) {
        // Both in 0..=8160: the difference fits i16, and i16 × i16
        // products map onto the vector units' 16-bit multiplies.
        let d = j[i] - t[i];
        cx += i32::from(d) * i32::from(gx[i]);
        cy += i32::from(d) * i32::from(gy[i]);
        ca += u32::from(d.unsigned_abs());
    }
    (cx, cy, ca)
}

/// Bilinear weights (sum 2⁷) and the integer corner of a sampling grid
/// at `corner`; `None` when it starts left of or above the image.
fn weights(corner: [f32; 2]) -> Option<([usize; 2], [u16; 4])> {
    let (fx, fy) = (libm::floorf(corner[0]), libm::floorf(corner[1]));
    if !(fx >= 0.0 && fy >= 0.0) {
        return None;
    }
    let (a, b) = (corner[0] - fx, corner[1] - fy);
    let full = 1u16 << W_BITS;
    let one = f32::from(full);
    let mut w =
        [(1.0 - a) * (1.0 - b), a * (1.0 - b), (1.0 - a) * b].map(|v| libm::roundf(v * one) as u16);
    // Three weights rounded up can pass the sum (a, b just above 0 or
    // below 1): the excess comes off the largest, which stays positive.
    let excess = w.iter().sum::<u16>().saturating_sub(full);
    if let Some(largest) = w.iter_mut().max() {
        *largest -= excess;
    }
    let w11 = full - w.iter().sum::<u16>();
    Some(([fx as usize, fy as usize], [w[0], w[1], w[2], w11]))
}

/// One bilinear sample, gray ×32, of the pixels `top[c]`, `top[c+1]`,
/// `bottom[c]`, `bottom[c+1]` (at most 255 × 2⁷: 16-bit lanes throughout).
#[inline(always)]
fn blend(w: [u16; 4], t0: u8, t1: u8, b0: u8, b1: u8) -> i16 {
    let shift = W_BITS - VALUE_BITS;
    let half = 1 << (shift - 1);
    let v =
        w[0] * u16::from(t0) + w[1] * u16::from(t1) + w[2] * u16::from(b0) + w[3] * u16::from(b1);
    ((v + half) >> shift) as i16
}

/// Bilinear samples of `image` on the `n × n` grid with top-left `corner`
/// into rows of `pitch` (zeros past `n`); `false` when the grid leaves the
/// image. Rows of [`FAST_PITCH`] are sampled whole where the image has
/// the pixels, with the same values.
fn sample_window(image: &Image, corner: [f32; 2], n: usize, pitch: usize, out: &mut [i16]) -> bool {
    let Some(([x0, y0], w)) = weights(corner) else {
        return false;
    };
    if x0 + n >= image.width || y0 + n >= image.height {
        return false;
    }
    if pitch == FAST_PITCH && x0 + FAST_PITCH < image.width {
        sample_rows(image, [x0, y0], w, n, out);
        return true;
    }
    for r in 0..n {
        let top = &image.row(x0, y0 + r)[..n + 1];
        let bottom = &image.row(x0, y0 + r + 1)[..n + 1];
        let o = &mut out[r * pitch..][..pitch];
        for c in 0..n {
            o[c] = blend(w, top[c], top[c + 1], bottom[c], bottom[c + 1]);
        }
        o[n..].fill(0);
    }
    true
}

/// [`sample_window`] with rows of [`FAST_PITCH`] samples (one pixel more
/// inside the image), the columns from `n` on zeroed.
fn sample_rows(image: &Image, at: [usize; 2], w: [u16; 4], n: usize, out: &mut [i16]) {
    const P: usize = FAST_PITCH;
    for (r, o) in out.chunks_exact_mut(P).take(n).enumerate() {
        let (Some(top), Some(bottom)) = (
            image.row(at[0], at[1] + r).first_chunk::<{ P + 1 }>(),
            image.row(at[0], at[1] + r + 1).first_chunk::<{ P + 1 }>(),
        ) else {
            continue;
        };
        for c in 0..P {
            o[c] = blend(w, top[c], top[c + 1], bottom[c], bottom[c + 1]);
        }
        o[n.min(P)..].fill(0);
    }
}

/// Bilinear samples of `image` on the `m × m` grid with top-left `corner`
/// (px), gray ×32, into `out`; `false` when the grid leaves the image.
fn sample(image: &Image, corner: [f32; 2], m: usize, out: &mut [i16]) -> bool {
    sample_window(image, corner, m, m, out)
}

#[cfg(test)]
mod tests {
    use super::super::testing::{
        error_stats, field_of_pair, shifted_pair, without_and_with_expectation, Motion,
    };
    use super::*;

    fn run(config: LkConfig, motion: Motion) -> (MotionField, LkFlow) {
        let (w, h) = (320, 256);
        let (prev, cur) = shifted_pair(w, h, motion);
        let mut flow = LkFlow::new(w as u32, h as u32, config).unwrap();
        (field_of_pair(&mut flow, &prev, &cur, w, h), flow)
    }

    #[test]
    fn sub_pixel_shifts_and_rotations_are_tracked() {
        for motion in [
            Motion::shift([0.0, 0.0]),
            Motion::shift([0.37, -0.81]),
            Motion::shift([-6.6, 3.2]),
            Motion::shift([14.3, -9.1]),
            Motion::rotation(0.02, [1.5, -0.5]),
        ] {
            let (field, flow) = run(LkConfig::default(), motion);
            // Points whose match leaves the frame (up to a fifth of them
            // at 14 px) are lost.
            let points = flow.points().count();
            assert!(
                field.vectors.len() * 10 >= points * 7,
                "{motion:?}: {} of {points} points",
                field.vectors.len()
            );
            // Points whose match left the frame are off by pixels.
            let (median, within) = error_stats(&field, motion, 0.1);
            assert!(
                median < 0.03 && within >= 0.85,
                "{motion:?}: median error {median} px, {within} within 0.1 px"
            );
        }
    }

    #[test]
    fn padded_rows_give_the_same_field_as_window_wide_rows() {
        let (w, h) = (320, 256);
        for motion in [
            Motion::shift([0.37, -0.81]),
            // Windows at the edges take the window-wide path.
            Motion::shift([-14.3, 9.1]),
            Motion::shift([14.3, -9.1]),
            Motion::rotation(0.02, [1.5, -0.5]),
        ] {
            let (prev, cur) = shifted_pair(w, h, motion);
            let fields = [FAST_PITCH, 15].map(|pitch| {
                let mut flow = LkFlow::new(w as u32, h as u32, LkConfig::default()).unwrap();
                flow.scratch = Scratch::new(flow.config.radius, pitch);
                field_of_pair(&mut flow, &prev, &cur, w, h)
            });
            assert_eq!(
                fields[0].vectors.len(),
                fields[1].vectors.len(),
                "{motion:?}"
            );
            assert!(!fields[0].vectors.is_empty());
            assert!(
                fields[0].vectors.iter().eq(fields[1].vectors.iter()),
                "{motion:?}"
            );
        }
        assert_eq!(Scratch::pitch_for(7), FAST_PITCH);
        assert_eq!(Scratch::pitch_for(5), 11);
    }

    #[test]
    fn forward_backward_check_drops_points_that_do_not_come_back() {
        // Too far for one level: the tracks wander and fail the check.
        let config = LkConfig {
            levels: 1,
            ..LkConfig::default()
        };
        let motion = Motion::shift([11.0, 7.0]);
        let (field, flow) = run(config, motion);
        assert!(flow.fb_rejected > 0);
        let unchecked = run(
            LkConfig {
                fb_max: None,
                ..config
            },
            motion,
        )
        .0;
        assert!(field.vectors.len() < unchecked.vectors.len());
        assert_eq!(
            unchecked.vectors.len(),
            field.vectors.len() + flow.fb_rejected as usize
        );
    }

    #[test]
    fn an_expected_motion_starts_every_point_there() {
        // Beyond what the pyramid finds from zero, and turning; expected
        // 4 px off (the last frame's motion).
        let motion = Motion::rotation(0.03, [36.0, -27.0]);
        let mut flow = LkFlow::new(320, 256, LkConfig::default()).unwrap();
        let [(blind, share), (m, within)] =
            without_and_with_expectation(&mut flow, motion, (320, 256), [-2.5, 3.0], 0.1);
        assert!(
            blind > 1.0 || share < 0.3,
            "found from zero: {blind} px, {share}"
        );
        assert!(
            m < 0.03 && within > 0.6,
            "median {m} px, {within} within 0.1 px"
        );
    }

    #[test]
    fn flat_windows_are_dropped() {
        let mut flow = LkFlow::new(64, 64, LkConfig::default()).unwrap();
        let mut field = MotionField::new(0, 0);
        let plane = [77u8; 64 * 64];
        for _ in 0..2 {
            let payload = Payload::Luma {
                pixels: &plane,
                width: 64,
                height: 64,
            };
            flow.estimate(payload, &mut field).unwrap();
        }
        assert!(field.vectors.is_empty());
        assert!(flow.points().count() > 0);
    }

    #[test]
    fn settings_out_of_range_are_refused() {
        for config in [
            LkConfig {
                radius: 16,
                ..LkConfig::default()
            },
            LkConfig {
                epsilon: f32::NAN,
                ..LkConfig::default()
            },
            LkConfig {
                fb_max: Some(-1.0),
                ..LkConfig::default()
            },
        ] {
            assert!(LkFlow::new(640, 480, config).is_err(), "{config:?}");
        }
    }

    #[test]
    fn bilinear_weights_sum_to_one_wherever_the_point_falls() {
        // Near a pixel corner the three rounded weights used to pass 2⁷,
        // and the fourth wrapped around.
        for (x, y) in [
            (0.004, 0.004),
            (0.996, 0.004),
            (0.004, 0.996),
            (0.5, 0.5),
            (0.3, 0.9),
        ] {
            let (_, w) = weights([3.0 + x, 5.0 + y]).unwrap();
            assert_eq!(w.iter().sum::<u16>(), 1 << W_BITS, "{x}, {y}: {w:?}");
            assert!(w.iter().all(|&v| v <= 1 << W_BITS), "{x}, {y}: {w:?}");
        }
        let (_, w) = weights([3.004, 5.004]).unwrap();
        assert_eq!(w, [126, 1, 1, 0]);
    }

    #[test]
    fn integer_bilinear_sampling_is_exact_on_the_pixel_grid() {
        let mut image = Image::new(8, 8);
        for (i, p) in image.data.iter_mut().enumerate() {
            *p = (i * 3) as u8;
        }
        let mut out = [0i16; 9];
        assert!(sample(&image, [2.0, 3.0], 3, &mut out));
        assert_eq!(out[0], i16::from(image.data[3 * 8 + 2]) * 32);
        assert!(sample(&image, [2.5, 3.0], 3, &mut out));
        let mean = (i16::from(image.data[26]) + i16::from(image.data[27])) * 16;
        assert_eq!(out[0], mean);
        assert!(!sample(&image, [5.0, 0.0], 3, &mut out));
        assert!(!sample(&image, [-0.5, 0.0], 3, &mut out));
    }
}
