//! Odometry: similarity fit + range + gyro + frame interval → metric body
//! velocity, yaw, scale change, quality and integrated position.

use crate::time::Micros;

/// The estimate for one frame interval, in the sensor frame (x right in the
/// image, y down in the image, z along the optical axis towards the ground).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Estimate {
    /// Timestamp of the current frame, CLOCK_MONOTONIC µs.
    pub t_us: Micros,
    /// Interval since the previous frame in µs.
    pub dt_us: u32,
    /// Flow angle over the interval about the sensor x and y axes (rad,
    /// right-hand rule, not gyro-compensated): under pure rotation it equals
    /// the integrated gyro angle. Only meaningful when `quality > 0`.
    pub flow_rad: [f32; 2],
    /// Integrated gyro angle over the interval about x, y, z (rad); `None`
    /// without a gyro.
    pub gyro_rad: Option<[f32; 3]>,
    /// Metric velocity of the sensor over the ground along x and y (m/s).
    pub velocity: [f32; 2],
    /// Rotation rate about the optical axis from the image (rad/s).
    pub yaw_rate: f32,
    /// Integrated yaw since start (rad).
    pub yaw: f32,
    /// Scale change of the image over the interval (1 = no change).
    pub scale: f32,
    /// Quality 0–255; 0 means the frame failed and the motion values are void.
    pub quality: u8,
    /// Number of RANSAC inliers.
    pub inliers: u16,
    /// Integrated position in the local frame (x, y in metres), fixed at the
    /// first frame's heading.
    pub position: [f32; 2],
    /// Tilt-corrected distance to the ground used for scaling (m), if known.
    pub distance_m: Option<f32>,
}
