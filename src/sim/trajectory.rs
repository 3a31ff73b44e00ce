//! Trajectories of the simulated rig: smooth poses as functions of time.
//!
//! World frame: x, y horizontal, z down (towards the ground); the ground is
//! the plane z = 0 and the camera is at height `altitude` above it. The
//! attitude is ZYX Euler (yaw about z, then pitch about y, then roll about
//! x); at zero attitude the sensor axes (x right in the image, y down in the
//! image, z along the optical axis) coincide with the world axes.

use super::rng::Rng;
use std::f64::consts::{PI, TAU};

/// Which motion the rig performs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Trajectory {
    /// A hand-pushed table at 0.46 m driving ~1 m squares, 0.1–0.5 m/s.
    Squares,
    /// A hand-pushed table at 0.46 m driving 0.5–1 m circles, 0.1–0.5 m/s.
    Circles,
    /// Turning in place at constant altitude, with stops.
    HoverYaw,
    /// Free flight at 1–3 m, up to 2 m/s, attitude wobble and yaw turns.
    Flight,
}

impl Trajectory {
    /// All trajectories, in the order of their names.
    pub const ALL: [Trajectory; 4] = [Self::Squares, Self::Circles, Self::HoverYaw, Self::Flight];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Squares => "squares",
            Self::Circles => "circles",
            Self::HoverYaw => "hover-yaw",
            Self::Flight => "flight",
        }
    }

    /// Altitude used when the scenario does not override it, metres.
    pub fn nominal_altitude(self) -> f64 {
        match self {
            Self::Squares | Self::Circles => 0.46,
            Self::HoverYaw => 1.0,
            Self::Flight => 2.0,
        }
    }
}

impl std::fmt::Display for Trajectory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Trajectory {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|t| t.name()).collect();
                format!("unknown trajectory '{s}' (valid: {})", names.join(", "))
            })
    }
}

pub use crate::dataset::Pose;

impl Pose {
    /// Rotation matrix sensor → world (row-major), `Rz(yaw)·Ry(pitch)·Rx(roll)`.
    pub fn rotation(&self) -> [[f64; 3]; 3] {
        let (sr, cr) = self.roll.sin_cos();
        let (sp, cp) = self.pitch.sin_cos();
        let (sy, cy) = self.yaw.sin_cos();
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    }
}

/// Angular velocity in the sensor frame (rad/s) between two attitudes `dt`
/// apart: the rotation vector of `R_a^T · R_b` divided by `dt`.
pub fn body_rate(a: &Pose, b: &Pose, dt: f64) -> [f64; 3] {
    let ra = a.rotation();
    let rb = b.rotation();
    // m = ra^T rb
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell = (0..3).map(|k| ra[k][i] * rb[k][j]).sum();
        }
    }
    let trace = m[0][0] + m[1][1] + m[2][2];
    let angle = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    let scale = if angle < 1e-9 {
        0.5
    } else {
        angle / (2.0 * angle.sin())
    };
    [
        (m[2][1] - m[1][2]) * scale / dt,
        (m[0][2] - m[2][0]) * scale / dt,
        (m[1][0] - m[0][1]) * scale / dt,
    ]
}

/// Sum of sinusoids: smooth, bounded (|value| ≤ amplitude), deterministic.
#[derive(Clone, Debug)]
struct Wobble {
    terms: Vec<(f64, f64, f64)>, // amplitude, angular frequency, phase
}

impl Wobble {
    fn new(rng: &mut Rng, amplitude: f64, f_lo: f64, f_hi: f64, count: usize) -> Self {
        let weights: Vec<f64> = (0..count).map(|_| rng.range(0.5, 1.0)).collect();
        let total: f64 = weights.iter().sum();
        let terms = weights
            .iter()
            .map(|w| {
                (
                    amplitude * w / total,
                    TAU * rng.range(f_lo, f_hi),
                    rng.range(0.0, TAU),
                )
            })
            .collect();
        Self { terms }
    }

    fn at(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|&(a, w, p)| a * (w * t + p).sin())
            .sum()
    }
}

/// Smooth start from rest: warped time whose rate ramps 0 → 1 over `ramp` s
/// (raised cosine); 0 before t = 0.
fn start_warp(t: f64, ramp: f64) -> f64 {
    if t <= 0.0 {
        0.0
    } else if t < ramp {
        t / 2.0 - ramp / TAU * (PI * t / ramp).sin()
    } else {
        t - ramp / 2.0
    }
}

/// Distance along a move of `length` m at cruise speed `speed` with raised-
/// cosine acceleration and deceleration ramps of `ramp` s, at time `t` into it.
#[derive(Clone, Copy, Debug)]
struct Move {
    length: f64,
    speed: f64,
    ramp: f64,
}

impl Move {
    fn new(length: f64, speed: f64, ramp: f64) -> Self {
        // A move too short for two full ramps gets shorter ramps.
        let ramp = ramp.min(length / speed);
        Self {
            length,
            speed,
            ramp,
        }
    }

    fn duration(&self) -> f64 {
        self.length / self.speed + self.ramp
    }

    fn distance(&self, t: f64) -> f64 {
        let total = self.duration();
        let t = t.clamp(0.0, total);
        let ramp_dist = |t: f64| self.speed * start_warp(t, self.ramp);
        if t <= total / 2.0 {
            ramp_dist(t)
        } else {
            self.length - ramp_dist(total - t)
        }
    }
}

/// One piece of a piecewise trajectory: a move along `direction` from
/// `origin`, starting at `start` s, followed by a pause.
#[derive(Clone, Copy, Debug)]
struct Leg {
    start: f64,
    origin: [f64; 2],
    direction: [f64; 2],
    motion: Move,
}

/// Legs laid end to end; position at time t.
#[derive(Clone, Debug)]
struct Legs(Vec<Leg>);

impl Legs {
    fn at(&self, t: f64) -> [f64; 2] {
        let index = self.0.partition_point(|l| l.start <= t).saturating_sub(1);
        let leg = &self.0[index];
        let d = leg.motion.distance(t - leg.start);
        [
            leg.origin[0] + leg.direction[0] * d,
            leg.origin[1] + leg.direction[1] * d,
        ]
    }
}

/// Arc length as a function of time, tabulated with its derivative and
/// interpolated by cubic Hermite splines (C¹ smooth).
#[derive(Clone, Debug)]
struct ArcTable {
    step: f64,
    s: Vec<f64>,
    v: Vec<f64>,
}

impl ArcTable {
    fn new(duration: f64, speed: impl Fn(f64) -> f64) -> Self {
        let step = 0.01;
        let n = (duration / step) as usize + 3;
        let mut s = Vec::with_capacity(n);
        let mut v = Vec::with_capacity(n);
        let mut acc = 0.0;
        for i in 0..n {
            let t = i as f64 * step;
            if i > 0 {
                // Simpson's rule over the step.
                let t0 = t - step;
                acc += step / 6.0 * (speed(t0) + 4.0 * speed(t0 + step / 2.0) + speed(t));
            }
            s.push(acc);
            v.push(speed(t));
        }
        Self { step, s, v }
    }

    fn at(&self, t: f64) -> f64 {
        if t <= 0.0 {
            return 0.0;
        }
        let last = self.s.len() - 2;
        let i = ((t / self.step) as usize).min(last);
        let u = (t / self.step - i as f64).min(1.0);
        let (h00, h10) = (
            2.0 * u * u * u - 3.0 * u * u + 1.0,
            u * u * u - 2.0 * u * u + u,
        );
        let (h01, h11) = (-2.0 * u * u * u + 3.0 * u * u, u * u * u - u * u);
        h00 * self.s[i]
            + h10 * self.step * self.v[i]
            + h01 * self.s[i + 1]
            + h11 * self.step * self.v[i + 1]
    }
}

/// Distance along the circle: speed `CRUISE + SWING·sin(ωt + φ)` (0.13–0.47
/// m/s), ramped up from rest over the first seconds. The ramp is tabulated,
/// the rest is integrated in closed form, so long runs cost no memory.
#[derive(Clone, Debug)]
struct CircleArc {
    omega: f64,
    phase: f64,
    ramp: ArcTable,
}

impl CircleArc {
    const CRUISE: f64 = 0.3;
    const SWING: f64 = 0.17;

    fn new(period: f64, phase: f64) -> Self {
        let omega = TAU / period;
        let ramp = ArcTable::new(START_RAMP_S, |t| {
            fade_in(t, START_RAMP_S) * Self::cruise(omega, phase, t)
        });
        Self { omega, phase, ramp }
    }

    fn cruise(omega: f64, phase: f64, t: f64) -> f64 {
        Self::CRUISE + Self::SWING * (omega * t + phase).sin()
    }

    fn at(&self, t: f64) -> f64 {
        if t <= START_RAMP_S {
            return self.ramp.at(t);
        }
        let (w, p, t0) = (self.omega, self.phase, START_RAMP_S);
        self.ramp.at(t0) + Self::CRUISE * (t - t0)
            - Self::SWING / w * ((w * t + p).cos() - (w * t0 + p).cos())
    }
}

/// Small natural motion of a rig: position, altitude and attitude jitter.
#[derive(Clone, Debug)]
struct Jitter {
    x: Wobble,
    y: Wobble,
    altitude: Wobble,
    roll: Wobble,
    pitch: Wobble,
    yaw: Wobble,
}

impl Jitter {
    /// `lateral`/`vertical` in metres, `tilt`/`heading` in rad.
    fn new(
        rng: &mut Rng,
        lateral: f64,
        vertical: f64,
        tilt: f64,
        heading: f64,
        tilt_hz: (f64, f64),
    ) -> Self {
        Self {
            x: Wobble::new(rng, lateral, 0.2, 1.5, 3),
            y: Wobble::new(rng, lateral, 0.2, 1.5, 3),
            altitude: Wobble::new(rng, vertical, 0.2, 1.5, 3),
            roll: Wobble::new(rng, tilt, tilt_hz.0, tilt_hz.1, 3),
            pitch: Wobble::new(rng, tilt, tilt_hz.0, tilt_hz.1, 3),
            yaw: Wobble::new(rng, heading, 0.05, 0.5, 3),
        }
    }

    /// `base` plus the jitter at `t`, every component scaled by `weight`.
    fn apply(&self, t: f64, weight: f64, base: Pose) -> Pose {
        Pose {
            x: base.x + weight * self.x.at(t),
            y: base.y + weight * self.y.at(t),
            altitude: base.altitude + weight * self.altitude.at(t),
            roll: base.roll + weight * self.roll.at(t),
            pitch: base.pitch + weight * self.pitch.at(t),
            yaw: base.yaw + weight * self.yaw.at(t),
        }
    }
}

#[derive(Clone, Debug)]
enum Shape {
    Squares(Legs),
    Circles {
        radius: f64,
        arc: CircleArc,
    },
    HoverYaw(Legs),
    Flight {
        x: Wobble,
        y: Wobble,
        altitude: Wobble,
        yaw: Wobble,
    },
}

/// A concrete trajectory: the shape drawn from the seed plus jitter,
/// optionally preceded by a still period.
#[derive(Clone, Debug)]
pub struct Path {
    shape: Shape,
    altitude: f64,
    jitter: Jitter,
    rest: f64,
}

/// Ramp time of the table moves, s.
const TABLE_RAMP_S: f64 = 0.8;
/// Pause at each corner of a square, s.
const CORNER_PAUSE_S: f64 = 0.4;
/// Ramp time from rest at the start of `flight` and `circles`, s.
const START_RAMP_S: f64 = 2.0;
/// Time over which the jitter fades in after a still period, s.
const JITTER_FADE_S: f64 = 1.0;

/// Raised-cosine envelope: 0 before t = 0, 1 after `length`, C¹ between.
fn fade_in(t: f64, length: f64) -> f64 {
    if t <= 0.0 {
        0.0
    } else if t < length {
        (1.0 - (PI * t / length).cos()) / 2.0
    } else {
        1.0
    }
}

impl Path {
    /// Builds the trajectory for `duration` s (poses stay valid beyond it).
    pub fn new(kind: Trajectory, altitude: Option<f64>, seed: u64, duration: f64) -> Self {
        let mut rng = Rng::substream(seed, 1);
        let altitude = altitude.unwrap_or(kind.nominal_altitude());
        let deg = PI / 180.0;
        let (shape, jitter) = match kind {
            Trajectory::Squares => (
                Shape::Squares(square_legs(&mut rng, duration)),
                Jitter::new(&mut rng, 0.002, 0.001, 0.3 * deg, 0.8 * deg, (0.5, 2.0)),
            ),
            Trajectory::Circles => {
                let radius = rng.range(0.5, 1.0);
                let arc = CircleArc::new(rng.range(15.0, 30.0), rng.range(0.0, TAU));
                (
                    Shape::Circles { radius, arc },
                    Jitter::new(&mut rng, 0.002, 0.001, 0.3 * deg, 0.8 * deg, (0.5, 2.0)),
                )
            }
            Trajectory::HoverYaw => (
                Shape::HoverYaw(yaw_legs(&mut rng, duration)),
                Jitter::new(&mut rng, 0.01, 0.01, 0.5 * deg, 0.0, (0.3, 1.5)),
            ),
            Trajectory::Flight => (
                Shape::Flight {
                    x: flight_axis(&mut rng),
                    y: flight_axis(&mut rng),
                    altitude: Wobble::new(&mut rng, 0.45 * altitude, 1.0 / 40.0, 1.0 / 12.0, 2),
                    yaw: Wobble::new(&mut rng, 2.0, 1.0 / 40.0, 1.0 / 12.0, 2),
                },
                Jitter::new(&mut rng, 0.0, 0.0, 3.0 * deg, 0.0, (0.3, 2.0)),
            ),
        };
        Self {
            shape,
            altitude,
            jitter,
            rest: 0.0,
        }
    }

    /// The same trajectory preceded by `rest_s` s standing still (≥ 0): the
    /// pose at the trajectory's own time 0 without jitter; afterwards the
    /// trajectory runs shifted by `rest_s` and its jitter fades in over
    /// [`JITTER_FADE_S`]. 0 leaves the trajectory unchanged.
    pub fn with_rest(self, rest_s: f64) -> Self {
        Self {
            rest: rest_s,
            ..self
        }
    }

    /// Length of the still period at the start, s.
    pub fn rest(&self) -> f64 {
        self.rest
    }

    /// The pose at time `t` s after the first frame.
    pub fn pose(&self, t: f64) -> Pose {
        if self.rest == 0.0 {
            return self.jitter.apply(t, 1.0, self.shape_pose(t));
        }
        if t < self.rest {
            return self.shape_pose(0.0);
        }
        let own = t - self.rest;
        let weight = fade_in(own, JITTER_FADE_S);
        self.jitter.apply(own, weight, self.shape_pose(own))
    }

    /// The pose of the shape alone (no jitter) at its own time `t`.
    fn shape_pose(&self, t: f64) -> Pose {
        match &self.shape {
            Shape::Squares(legs) => {
                let [x, y] = legs.at(t);
                Pose {
                    x,
                    y,
                    altitude: self.altitude,
                    ..Pose::default()
                }
            }
            Shape::Circles { radius, arc } => {
                let angle = arc.at(t) / radius;
                Pose {
                    x: radius * angle.sin(),
                    y: radius * (1.0 - angle.cos()),
                    altitude: self.altitude,
                    yaw: angle,
                    ..Pose::default()
                }
            }
            Shape::HoverYaw(legs) => Pose {
                yaw: legs.at(t)[0],
                altitude: self.altitude,
                ..Pose::default()
            },
            Shape::Flight {
                x,
                y,
                altitude,
                yaw,
            } => {
                let tau = start_warp(t, START_RAMP_S);
                Pose {
                    x: x.at(tau) - x.at(0.0),
                    y: y.at(tau) - y.at(0.0),
                    altitude: self.altitude + altitude.at(tau),
                    yaw: yaw.at(tau) - yaw.at(0.0),
                    ..Pose::default()
                }
            }
        }
    }
}

/// Squares of ~1 m sides, one cruise speed per side, pauses at the corners.
fn square_legs(rng: &mut Rng, duration: f64) -> Legs {
    let side = rng.range(0.9, 1.1);
    let directions = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]];
    let mut legs = Vec::new();
    let (mut t, mut origin) = (0.0, [0.0, 0.0]);
    let mut side_index = 0;
    while t <= duration + 1.0 {
        let direction = directions[side_index % 4];
        let motion = Move::new(side, rng.range(0.12, 0.5), TABLE_RAMP_S);
        legs.push(Leg {
            start: t,
            origin,
            direction,
            motion,
        });
        t += motion.duration() + CORNER_PAUSE_S;
        origin = [
            origin[0] + direction[0] * side,
            origin[1] + direction[1] * side,
        ];
        side_index += 1;
    }
    Legs(legs)
}

/// Turns in place of 45–180° at 20–60 °/s, alternating direction, with stops.
/// The heading is carried in the first coordinate of the legs.
fn yaw_legs(rng: &mut Rng, duration: f64) -> Legs {
    let deg = PI / 180.0;
    let mut legs = Vec::new();
    let (mut t, mut heading) = (0.0, 0.0);
    let mut direction = rng.sign();
    while t <= duration + 1.0 {
        let angle = rng.range(45.0, 180.0) * deg;
        let motion = Move::new(angle, rng.range(20.0, 60.0) * deg, 0.6);
        legs.push(Leg {
            start: t,
            origin: [heading, 0.0],
            direction: [direction, 0.0],
            motion,
        });
        t += motion.duration() + rng.range(0.5, 2.0);
        heading += direction * angle;
        direction = -direction;
    }
    Legs(legs)
}

/// One horizontal axis of `flight`: three sinusoids whose peak speeds add
/// up to 1.4 m/s (so the horizontal speed stays ≤ 2 m/s).
fn flight_axis(rng: &mut Rng) -> Wobble {
    let bands = [(0.8, 40.0, 70.0), (0.4, 15.0, 25.0), (0.2, 6.0, 10.0)];
    let terms = bands
        .iter()
        .map(|&(peak_speed, p_lo, p_hi)| {
            let omega = TAU / rng.range(p_lo, p_hi);
            (peak_speed / omega, omega, rng.range(0.0, TAU))
        })
        .collect();
    Wobble { terms }
}

#[cfg(test)]
mod tests {
    use super::*;

    const REST: f64 = 2.0;
    /// Step of the finite differences, s.
    const H: f64 = 1e-4;

    fn paths(kind: Trajectory) -> (Path, Path) {
        let moving = Path::new(kind, None, 7, 30.0);
        let resting = moving.clone().with_rest(REST);
        (moving, resting)
    }

    fn components(p: &Pose) -> [f64; 6] {
        [p.x, p.y, p.altitude, p.roll, p.pitch, p.yaw]
    }

    /// Largest component of `(b − a) / dt`.
    fn max_rate(a: &Pose, b: &Pose, dt: f64) -> f64 {
        let (a, b) = (components(a), components(b));
        (0..6)
            .map(|i| ((b[i] - a[i]) / dt).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn still_period_holds_the_start_pose_without_jitter() {
        for kind in Trajectory::ALL {
            let (moving, resting) = paths(kind);
            let still = resting.shape_pose(0.0);
            assert_ne!(
                moving.pose(0.0),
                still,
                "{kind}: jitter is active without rest"
            );
            for t in [-0.05, 0.0, 0.3, 1.0, 1.9, REST - H] {
                assert_eq!(resting.pose(t), still, "{kind} at {t} s");
            }
            for t in [0.0, 1.0, REST - 2.0 * H] {
                let rate = body_rate(&resting.pose(t - H), &resting.pose(t + H), 2.0 * H);
                assert_eq!(rate, [0.0; 3], "{kind}: body rate at {t} s");
            }
        }
    }

    #[test]
    fn pose_and_velocity_are_continuous_at_the_end_of_the_rest() {
        for kind in Trajectory::ALL {
            let (_, path) = paths(kind);
            let end = path.pose(REST);
            let before = path.pose(REST - H);
            let after = path.pose(REST + H);
            // Position/attitude: no jump (a jitter step would be ~mm / ~0.1°).
            assert!(max_rate(&before, &after, 1.0) < 1e-6, "{kind}: pose jump");
            // Velocity/rate: 0 just before, ~0 just after (a jitter fading
            // in linearly over 1 s would start at ~mm/s or ~0.01 rad/s).
            assert_eq!(max_rate(&before, &end, H), 0.0, "{kind}: moving before");
            let v = max_rate(&end, &after, H);
            assert!(v < 2e-4, "{kind}: velocity step {v} at the end of the rest");
            // And it does move afterwards.
            let later = REST + 5.0;
            let v = max_rate(&path.pose(later), &path.pose(later + H), H);
            assert!(v > 1e-2, "{kind}: still at {later} s ({v})");
        }
    }

    #[test]
    fn after_the_fade_the_trajectory_is_the_one_without_rest_shifted() {
        for kind in Trajectory::ALL {
            let (moving, resting) = paths(kind);
            for t in [1.0, 3.7, 12.5, 27.0] {
                let (a, b) = (
                    components(&moving.pose(t)),
                    components(&resting.pose(t + REST)),
                );
                for i in 0..6 {
                    assert!(
                        (a[i] - b[i]).abs() < 1e-9,
                        "{kind} at {t} s: {a:?} vs {b:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn zero_rest_is_shape_plus_full_jitter_from_the_start() {
        // The trajectory as it was before the still period existed: the
        // shape plus the whole jitter at every time, before t = 0 too.
        for kind in Trajectory::ALL {
            let (moving, _) = paths(kind);
            let path = moving.clone().with_rest(0.0);
            let j = &path.jitter;
            for t in [-0.01, 0.0, 0.02, 0.5, 1.7, 2.5, 10.0] {
                let s = path.shape_pose(t);
                let expected = Pose {
                    x: s.x + j.x.at(t),
                    y: s.y + j.y.at(t),
                    altitude: s.altitude + j.altitude.at(t),
                    roll: s.roll + j.roll.at(t),
                    pitch: s.pitch + j.pitch.at(t),
                    yaw: s.yaw + j.yaw.at(t),
                };
                assert_eq!(path.pose(t), expected, "{kind} at {t} s");
                assert_eq!(moving.pose(t), expected, "{kind} at {t} s");
            }
        }
    }

    #[test]
    fn fade_in_is_a_c1_raised_cosine() {
        assert_eq!(fade_in(-1.0, 1.0), 0.0);
        assert_eq!(fade_in(0.0, 1.0), 0.0);
        assert!((fade_in(0.5, 1.0) - 0.5).abs() < 1e-15);
        assert_eq!(fade_in(1.0, 1.0), 1.0);
        // Zero slope at both ends.
        assert!(fade_in(1e-4, 1.0) / 1e-4 < 1e-3);
        assert!((1.0 - fade_in(1.0 - 1e-4, 1.0)) / 1e-4 < 1e-3);
    }
}
