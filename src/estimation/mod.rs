//! The estimation core (no_std): from one camera frame's motion field, gyro
//! samples and range readings to one estimate.
//!
//! Data flow: [`flow`] (motion fields from CME buffers and CPU sources) →
//! [`motion`] (undistortion, derotation, robust similarity fit) →
//! [`odometry`] (metric velocity, yaw, quality, position). [`frame`] holds
//! the per-frame seam: the [`frame::SensorFrame`] a source fills and the
//! [`frame::FrameProcessor`] that turns it into an estimate.

pub mod flow;
pub mod frame;
pub mod motion;
pub mod odometry;
pub mod time;

use time::Micros;

/// One gyroscope sample in the camera (sensor) frame: x right in the image,
/// y down in the image, z along the optical axis towards the ground.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GyroSample {
    /// Sample time, CLOCK_MONOTONIC µs.
    pub t_us: Micros,
    /// Angular rate about x, y, z in rad/s (right-hand rule).
    pub rate: [f32; 3],
}

/// The distances a rangefinder can measure: readings outside are not
/// distances (the HRLV-EZ4 reads its maximum when it sees no target).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RangeLimits {
    /// Shortest valid reading, m.
    pub min_m: f32,
    /// Readings at or beyond this are no target, m.
    pub max_m: f32,
}

impl Default for RangeLimits {
    /// The HRLV-EZ4's: 0.3 m (closer targets also read 0.3) to 5 m (no target).
    fn default() -> Self {
        Self {
            min_m: 0.3,
            max_m: 5.0,
        }
    }
}

impl RangeLimits {
    /// Whether `distance_m` is a distance the sensor measured.
    pub fn accepts(&self, distance_m: f32) -> bool {
        distance_m.is_finite() && distance_m >= self.min_m && distance_m < self.max_m
    }
}

/// One rangefinder reading.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RangeSample {
    /// Reading time, CLOCK_MONOTONIC µs.
    pub t_us: Micros,
    /// Distance along the sensor axis in metres.
    pub distance_m: f32,
}
