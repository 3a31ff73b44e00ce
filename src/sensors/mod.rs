//! Sensor samples and drivers: L3GD20H gyroscope, HRLV-EZ4 sonar,
//! SC16IS752 SPI-to-UART bridge.

use crate::time::Micros;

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
