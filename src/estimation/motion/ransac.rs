//! Robust similarity fit: 2-point RANSAC with an adaptive iteration count,
//! then least-squares refits on the inliers. Deterministic for a seed and
//! free of heap allocation (the inlier mask is a fixed-capacity buffer).

use heapless::Vec;

use super::similarity::{Similarity, MIN_SAMPLE_SEPARATION};
use crate::estimation::flow::MAX_VECTORS;

/// RANSAC settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacConfig {
    /// Inlier distance (same unit as the points; ideal pixels in the pipeline).
    ///
    /// The default of 2 px keeps every correct 2-px-step CME vector (its
    /// rounding error is within ±1 px per axis, ≤ 1.41 px) but drops most
    /// vectors one step off. Those are not symmetric about the truth: on
    /// the simulated rig, with a 2.5-px threshold they made the fitted
    /// rotation 0.2 % short in steady turns (1.0–1.3° of mean heading
    /// error over 30 s of circles, 0.45–0.55° with 2 px).
    pub threshold: f32,
    /// Probability of drawing at least one all-inlier sample (P).
    pub confidence: f32,
    /// Upper bound on the number of samples.
    pub max_iterations: u32,
    /// Least-squares refit rounds on the inliers.
    pub refinements: u32,
    /// Smallest distance between the two points of a sample.
    pub min_separation: f32,
    /// Seed of the sampler; the same seed gives the same result.
    pub seed: u64,
    /// Half the resolution step of the vectors (px), if they are quantized
    /// (CME: 2-px steps → 1). The final fit then treats each vector as
    /// "somewhere within ± this" instead of exact (see
    /// [`Ransac::fit_pushed`]).
    pub quantization: Option<f32>,
    /// Rounds of the quantization-aware refinement.
    pub quantization_rounds: u32,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            threshold: 2.0,
            confidence: 0.99,
            max_iterations: 200,
            refinements: 3,
            min_separation: 32.0,
            seed: 1,
            quantization: Some(1.0),
            quantization_rounds: 8,
        }
    }
}

/// N = log(1 − P) / log(1 − ω²) for the 2-point sample, at least 1, capped.
pub fn required_iterations(confidence: f32, inlier_ratio: f32, cap: u32) -> u32 {
    let w2 = (inlier_ratio * inlier_ratio).clamp(0.0, 1.0);
    if w2 >= 1.0 - 1e-6 {
        return 1;
    }
    if w2 <= 1e-9 {
        return cap;
    }
    let n = libm::logf(1.0 - confidence) / libm::logf(1.0 - w2);
    if !n.is_finite() || n >= cap as f32 {
        cap
    } else {
        (libm::ceilf(n) as u32).max(1)
    }
}

/// Small deterministic PRNG (SplitMix64).
#[derive(Clone, Copy, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform index in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }
}

/// Result of a robust fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fit {
    /// Transform mapping the first point set onto the second.
    pub model: Similarity,
    /// Pairs within the threshold of `model`.
    pub inliers: usize,
    /// Pairs considered.
    pub total: usize,
    /// Samples drawn.
    pub iterations: u32,
    /// RMS residual of the inliers.
    pub rms: f32,
}

impl Fit {
    /// Fraction of inliers.
    pub fn inlier_ratio(&self) -> f32 {
        if self.total == 0 {
            0.0
        } else {
            self.inliers as f32 / self.total as f32
        }
    }
}

/// The quantization-aware refinement stops once the translation moves
/// less than this (px).
const DEQUANTIZE_TOLERANCE: f32 = 1e-3;

/// Lanes of the inner loops (written so the compiler vectorizes them).
const LANES: usize = 8;
/// Offset of padding pairs from any model (ideal pixels): far beyond every
/// threshold, small enough that squares stay finite in f32.
const PADDING_OFFSET: f32 = 1e12;

/// Point pairs in structure-of-arrays layout, padded to whole lanes.
#[derive(Clone, Debug, Default)]
struct Pairs {
    px: Vec<f32, MAX_VECTORS>,
    py: Vec<f32, MAX_VECTORS>,
    qx: Vec<f32, MAX_VECTORS>,
    qy: Vec<f32, MAX_VECTORS>,
    /// 1 for inliers of the current model, 0 otherwise (and for padding).
    weight: Vec<f32, MAX_VECTORS>,
    /// Number of real pairs (the rest is padding).
    len: usize,
}

impl Pairs {
    /// Every column, for operations that apply to all of them.
    fn columns(&mut self) -> [&mut Vec<f32, MAX_VECTORS>; 5] {
        [
            &mut self.px,
            &mut self.py,
            &mut self.qx,
            &mut self.qy,
            &mut self.weight,
        ]
    }

    /// Removes all pairs.
    fn clear(&mut self) {
        for v in self.columns() {
            v.clear();
        }
        self.len = 0;
    }

    /// Adds a pair; `false` when full.
    fn push(&mut self, p: [f32; 2], q: [f32; 2]) -> bool {
        if self.len >= MAX_VECTORS {
            return false;
        }
        self.truncate_padding();
        let _ = self.px.push(p[0]);
        let _ = self.py.push(p[1]);
        let _ = self.qx.push(q[0]);
        let _ = self.qy.push(q[1]);
        let _ = self.weight.push(0.0);
        self.len += 1;
        true
    }

    /// Drops padding added by [`Pairs::pad`].
    fn truncate_padding(&mut self) {
        if self.px.len() > self.len {
            let len = self.len;
            for v in self.columns() {
                v.truncate(len);
            }
        }
    }

    /// Pads to whole lanes with pairs so far away that no model takes them
    /// for inliers (their weight stays 0, so they drop out of every sum).
    fn pad(&mut self) {
        let padded = (self.len.div_ceil(LANES) * LANES).min(MAX_VECTORS);
        for v in [&mut self.px, &mut self.py, &mut self.qx] {
            let _ = v.resize(padded, 0.0);
        }
        let _ = self.qy.resize(padded, PADDING_OFFSET);
        let _ = self.weight.resize(padded, 0.0);
    }

    /// The lane blocks of all columns.
    fn blocks(&self) -> impl Iterator<Item = ([&[f32]; 4], &[f32])> {
        self.px
            .chunks_exact(LANES)
            .zip(self.py.chunks_exact(LANES))
            .zip(self.qx.chunks_exact(LANES).zip(self.qy.chunks_exact(LANES)))
            .zip(self.weight.chunks_exact(LANES))
            .map(|(((px, py), (qx, qy)), w)| ([px, py, qx, qy], w))
    }

    fn point(&self, i: usize) -> ([f32; 2], [f32; 2]) {
        ([self.px[i], self.py[i]], [self.qx[i], self.qy[i]])
    }

    /// MSAC cost (residuals truncated at `th2`) and inlier count of `m`
    /// over the real pairs; stops early once the cost exceeds `bound`.
    fn score(&self, m: &Similarity, th2: f32, bound: f32) -> (f32, usize) {
        let mut cost = [0.0f32; LANES];
        let mut count = [0.0f32; LANES];
        for (k, ([px, py, qx, qy], _)) in self.blocks().enumerate() {
            for l in 0..LANES {
                let ex = m.a * px[l] - m.b * py[l] + m.tx - qx[l];
                let ey = m.b * px[l] + m.a * py[l] + m.ty - qy[l];
                let r2 = ex * ex + ey * ey;
                cost[l] += r2.min(th2);
                count[l] += if r2 < th2 { 1.0 } else { 0.0 };
            }
            if k % 16 == 15 && cost.iter().sum::<f32>() > bound {
                return (f32::INFINITY, 0);
            }
        }
        // Padding pairs are outliers of every model: each added `th2`.
        let padding = (self.weight.len() - self.len) as f32;
        (
            cost.iter().sum::<f32>() - padding * th2,
            count.iter().sum::<f32>() as usize,
        )
    }

    /// Sets the weights to the inliers of `m` and, in the same pass,
    /// gathers what the least-squares refit on them needs.
    fn mark(&mut self, m: &Similarity, th2: f32) -> Marked {
        let mut acc = [[0.0f32; LANES]; MOMENTS + 1];
        let columns = self
            .px
            .chunks_exact(LANES)
            .zip(self.py.chunks_exact(LANES))
            .zip(self.qx.chunks_exact(LANES).zip(self.qy.chunks_exact(LANES)));
        for (((px, py), (qx, qy)), w) in columns.zip(self.weight.chunks_exact_mut(LANES)) {
            for l in 0..LANES {
                let (x, y, u, v) = (px[l], py[l], qx[l], qy[l]);
                let ex = m.a * x - m.b * y + m.tx - u;
                let ey = m.b * x + m.a * y + m.ty - v;
                let r2 = ex * ex + ey * ey;
                let wl = if r2 < th2 { 1.0 } else { 0.0 };
                w[l] = wl;
                acc[0][l] += wl;
                acc[1][l] += wl * x;
                acc[2][l] += wl * y;
                acc[3][l] += wl * u;
                acc[4][l] += wl * v;
                acc[5][l] += wl * (u * x + v * y);
                acc[6][l] += wl * (v * x - u * y);
                acc[7][l] += wl * (x * x + y * y);
                acc[8][l] += wl * r2;
            }
        }
        let sums = acc.map(|s| s.iter().sum::<f32>());
        Marked {
            inliers: sums[0] as usize,
            ss: sums[MOMENTS],
            moments: core::array::from_fn(|i| sums[i]),
        }
    }

    /// One round of the quantization-aware translation refit: moves every
    /// target to the point of its box `q ± half_step` (per component)
    /// nearest to the prediction of `m`, then returns the translation that
    /// best maps the weighted points onto the moved targets with the
    /// rotation and scale of `m`.
    fn box_translation(&self, m: &Similarity, half_step: f32) -> Option<[f32; 2]> {
        let (mut sw, mut sx, mut sy) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
        for ([px, py, qx, qy], w) in self.blocks() {
            for l in 0..LANES {
                let (rx, ry) = (m.a * px[l] - m.b * py[l], m.b * px[l] + m.a * py[l]);
                let tx = qx[l] + (rx + m.tx - qx[l]).clamp(-half_step, half_step);
                let ty = qy[l] + (ry + m.ty - qy[l]).clamp(-half_step, half_step);
                sw[l] += w[l];
                sx[l] += w[l] * (tx - rx);
                sy[l] += w[l] * (ty - ry);
            }
        }
        let n: f32 = sw.iter().sum();
        (n >= 1.0).then(|| [sx.iter().sum::<f32>() / n, sy.iter().sum::<f32>() / n])
    }
}

/// Sums over the inliers for the least-squares refit: count, Σx, Σy, Σu,
/// Σv, Σ(ux + vy), Σ(vx − uy), Σ(x² + y²) for pairs (x, y) → (u, v).
const MOMENTS: usize = 8;

/// Inliers of a model and their moments, from [`Pairs::mark`].
#[derive(Clone, Copy, Debug)]
struct Marked {
    inliers: usize,
    /// Sum of the inliers' squared residuals.
    ss: f32,
    moments: [f32; MOMENTS],
}

impl Marked {
    /// Least-squares similarity of the inliers (centred moments; the
    /// points are about the principal point, so the raw sums lose nothing
    /// in f32). `None` for fewer than two distinct points.
    fn refit(&self) -> Option<Similarity> {
        let [sw, spx, spy, sqx, sqy, sre, sim, spp] = self.moments;
        if sw < 2.0 {
            return None;
        }
        let (mpx, mpy, mqx, mqy) = (spx / sw, spy / sw, sqx / sw, sqy / sw);
        let re = sre - sw * (mqx * mpx + mqy * mpy);
        let im = sim - sw * (mqy * mpx - mqx * mpy);
        let pp = spp - sw * (mpx * mpx + mpy * mpy);
        if pp <= MIN_SAMPLE_SEPARATION * MIN_SAMPLE_SEPARATION {
            return None;
        }
        let (a, b) = (re / pp, im / pp);
        Some(Similarity {
            a,
            b,
            tx: mqx - (a * mpx - b * mpy),
            ty: mqy - (b * mpx + a * mpy),
        })
    }
}

/// The robust estimator with its scratch space (create once, reuse).
#[derive(Clone, Debug)]
pub struct Ransac {
    config: RansacConfig,
    pairs: Pairs,
}

impl Ransac {
    /// An estimator with the given settings.
    pub fn new(config: RansacConfig) -> Self {
        Self {
            config,
            pairs: Pairs::default(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &RansacConfig {
        &self.config
    }

    /// Whether pair `i` is an inlier of the last successful fit.
    pub fn is_inlier(&self, i: usize) -> bool {
        i < self.pairs.len && self.pairs.weight[i] > 0.0
    }

    /// Fits `q ≈ s·R·p + t` robustly. `None` with fewer than two pairs, when
    /// no sample gives a model, or when the refit degenerates. Pairs beyond
    /// [`MAX_VECTORS`] are ignored.
    pub fn fit(&mut self, p: &[[f32; 2]], q: &[[f32; 2]]) -> Option<Fit> {
        self.clear();
        for (a, b) in p.iter().zip(q) {
            if !self.push(*a, *b) {
                break;
            }
        }
        self.fit_pushed()
    }

    /// Removes the pairs pushed so far.
    pub fn clear(&mut self) {
        self.pairs.clear();
    }

    /// Adds a pair `p → q` for [`Ransac::fit_pushed`]; `false` when full.
    pub fn push(&mut self, p: [f32; 2], q: [f32; 2]) -> bool {
        self.pairs.push(p, q)
    }

    /// Number of pairs pushed.
    pub fn len(&self) -> usize {
        self.pairs.len
    }

    /// Whether no pair was pushed.
    pub fn is_empty(&self) -> bool {
        self.pairs.len == 0
    }

    /// [`Ransac::fit`] on the pairs pushed since the last [`Ransac::clear`].
    pub fn fit_pushed(&mut self) -> Option<Fit> {
        let n = self.pairs.len;
        if n < 2 {
            return None;
        }
        self.pairs.pad();
        let th2 = self.config.threshold * self.config.threshold;
        let (mut model, iterations) = self.search(th2)?;
        let mut marked = self.pairs.mark(&model, th2);
        for _ in 0..self.config.refinements {
            let Some(refit) = marked.refit() else {
                break;
            };
            let refit_marked = self.pairs.mark(&refit, th2);
            if refit_marked.inliers < 2 {
                // Keep the previous model's inliers.
                self.pairs.mark(&model, th2);
                break;
            }
            let converged = refit_marked.inliers == marked.inliers;
            (model, marked) = (refit, refit_marked);
            if converged {
                break;
            }
        }
        let (inliers, ss) = (marked.inliers, marked.ss);
        if let Some(half_step) = self.config.quantization {
            model = self.dequantize(model, half_step);
        }
        Some(Fit {
            model,
            inliers,
            total: n,
            iterations,
            rms: libm::sqrtf(ss / inliers.max(1) as f32),
        })
    }

    /// Quantization-aware refinement of the translation on the inliers:
    /// each measured target only says the true one lies within
    /// `± half_step`. Alternately moves the targets to the nearest point of
    /// their box and refits the translation, which walks it into the set
    /// consistent with every box. Where the true displacement varies over
    /// the field (lens distortion, perspective, rotation) the boxes pin the
    /// translation down below the step size, removing part of the bias
    /// rounding leaves in a plain least-squares fit. Rotation and scale
    /// stay with the plain fit: measured on the simulated rig, refining
    /// them this way made them worse.
    fn dequantize(&self, mut model: Similarity, half_step: f32) -> Similarity {
        for _ in 0..self.config.quantization_rounds {
            match self.pairs.box_translation(&model, half_step) {
                // Only the translation: rotation and scale stay with the
                // plain fit, which is the less biased for them.
                Some(t) => {
                    let step = libm::fabsf(t[0] - model.tx) + libm::fabsf(t[1] - model.ty);
                    (model.tx, model.ty) = (t[0], t[1]);
                    if step < DEQUANTIZE_TOLERANCE {
                        break;
                    }
                }
                None => break,
            }
        }
        model
    }

    /// Hypothesis search; returns the best minimal model by truncated
    /// quadratic cost (MSAC) and the number of samples drawn.
    fn search(&self, th2: f32) -> Option<(Similarity, u32)> {
        let n = self.pairs.len;
        let mut rng = SplitMix64::new(self.config.seed);
        let min_sep2 = self.config.min_separation * self.config.min_separation;
        let cap = self.config.max_iterations.max(1);
        let mut best: Option<(Similarity, f32)> = None;
        let mut needed = cap;
        let mut drawn = 0;
        while drawn < needed {
            drawn += 1;
            let (i, j) = (rng.below(n), rng.below(n));
            let ((p1, q1), (p2, q2)) = (self.pairs.point(i), self.pairs.point(j));
            let (dx, dy) = (p1[0] - p2[0], p1[1] - p2[1]);
            if i == j || dx * dx + dy * dy < min_sep2 {
                continue;
            }
            let Some(model) = Similarity::from_two_points(p1, p2, q1, q2) else {
                continue;
            };
            let bound = best.map_or(f32::INFINITY, |(_, c)| c);
            let (cost, inliers) = self.pairs.score(&model, th2, bound);
            if cost < bound {
                best = Some((model, cost));
                let ratio = inliers as f32 / n as f32;
                needed = required_iterations(self.config.confidence, ratio, cap);
            }
        }
        best.map(|(m, _)| (m, drawn))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// 30×30 grid of ideal-pixel points around the centre, `truth` applied,
    /// with a fraction of pairs replaced by random outliers and ±`noise` px.
    fn field(
        truth: &Similarity,
        outlier_every: usize,
        noise: f32,
        seed: u64,
    ) -> (std::vec::Vec<[f32; 2]>, std::vec::Vec<[f32; 2]>) {
        let mut rng = SplitMix64::new(seed);
        let mut uniform = move || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
        let (mut p, mut q) = (std::vec::Vec::new(), std::vec::Vec::new());
        for k in 0..900 {
            let pt = [
                (k % 30) as f32 * 16.0 - 232.0,
                (k / 30) as f32 * 16.0 - 232.0,
            ];
            let mut m = truth.apply(pt);
            if outlier_every > 0 && k % outlier_every == 0 {
                m = [m[0] + 80.0 * uniform(), m[1] + 80.0 * uniform()];
            } else {
                m = [
                    m[0] + 2.0 * noise * uniform(),
                    m[1] + 2.0 * noise * uniform(),
                ];
            }
            p.push(pt);
            q.push(m);
        }
        (p, q)
    }

    #[test]
    fn iteration_count_follows_the_formula() {
        // ω = 0.8: log(0.01)/log(0.36) = 4.51 → 5.
        assert_eq!(required_iterations(0.99, 0.8, 1000), 5);
        assert_eq!(required_iterations(0.99, 0.5, 1000), 17);
        assert_eq!(required_iterations(0.99, 0.05, 100), 100);
        assert_eq!(required_iterations(0.99, 1.0, 100), 1);
    }

    #[test]
    fn finds_the_transform_among_outliers() {
        let truth = Similarity::from_parts(1.01, 0.03, [5.3, -2.7]);
        let (p, q) = field(&truth, 5, 0.0, 7);
        let mut ransac = Ransac::new(RansacConfig::default());
        let fit = ransac.fit(&p, &q).unwrap();
        assert!((fit.model.tx - truth.tx).abs() < 1e-3 && (fit.model.ty - truth.ty).abs() < 1e-3);
        assert!((fit.model.angle() - 0.03).abs() < 1e-5);
        assert!(fit.inliers >= 720 && fit.inliers <= 725, "{}", fit.inliers);
        assert!((0..900).step_by(5).filter(|&i| ransac.is_inlier(i)).count() < 5);
        assert_eq!(
            (0..900).filter(|&i| ransac.is_inlier(i)).count(),
            fit.inliers
        );
    }

    #[test]
    fn quantized_vectors_give_sub_step_translation() {
        // CME-like: the previous-frame points come rounded to 2-px steps of
        // displacement; a slight scale change spreads the displacements so
        // the rounding differs across the field.
        let (mut plain_err, mut aware_err) = (0.0, 0.0);
        for k in 0..40 {
            let t = [3.3 + 0.05 * k as f32, -1.7 + 0.03 * k as f32];
            let truth = Similarity::from_parts(1.006, 0.0, t);
            let (mut p, mut q) = (std::vec::Vec::new(), std::vec::Vec::new());
            for i in 0..900 {
                let c = [
                    (i % 30) as f32 * 16.0 - 232.0,
                    (i / 30) as f32 * 16.0 - 232.0,
                ];
                let exact = truth.apply_inverse(c).unwrap();
                let step = |d: f32| (d / 2.0).round() * 2.0;
                p.push([c[0] + step(exact[0] - c[0]), c[1] + step(exact[1] - c[1])]);
                q.push(c);
            }
            let fit = |quantization| {
                let config = RansacConfig {
                    quantization,
                    ..RansacConfig::default()
                };
                let m = Ransac::new(config).fit(&p, &q).unwrap().model;
                (m.tx - t[0]).hypot(m.ty - t[1])
            };
            plain_err += fit(None);
            aware_err += fit(Some(1.0));
        }
        assert!(
            aware_err < 0.9 * plain_err,
            "aware {aware_err} vs plain {plain_err}"
        );
    }

    #[test]
    fn same_seed_same_result() {
        let truth = Similarity::from_parts(0.99, -0.02, [1.0, 9.0]);
        let (p, q) = field(&truth, 3, 1.0, 11);
        let mut a = Ransac::new(RansacConfig::default());
        let mut b = Ransac::new(RansacConfig::default());
        assert_eq!(a.fit(&p, &q), b.fit(&p, &q));
    }

    #[test]
    fn too_few_pairs_fail() {
        let mut ransac = Ransac::new(RansacConfig::default());
        assert!(ransac.fit(&[[0.0, 0.0]], &[[1.0, 1.0]]).is_none());
        // Two coincident points cannot give a model.
        assert!(ransac.fit(&[[0.0, 0.0]; 2], &[[1.0, 1.0]; 2]).is_none());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn recovers_random_transforms_with_noise_and_outliers(
            scale in 0.9f32..1.1,
            angle in -0.2f32..0.2,
            tx in -40.0f32..40.0,
            ty in -40.0f32..40.0,
            outlier_every in 2usize..10,
            seed in 0u64..1000,
        ) {
            let truth = Similarity::from_parts(scale, angle, [tx, ty]);
            let (p, q) = field(&truth, outlier_every, 1.0, seed);
            let mut ransac = Ransac::new(RansacConfig { seed, ..RansacConfig::default() });
            let fit = ransac.fit(&p, &q).unwrap();
            prop_assert!((fit.model.tx - tx).abs() < 0.15, "tx {} vs {}", fit.model.tx, tx);
            prop_assert!((fit.model.ty - ty).abs() < 0.15, "ty {} vs {}", fit.model.ty, ty);
            prop_assert!((fit.model.scale() - scale).abs() < 1e-3);
            prop_assert!((fit.model.angle() - angle).abs() < 1e-3);
        }
    }
}
