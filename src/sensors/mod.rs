//! The sensor reader threads: the L3GD20H gyro thread, the HRLV-EZ4 sonar
//! thread and the health they report to the daemon.

pub mod gyro_source;
pub mod health;
pub mod sonar_source;
