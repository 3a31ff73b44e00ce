//! Register-level models of the chips, for tests and demonstrations: the
//! L3GD20H on I2C and the SC16IS752 on SPI.

pub mod l3gd20h;
pub mod sc16is752;
