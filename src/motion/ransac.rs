//! Robust similarity fit: 2-point RANSAC with an adaptive iteration count,
//! then least-squares refits on the inliers. Deterministic for a seed and
//! free of heap allocation (the inlier mask is a fixed-capacity buffer).

use heapless::Vec;

use super::similarity::Similarity;
use crate::flow::MAX_VECTORS;

/// RANSAC settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacConfig {
    /// Inlier distance (same unit as the points; ideal pixels in the pipeline).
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
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            threshold: 2.5,
            confidence: 0.99,
            max_iterations: 200,
            refinements: 3,
            min_separation: 32.0,
            seed: 0x5eed_f10e,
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

/// The robust estimator with its scratch space (create once, reuse).
#[derive(Clone, Debug)]
pub struct Ransac {
    config: RansacConfig,
    mask: Vec<bool, MAX_VECTORS>,
}

impl Ransac {
    /// An estimator with the given settings.
    pub fn new(config: RansacConfig) -> Self {
        Self {
            config,
            mask: Vec::new(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &RansacConfig {
        &self.config
    }

    /// Inlier flags of the last successful fit, one per pair.
    pub fn inlier_mask(&self) -> &[bool] {
        &self.mask
    }

    /// Fits `q ≈ s·R·p + t` robustly. `None` with fewer than two pairs, when
    /// no sample gives a model, or when the refit degenerates. Pairs beyond
    /// [`MAX_VECTORS`] are ignored.
    pub fn fit(&mut self, p: &[[f32; 2]], q: &[[f32; 2]]) -> Option<Fit> {
        let n = p.len().min(q.len()).min(MAX_VECTORS);
        let (p, q) = (&p[..n], &q[..n]);
        if n < 2 {
            return None;
        }
        let th2 = self.config.threshold * self.config.threshold;
        let (best, iterations) = self.search(p, q, th2)?;
        let mut model = best;
        let mut inliers = self.mark_inliers(&model, p, q, th2);
        for _ in 0..self.config.refinements {
            let Some(refit) = Similarity::fit_least_squares(p, q, Some(&self.mask)) else {
                break;
            };
            let count = self.mark_inliers(&refit, p, q, th2);
            if count < 2 {
                break;
            }
            let converged = count == inliers && refit == model;
            model = refit;
            inliers = count;
            if converged {
                break;
            }
        }
        let inliers = self.mark_inliers(&model, p, q, th2);
        let ss: f32 = (0..n)
            .filter(|&i| self.mask[i])
            .map(|i| model.residual2(p[i], q[i]))
            .sum();
        Some(Fit {
            model,
            inliers,
            total: n,
            iterations,
            rms: libm::sqrtf(ss / inliers.max(1) as f32),
        })
    }

    /// Hypothesis search; returns the best minimal model by truncated
    /// quadratic cost (MSAC) and the number of samples drawn.
    fn search(&self, p: &[[f32; 2]], q: &[[f32; 2]], th2: f32) -> Option<(Similarity, u32)> {
        let n = p.len();
        let mut rng = SplitMix64::new(self.config.seed);
        let min_sep2 = self.config.min_separation * self.config.min_separation;
        let mut best: Option<(Similarity, f32)> = None;
        let mut needed = self.config.max_iterations.max(1);
        let mut drawn = 0;
        while drawn < needed {
            drawn += 1;
            let i = rng.below(n);
            let j = rng.below(n);
            let (dx, dy) = (p[i][0] - p[j][0], p[i][1] - p[j][1]);
            if i == j || dx * dx + dy * dy < min_sep2 {
                continue;
            }
            let Some(model) = Similarity::from_two_points(p[i], p[j], q[i], q[j]) else {
                continue;
            };
            let (cost, inliers) = score(&model, p, q, th2);
            if best.is_none_or(|(_, c)| cost < c) {
                best = Some((model, cost));
                let ratio = inliers as f32 / n as f32;
                let cap = self.config.max_iterations.max(1);
                needed = required_iterations(self.config.confidence, ratio, cap);
            }
        }
        best.map(|(m, _)| (m, drawn))
    }

    /// Sets the mask to the pairs within the threshold; returns their count.
    fn mark_inliers(
        &mut self,
        model: &Similarity,
        p: &[[f32; 2]],
        q: &[[f32; 2]],
        th2: f32,
    ) -> usize {
        self.mask.clear();
        let mut count = 0;
        for (a, b) in p.iter().zip(q) {
            let inlier = model.residual2(*a, *b) < th2;
            count += usize::from(inlier);
            // Capacity is MAX_VECTORS and `p` was truncated to it.
            let _ = self.mask.push(inlier);
        }
        count
    }
}

/// MSAC cost (sum of residuals truncated at the threshold) and inlier count.
fn score(model: &Similarity, p: &[[f32; 2]], q: &[[f32; 2]], th2: f32) -> (f32, usize) {
    let mut cost = 0.0;
    let mut inliers = 0;
    for (a, b) in p.iter().zip(q) {
        let r2 = model.residual2(*a, *b);
        if r2 < th2 {
            cost += r2;
            inliers += 1;
        } else {
            cost += th2;
        }
    }
    (cost, inliers)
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
        assert!(
            ransac
                .inlier_mask()
                .iter()
                .step_by(5)
                .filter(|&&m| m)
                .count()
                < 5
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
