//! Time base: every timestamp in piflow is CLOCK_MONOTONIC microseconds.

/// A CLOCK_MONOTONIC timestamp or interval in microseconds.
pub type Micros = u64;

/// Converts an interval in microseconds to seconds.
pub fn micros_to_secs(us: Micros) -> f32 {
    us as f32 * 1e-6
}
