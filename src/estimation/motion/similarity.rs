//! 4-DOF similarity transforms `q = s·R(φ)·p + t` between point sets.
//!
//! Points are treated as complex numbers: `q = a·p + t` with `a = s·e^{iφ}`,
//! which makes both the 2-point minimal solver and the least-squares fit
//! closed-form.

/// Closest two sample points may be for the minimal solver (same unit as
/// the points); closer pairs make the rotation and scale ill-conditioned.
pub const MIN_SAMPLE_SEPARATION: f32 = 1e-3;

/// `q = [a −b; b a]·p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    /// `s·cos φ`.
    pub a: f32,
    /// `s·sin φ`.
    pub b: f32,
    /// Translation x.
    pub tx: f32,
    /// Translation y.
    pub ty: f32,
}

impl Default for Similarity {
    fn default() -> Self {
        Self::identity()
    }
}

impl Similarity {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            a: 1.0,
            b: 0.0,
            tx: 0.0,
            ty: 0.0,
        }
    }

    /// Builds a transform from scale, rotation angle (rad) and translation.
    pub fn from_parts(scale: f32, angle: f32, t: [f32; 2]) -> Self {
        Self {
            a: scale * libm::cosf(angle),
            b: scale * libm::sinf(angle),
            tx: t[0],
            ty: t[1],
        }
    }

    /// Maps a point.
    pub fn apply(&self, p: [f32; 2]) -> [f32; 2] {
        [
            self.a * p[0] - self.b * p[1] + self.tx,
            self.b * p[0] + self.a * p[1] + self.ty,
        ]
    }

    /// Inverse-maps a point (`None` for a degenerate transform).
    pub fn apply_inverse(&self, q: [f32; 2]) -> Option<[f32; 2]> {
        let det = self.a * self.a + self.b * self.b;
        if det <= f32::MIN_POSITIVE {
            return None;
        }
        let (x, y) = (q[0] - self.tx, q[1] - self.ty);
        Some([
            (self.a * x + self.b * y) / det,
            (-self.b * x + self.a * y) / det,
        ])
    }

    /// Scale factor `s`.
    pub fn scale(&self) -> f32 {
        libm::hypotf(self.a, self.b)
    }

    /// Rotation angle `φ` (rad), positive from +x towards +y, i.e. about +z
    /// of the camera frame (z into the scene).
    pub fn angle(&self) -> f32 {
        libm::atan2f(self.b, self.a)
    }

    /// Squared distance between `apply(p)` and `q`.
    pub fn residual2(&self, p: [f32; 2], q: [f32; 2]) -> f32 {
        let m = self.apply(p);
        let (dx, dy) = (m[0] - q[0], m[1] - q[1]);
        dx * dx + dy * dy
    }

    /// The exact transform taking `p1 → q1` and `p2 → q2`; `None` when the
    /// two source points (almost) coincide.
    pub fn from_two_points(p1: [f32; 2], p2: [f32; 2], q1: [f32; 2], q2: [f32; 2]) -> Option<Self> {
        let (dpx, dpy) = (p2[0] - p1[0], p2[1] - p1[1]);
        let (dqx, dqy) = (q2[0] - q1[0], q2[1] - q1[1]);
        let norm = dpx * dpx + dpy * dpy;
        if norm < MIN_SAMPLE_SEPARATION * MIN_SAMPLE_SEPARATION {
            return None;
        }
        // a = dq / dp (complex division).
        let a = (dqx * dpx + dqy * dpy) / norm;
        let b = (dqy * dpx - dqx * dpy) / norm;
        Some(Self {
            a,
            b,
            tx: q1[0] - (a * p1[0] - b * p1[1]),
            ty: q1[1] - (b * p1[0] + a * p1[1]),
        })
    }

    /// Least-squares transform minimising `Σ |a·p + t − q|²` over the pairs
    /// selected by `mask` (all pairs when `mask` is `None`). `None` with
    /// fewer than two distinct points.
    pub fn fit_least_squares(
        p: &[[f32; 2]],
        q: &[[f32; 2]],
        mask: Option<&[bool]>,
    ) -> Option<Self> {
        let selected = |i: usize| mask.is_none_or(|m| m.get(i).copied().unwrap_or(false));
        let n_pairs = p.len().min(q.len());
        let (mut n, mut sp, mut sq) = (0usize, [0.0f64; 2], [0.0f64; 2]);
        for i in (0..n_pairs).filter(|&i| selected(i)) {
            n += 1;
            sp[0] += f64::from(p[i][0]);
            sp[1] += f64::from(p[i][1]);
            sq[0] += f64::from(q[i][0]);
            sq[1] += f64::from(q[i][1]);
        }
        if n < 2 {
            return None;
        }
        let nf = n as f64;
        let mp = [sp[0] / nf, sp[1] / nf];
        let mq = [sq[0] / nf, sq[1] / nf];
        let (mut re, mut im, mut pp) = (0.0f64, 0.0f64, 0.0f64);
        for i in (0..n_pairs).filter(|&i| selected(i)) {
            let (px, py) = (f64::from(p[i][0]) - mp[0], f64::from(p[i][1]) - mp[1]);
            let (qx, qy) = (f64::from(q[i][0]) - mq[0], f64::from(q[i][1]) - mq[1]);
            re += qx * px + qy * py;
            im += qy * px - qx * py;
            pp += px * px + py * py;
        }
        let min_sep = f64::from(MIN_SAMPLE_SEPARATION);
        if pp <= min_sep * min_sep {
            return None;
        }
        let (a, b) = (re / pp, im / pp);
        Some(Self {
            a: a as f32,
            b: b as f32,
            tx: (mq[0] - (a * mp[0] - b * mp[1])) as f32,
            ty: (mq[1] - (b * mp[0] + a * mp[1])) as f32,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Similarity, b: &Similarity, tol: f32) -> bool {
        (a.a - b.a).abs() < tol
            && (a.b - b.b).abs() < tol
            && (a.tx - b.tx).abs() < tol * 100.0
            && (a.ty - b.ty).abs() < tol * 100.0
    }

    #[test]
    fn parts_round_trip() {
        let s = Similarity::from_parts(1.05, -0.3, [4.0, -2.0]);
        assert!((s.scale() - 1.05).abs() < 1e-6);
        assert!((s.angle() + 0.3).abs() < 1e-6);
        let p = [12.0, -7.0];
        let back = s.apply_inverse(s.apply(p)).unwrap();
        assert!((back[0] - p[0]).abs() < 1e-4 && (back[1] - p[1]).abs() < 1e-4);
    }

    #[test]
    fn minimal_solver_is_exact() {
        let truth = Similarity::from_parts(0.97, 0.12, [-13.0, 8.5]);
        let (p1, p2) = ([-100.0, 40.0], [60.0, -150.0]);
        let s = Similarity::from_two_points(p1, p2, truth.apply(p1), truth.apply(p2)).unwrap();
        assert!(close(&s, &truth, 1e-5), "{s:?} vs {truth:?}");
        assert!(Similarity::from_two_points(p1, p1, p1, p2).is_none());
    }

    #[test]
    fn least_squares_recovers_the_transform_and_respects_the_mask() {
        let truth = Similarity::from_parts(1.02, -0.05, [3.0, 1.5]);
        let mut p = Vec::new();
        let mut q = Vec::new();
        let mut mask = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                let pt = [i as f32 * 30.0 - 135.0, j as f32 * 30.0 - 135.0];
                p.push(pt);
                let outlier = (i + j) % 7 == 0;
                let mut m = truth.apply(pt);
                if outlier {
                    m[0] += 40.0;
                }
                q.push(m);
                mask.push(!outlier);
            }
        }
        let fit = Similarity::fit_least_squares(&p, &q, Some(&mask)).unwrap();
        assert!(close(&fit, &truth, 1e-5), "{fit:?}");
        let polluted = Similarity::fit_least_squares(&p, &q, None).unwrap();
        assert!((polluted.tx - truth.tx).abs() > 1.0);
        assert!(Similarity::fit_least_squares(&p[..1], &q[..1], None).is_none());
    }
}
