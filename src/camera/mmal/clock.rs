//! Mapping VideoCore STC times (the PTS with `use_stc_timestamp` RAW_STC)
//! onto CLOCK_MONOTONIC, from `MMAL_PARAMETER_SYSTEM_TIME` read between two
//! `clock_gettime` calls, refreshed periodically.

use std::time::Duration;

use crate::estimation::time::Micros;

/// The offset between the STC and CLOCK_MONOTONIC.
#[derive(Clone, Copy, Debug, Default)]
pub struct ClockMap {
    /// monotonic − STC, µs; `None` before the first reading.
    offset_us: Option<i64>,
    /// Monotonic time of the last reading.
    read_at_us: Micros,
    /// Readings rejected (read window too long, or a clock backwards).
    pub rejected: u32,
}

/// A reading whose two monotonic reads lie further apart than this says
/// too little about when the STC was read.
pub const MAX_READ_WINDOW_US: Micros = 2_000;

impl ClockMap {
    /// No mapping yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes one reading: the STC value `stc_us`, read after monotonic
    /// time `before_us` and before `after_us`. `false` if rejected.
    pub fn update(&mut self, stc_us: u64, before_us: Micros, after_us: Micros) -> bool {
        let window = after_us.checked_sub(before_us);
        let (Some(window), Ok(stc)) = (window, i64::try_from(stc_us)) else {
            self.rejected += 1;
            return false;
        };
        if window > MAX_READ_WINDOW_US {
            self.rejected += 1;
            return false;
        }
        let mid = (before_us + window / 2) as i64;
        self.offset_us = Some(mid - stc);
        self.read_at_us = after_us;
        true
    }

    /// Whether a new reading is due at monotonic time `now_us`.
    pub fn due(&self, now_us: Micros, period: Duration) -> bool {
        self.offset_us.is_none()
            || now_us.saturating_sub(self.read_at_us) >= period.as_micros() as Micros
    }

    /// The monotonic time of STC time `pts_us`; `None` without a mapping
    /// or before the monotonic epoch.
    pub fn to_monotonic(&self, pts_us: i64) -> Option<Micros> {
        let t = pts_us.checked_add(self.offset_us?)?;
        Micros::try_from(t).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_stc_onto_the_middle_of_the_read_window() {
        let mut m = ClockMap::new();
        assert_eq!(m.to_monotonic(5), None);
        assert!(m.update(1_000, 50_000, 50_100));
        assert_eq!(m.to_monotonic(1_000), Some(50_050));
        assert_eq!(m.to_monotonic(34_333), Some(83_383));
        assert_eq!(m.to_monotonic(-60_000), None);
    }

    #[test]
    fn refreshes_when_due_and_follows_drift() {
        let period = Duration::from_secs(1);
        let mut m = ClockMap::new();
        assert!(m.due(0, period));
        m.update(0, 10_000, 10_000);
        assert!(!m.due(500_000, period));
        assert!(m.due(1_010_000, period));
        // The STC ran 100 µs slow over that second.
        m.update(999_900, 1_010_000, 1_010_000);
        assert_eq!(m.to_monotonic(999_900), Some(1_010_000));
    }

    #[test]
    fn bad_readings_keep_the_old_mapping() {
        let mut m = ClockMap::new();
        m.update(0, 1_000, 1_000);
        assert!(!m.update(0, 5_000, 5_000 + MAX_READ_WINDOW_US + 1));
        assert!(!m.update(0, 5_000, 4_000));
        assert!(!m.update(u64::MAX, 5_000, 5_000));
        assert_eq!((m.to_monotonic(0), m.rejected), (Some(1_000), 3));
    }
}
