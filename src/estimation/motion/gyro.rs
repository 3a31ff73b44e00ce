//! Gyro integration over a frame interval and derotation of image points.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

use crate::estimation::time::Micros;
use crate::estimation::GyroSample;

/// The camera rotation over one frame interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IntervalRotation {
    /// Integral of the rates over the interval, about x, y, z (rad).
    pub angle: [f32; 3],
    /// Orientation of the camera at the end of the interval relative to the
    /// start (`C_cur = C_prev · rotation`, body-frame composition).
    pub rotation: UnitQuaternion<f32>,
}

impl IntervalRotation {
    /// No rotation.
    pub fn identity() -> Self {
        Self {
            angle: [0.0; 3],
            rotation: UnitQuaternion::identity(),
        }
    }
}

/// Rate at time `t`: linear interpolation between the neighbouring samples,
/// the edge sample's rate outside the covered span.
fn rate_at(gyro: &[GyroSample], t: Micros) -> Vector3<f32> {
    let after = gyro.partition_point(|s| s.t_us <= t);
    let sample = |i: usize| Vector3::from(gyro[i].rate);
    if after == 0 {
        return sample(0);
    }
    if after == gyro.len() {
        return sample(gyro.len() - 1);
    }
    let (a, b) = (&gyro[after - 1], &gyro[after]);
    let span = b.t_us.saturating_sub(a.t_us);
    if span == 0 {
        return sample(after);
    }
    let w = (t - a.t_us) as f32 / span as f32;
    sample(after - 1) * (1.0 - w) + sample(after) * w
}

/// Integrates the gyro rates minus `bias` (rad/s) over exactly `[t0, t1]`.
///
/// `gyro` must be sorted by time and should cover the interval; the rates
/// are interpolated linearly at the interval ends and between samples, and
/// held constant for at most `max_extrapolation_us` beyond the first/last
/// sample. Returns `None` without samples, for an empty or reversed
/// interval, or when the samples do not cover it within that margin.
pub fn integrate(
    gyro: &[GyroSample],
    t0: Micros,
    t1: Micros,
    max_extrapolation_us: Micros,
    bias: [f32; 3],
) -> Option<IntervalRotation> {
    let (first, last) = (gyro.first()?, gyro.last()?);
    if t1 <= t0
        || first.t_us > t0.saturating_add(max_extrapolation_us)
        || last.t_us.saturating_add(max_extrapolation_us) < t1
    {
        return None;
    }
    let mut angle = Vector3::zeros();
    let mut rotation = Quaternion::identity();
    let bias = Vector3::from(bias);
    let mut t_a = t0;
    let mut rate_a = rate_at(gyro, t0) - bias;
    let start = gyro.partition_point(|s| s.t_us <= t0);
    let inner = gyro[start..].iter().take_while(|s| s.t_us < t1);
    for (t_b, rate_b) in inner
        .map(|s| (s.t_us, Vector3::from(s.rate) - bias))
        .chain(core::iter::once((t1, rate_at(gyro, t1) - bias)))
    {
        let step = (rate_a + rate_b) * (0.5 * (t_b - t_a) as f32 * 1e-6);
        angle += step;
        rotation *= small_rotation(&step);
        t_a = t_b;
        rate_a = rate_b;
    }
    Some(IntervalRotation {
        angle: angle.into(),
        rotation: UnitQuaternion::from_quaternion(rotation),
    })
}

/// `exp(θ/2)` for a small rotation vector θ (one gyro sample period, well
/// under 0.1 rad): series to third order, not normalized (the caller
/// normalizes the product once).
fn small_rotation(theta: &Vector3<f32>) -> Quaternion<f32> {
    let t2 = theta.norm_squared();
    let w = 1.0 - t2 / 8.0;
    let v = theta * (0.5 - t2 / 48.0);
    Quaternion::new(w, v.x, v.y, v.z)
}

/// Splits `q = swing · twist`, with `twist` a rotation about the optical
/// axis z and `swing` a rotation about an axis in the x-y plane.
pub fn swing_twist(q: &UnitQuaternion<f32>) -> (UnitQuaternion<f32>, UnitQuaternion<f32>) {
    let raw = q.quaternion();
    let twist_raw = Quaternion::new(raw.w, 0.0, 0.0, raw.k);
    if twist_raw.norm() < 1e-9 {
        return (*q, UnitQuaternion::identity());
    }
    let twist = UnitQuaternion::from_quaternion(twist_raw);
    (q * twist.inverse(), twist)
}

/// Removes the image motion of the roll/pitch rotation from previous-frame
/// points, keeping the rotation about the optical axis (the yaw signal).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Derotation {
    /// Rotation matrix of the swing (roll/pitch part of the interval rotation).
    swing: Matrix3<f32>,
}

impl Derotation {
    /// Derotation for the interval rotation `r`.
    pub fn new(r: &IntervalRotation) -> Self {
        Self {
            swing: *swing_twist(&r.rotation).0.to_rotation_matrix().matrix(),
        }
    }

    /// No derotation.
    pub fn identity() -> Self {
        Self {
            swing: Matrix3::identity(),
        }
    }

    /// Maps a previous-frame point (normalized coordinates) to where it
    /// would appear had the camera only turned about its optical axis.
    pub fn apply(&self, prev: [f32; 2]) -> [f32; 2] {
        let ray = self.swing.tr_mul(&Vector3::new(prev[0], prev[1], 1.0));
        let inv_z = 1.0 / ray.z;
        [ray.x * inv_z, ray.y * inv_z]
    }

    /// Inverse of [`Derotation::apply`].
    pub fn undo(&self, derotated: [f32; 2]) -> [f32; 2] {
        let ray = self.swing * Vector3::new(derotated[0], derotated[1], 1.0);
        [ray.x / ray.z, ray.y / ray.z]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples(rate: impl Fn(f64) -> [f32; 3], t_end_us: u64, period_us: u64) -> Vec<GyroSample> {
        (0..=t_end_us / period_us)
            .map(|i| {
                let t = i * period_us;
                GyroSample {
                    t_us: t,
                    rate: rate(t as f64 * 1e-6),
                }
            })
            .collect()
    }

    #[test]
    fn constant_rate_integrates_exactly_over_a_partial_interval() {
        let gyro = samples(|_| [0.5, -1.0, 2.0], 100_000, 1250);
        let r = integrate(&gyro, 10_300, 43_633, 0, [0.0; 3]).unwrap();
        let dt = 33_333e-6;
        assert!((r.angle[0] - 0.5 * dt).abs() < 1e-6);
        assert!((r.angle[1] + dt).abs() < 1e-6);
        assert!((r.angle[2] - 2.0 * dt).abs() < 1e-6);
    }

    #[test]
    fn linear_ramp_is_interpolated_at_the_interval_ends() {
        // rate = 3·t: the integral from t0 to t1 is 1.5 (t1² − t0²), exact for
        // linear interpolation whatever the sample phase.
        let gyro = samples(|t| [3.0 * t as f32, 0.0, 0.0], 200_000, 1250);
        let (t0, t1) = (50_777u64, 84_111u64);
        let r = integrate(&gyro, t0, t1, 0, [0.0; 3]).unwrap();
        let (a, b) = (t0 as f64 * 1e-6, t1 as f64 * 1e-6);
        let expect = 1.5 * (b * b - a * a);
        assert!(
            (r.angle[0] as f64 - expect).abs() < 1e-6,
            "{} vs {expect}",
            r.angle[0]
        );
    }

    #[test]
    fn many_small_steps_compose_like_one_exact_rotation() {
        // A constant rate about a fixed axis: the product of the steps is
        // the exact rotation of the total angle.
        let gyro = samples(|_| [2.0, -1.5, 3.0], 200_000, 1250);
        let r = integrate(&gyro, 0, 150_000, 0, [0.0; 3]).unwrap();
        let exact = UnitQuaternion::from_scaled_axis(Vector3::new(2.0, -1.5, 3.0) * 0.15);
        assert!(
            r.rotation.angle_to(&exact) < 1e-5,
            "{}",
            r.rotation.angle_to(&exact)
        );
    }

    #[test]
    fn bias_is_removed() {
        let gyro = samples(|_| [0.5, -1.0, 2.0], 100_000, 1250);
        let r = integrate(&gyro, 10_000, 60_000, 0, [0.5, -1.0, 1.0]).unwrap();
        assert!(r.angle[0].abs() < 1e-7 && r.angle[1].abs() < 1e-7);
        assert!((r.angle[2] - 0.05).abs() < 1e-6);
    }

    #[test]
    fn coverage_is_required() {
        let gyro = samples(|_| [0.0; 3], 10_000, 1250);
        assert!(integrate(&gyro, 5_000, 40_000, 2_000, [0.0; 3]).is_none());
        assert!(integrate(&gyro, 5_000, 11_000, 2_000, [0.0; 3]).is_some());
        assert!(integrate(&gyro, 5_000, 5_000, 2_000, [0.0; 3]).is_none());
        assert!(integrate(&[], 0, 1_000, 2_000, [0.0; 3]).is_none());
    }

    #[test]
    fn swing_twist_recomposes_and_separates_yaw() {
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(0.05, -0.03, 0.2));
        let (swing, twist) = swing_twist(&q);
        assert!((swing * twist).angle_to(&q) < 1e-6);
        assert!(swing.quaternion().k.abs() < 1e-6);
        let axis = twist.axis().unwrap();
        assert!(axis.z.abs() > 0.9999);
    }

    /// Image point of a ground ray seen after the camera rotates by `q`.
    fn rotate_ray(q: &UnitQuaternion<f32>, p: [f32; 2]) -> [f32; 2] {
        let r = q.inverse_transform_vector(&Vector3::new(p[0], p[1], 1.0));
        [r.x / r.z, r.y / r.z]
    }

    #[test]
    fn pure_roll_pitch_rotation_leaves_no_residual() {
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(0.04, -0.06, 0.0));
        let interval = IntervalRotation {
            angle: [0.04, -0.06, 0.0],
            rotation: q,
        };
        let derot = Derotation::new(&interval);
        for i in -3..=3 {
            for j in -3..=3 {
                let prev = [i as f32 * 0.12, j as f32 * 0.12];
                let cur = rotate_ray(&q, prev);
                let fixed = derot.apply(prev);
                let residual = (fixed[0] - cur[0]).hypot(fixed[1] - cur[1]);
                assert!(residual < 1e-6, "residual {residual} at {prev:?}");
                let back = derot.undo(fixed);
                assert!((back[0] - prev[0]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn image_motion_of_roll_follows_f_tan() {
        // Rotation +θ about x moves the image centre down by tan θ.
        let theta = 0.05f32;
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(theta, 0.0, 0.0));
        let moved = rotate_ray(&q, [0.0, 0.0]);
        assert!((moved[1] - theta.tan()).abs() < 1e-6 && moved[0].abs() < 1e-7);
        // … and +θ about y moves it left.
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, theta, 0.0));
        let moved = rotate_ray(&q, [0.0, 0.0]);
        assert!((moved[0] + theta.tan()).abs() < 1e-6);
    }

    #[test]
    fn yaw_is_kept() {
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(0.02, 0.01, 0.1));
        let derot = Derotation::new(&IntervalRotation {
            angle: [0.02, 0.01, 0.1],
            rotation: q,
        });
        let (_, twist) = swing_twist(&q);
        // After derotation the remaining motion is the twist (image rotation).
        let prev = [0.2, -0.1];
        let expect = rotate_ray(&twist, derot.apply(prev));
        let cur = rotate_ray(&q, prev);
        assert!((expect[0] - cur[0]).abs() < 1e-6 && (expect[1] - cur[1]).abs() < 1e-6);
    }
}
