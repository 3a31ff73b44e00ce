//! The time base: CLOCK_MONOTONIC, in microseconds, for every timestamp.

use crate::estimation::time::Micros;
use nix::time::{clock_gettime, ClockId};

/// CLOCK_MONOTONIC now, in µs (0 if the clock cannot be read, which Linux
/// never does).
pub fn monotonic_us() -> Micros {
    match clock_gettime(ClockId::CLOCK_MONOTONIC) {
        Ok(ts) => ts.tv_sec() as Micros * 1_000_000 + ts.tv_nsec() as Micros / 1_000,
        Err(_) => 0,
    }
}

/// CLOCK_MONOTONIC now, in seconds.
pub fn monotonic_s() -> f64 {
    monotonic_us() as f64 * 1e-6
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_time_advances() {
        let a = monotonic_us();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let b = monotonic_us();
        assert!(b >= a + 2_000, "{a} → {b}");
    }
}
