//! Chip drivers (no_std, embedded-hal 1.0): the L3GD20H gyroscope and the
//! timing of its samples, the HRLV-EZ4 sonar's frames and range filter, the
//! SC16IS752 SPI-to-UART bridge.
//!
//! Data flow of the gyro: [`l3gd20h`] (registers, FIFO) → [`gyro`] (FIFO
//! contents → timestamped samples, with [`sample_clock`]) →
//! [`gyro_buffer`] (the samples bracketing one frame interval).

pub mod gyro;
pub mod gyro_buffer;
pub mod hrlv;
pub mod l3gd20h;
pub mod sample_clock;
pub mod sc16is752;
