//! Sensor samples and drivers: L3GD20H gyroscope, HRLV-EZ4 sonar,
//! SC16IS752 SPI-to-UART bridge.

use crate::time::Micros;

pub mod gyro;
pub mod gyro_buffer;
pub mod hrlv;
pub mod l3gd20h;
pub mod sample_clock;
pub mod sc16is752;

#[cfg(feature = "std")]
pub mod gyro_source;
#[cfg(feature = "std")]
pub mod health;
#[cfg(feature = "std")]
pub mod inputs;
#[cfg(feature = "std")]
pub mod linux;
#[cfg(feature = "std")]
pub mod sonar_source;

/// One gyroscope sample in the camera (sensor) frame: x right in the image,
/// y down in the image, z along the optical axis towards the ground.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GyroSample {
    /// Sample time, CLOCK_MONOTONIC µs.
    pub t_us: Micros,
    /// Angular rate about x, y, z in rad/s (right-hand rule).
    pub rate: [f32; 3],
}

/// One rangefinder reading.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RangeSample {
    /// Reading time, CLOCK_MONOTONIC µs.
    pub t_us: Micros,
    /// Distance along the sensor axis in metres.
    pub distance_m: f32,
}
