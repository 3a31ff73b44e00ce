//! Linux plumbing: the clock, raw ttys, I2C/SPI/GPIO backends, the
//! SC16IS752 as a byte stream, real-time thread set-up and the log.

pub mod bridge;
pub mod clock;
pub mod files;
pub mod hal;
pub mod log;
pub mod rt;
pub mod tty;
