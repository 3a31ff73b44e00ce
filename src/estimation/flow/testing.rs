//! Synthetic frame pairs with known motion for the estimators' tests.

use alloc::vec::Vec;

use super::{ExpectedMotion, FlowEstimator, MotionField, Payload};

/// A rigid image motion: the point `p` of the current frame was at
/// `R(angle)·(p − c) + c + shift` in the previous one, `c` the centre.
#[derive(Clone, Copy, Debug)]
pub struct Motion {
    /// Rotation about the frame centre, rad.
    pub angle: f64,
    /// Translation, px.
    pub shift: [f64; 2],
}

impl Motion {
    /// A pure translation.
    pub fn shift(shift: [f64; 2]) -> Self {
        Self { angle: 0.0, shift }
    }

    /// A rotation and a translation.
    pub fn rotation(angle: f64, shift: [f64; 2]) -> Self {
        Self { angle, shift }
    }

    /// Where the current frame's `p` was in the previous frame.
    pub fn prev_of(&self, p: [f64; 2], centre: [f64; 2]) -> [f64; 2] {
        let (s, c) = libm::sincos(self.angle);
        let (dx, dy) = (p[0] - centre[0], p[1] - centre[1]);
        [
            c * dx - s * dy + centre[0] + self.shift[0],
            s * dx + c * dy + centre[1] + self.shift[1],
        ]
    }
}

/// A smooth, aperiodic ground pattern: a sum of sinusoids with
/// wavelengths of 5–40 px in scattered directions.
pub fn texture(x: f64, y: f64) -> f64 {
    let mut s = 0x2545_f491_u32;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        f64::from(s) / f64::from(u32::MAX)
    };
    let mut v = 128.0;
    for _ in 0..14 {
        let wavelength = 5.0 + 35.0 * next();
        let dir = core::f64::consts::TAU * next();
        let phase = core::f64::consts::TAU * next();
        let k = core::f64::consts::TAU / wavelength;
        let (sd, cd) = libm::sincos(dir);
        v += 14.0 * libm::sin(k * (cd * x + sd * y) + phase);
    }
    v
}

/// The previous and current frame of `motion` (`width × height`, 8 bits).
pub fn shifted_pair(width: usize, height: usize, motion: Motion) -> (Vec<u8>, Vec<u8>) {
    pair_of(width, height, motion, texture)
}

/// The previous and current frame of `motion` over the ground `pattern`.
pub fn pair_of(
    width: usize,
    height: usize,
    motion: Motion,
    pattern: impl Fn(f64, f64) -> f64,
) -> (Vec<u8>, Vec<u8>) {
    let centre = centre(width, height);
    let gray = |v: f64| libm::round(v).clamp(0.0, 255.0) as u8;
    let mut prev = Vec::with_capacity(width * height);
    let mut cur = Vec::with_capacity(width * height);
    let inverse = inverse(motion);
    for y in 0..height {
        for x in 0..width {
            let p = [x as f64, y as f64];
            cur.push(gray(pattern(p[0], p[1])));
            // The previous frame at q shows what the current one shows at
            // the point that moved to q.
            let q = inverse.prev_of(p, centre);
            prev.push(gray(pattern(q[0], q[1])));
        }
    }
    (prev, cur)
}

/// The field `flow` gives for the pair `prev`, `cur` (`width × height` luma).
pub fn field_of_pair(
    flow: &mut dyn FlowEstimator,
    prev: &[u8],
    cur: &[u8],
    width: usize,
    height: usize,
) -> MotionField {
    let mut field = MotionField::new(0, 0);
    for frame in [prev, cur] {
        let payload = Payload::Luma {
            pixels: frame,
            width: width as u32,
            height: height as u32,
        };
        flow.estimate(payload, &mut field).unwrap();
    }
    field
}

/// [`error_stats`] of `flow` on a `width × height` pair of `motion`:
/// from zero, then with the motion expected `error` px off.
pub fn without_and_with_expectation(
    flow: &mut dyn FlowEstimator,
    motion: Motion,
    (width, height): (usize, usize),
    error: [f64; 2],
    tolerance: f64,
) -> [(f64, f64); 2] {
    let (prev, cur) = shifted_pair(width, height, motion);
    let blind = field_of_pair(flow, &prev, &cur, width, height);
    flow.expect(Some(expected(motion, width, height, error)));
    let guided = field_of_pair(flow, &prev, &cur, width, height);
    [blind, guided].map(|field| error_stats(&field, motion, tolerance))
}

/// What a caller would expect for `motion` in a `width × height` frame,
/// its offset `error` px off.
fn expected(motion: Motion, width: usize, height: usize, error: [f64; 2]) -> ExpectedMotion {
    let c = centre(width, height);
    let (s, k) = libm::sincos(motion.angle);
    ExpectedMotion {
        centre: [c[0] as f32, c[1] as f32],
        offset: [
            (motion.shift[0] + error[0]) as f32,
            (motion.shift[1] + error[1]) as f32,
        ],
        linear: [[(k - 1.0) as f32, -s as f32], [s as f32, (k - 1.0) as f32]],
    }
}

/// The motion undoing `m`.
fn inverse(m: Motion) -> Motion {
    let (s, c) = libm::sincos(-m.angle);
    let t = m.shift;
    Motion {
        angle: -m.angle,
        shift: [-(c * t[0] - s * t[1]), -(s * t[0] + c * t[1])],
    }
}

fn centre(width: usize, height: usize) -> [f64; 2] {
    [(width as f64 - 1.0) * 0.5, (height as f64 - 1.0) * 0.5]
}

/// Median distance between the field's `prev` points and the true ones,
/// and the share of vectors within `tolerance` px.
pub fn error_stats(field: &MotionField, motion: Motion, tolerance: f64) -> (f64, f64) {
    let centre = centre(field.width as usize, field.height as usize);
    let mut errors: Vec<f64> = field
        .vectors
        .iter()
        .map(|v| {
            let truth = motion.prev_of([f64::from(v.cur[0]), f64::from(v.cur[1])], centre);
            libm::hypot(
                f64::from(v.prev[0]) - truth[0],
                f64::from(v.prev[1]) - truth[1],
            )
        })
        .collect();
    if errors.is_empty() {
        return (f64::INFINITY, 0.0);
    }
    errors.sort_by(f64::total_cmp);
    let within = errors.iter().filter(|&&e| e <= tolerance).count();
    (
        errors[errors.len() / 2],
        within as f64 / errors.len() as f64,
    )
}
