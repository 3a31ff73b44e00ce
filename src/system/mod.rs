//! PID-1 duties, real-time thread set-up, watchdog.

pub mod rt;
