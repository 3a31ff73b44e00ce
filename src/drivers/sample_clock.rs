//! Reconstructs the time of every sample of a free-running sensor clock.
//!
//! A sensor such as the L3GD20H samples on its own oscillator, a little off
//! its nominal rate and drifting with temperature. The host only observes
//! occasional anchors — "sample number `n` was produced at about time `t`"
//! (an interrupt edge, or a FIFO level read at a known time). A least-squares
//! line through the recent anchors gives the measured period and the time of
//! any sample number, so the jitter of a single anchor is averaged away.

use crate::estimation::time::Micros;

/// Anchors kept for the fit (with a 16-sample watermark at 800 Hz: 0.64 s).
pub const WINDOW: usize = 32;

/// Why an anchor was not used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AnchorOutcome {
    /// Added to the fit.
    Used,
    /// Too far from the fitted line (e.g. a late wake-up); ignored.
    Outlier,
    /// Several outliers in a row: the fit was restarted from this anchor.
    Restarted,
}

/// Sample-number → time model from anchors.
#[derive(Clone, Debug)]
pub struct SampleClock {
    nominal_period_us: f64,
    period_us: f64,
    anchors: heapless::Deque<(u64, Micros), WINDOW>,
    consecutive_outliers: u32,
    outliers: u32,
    restarts: u32,
}

/// Anchors further than this many periods from the line are outliers.
const OUTLIER_PERIODS: f64 = 0.75;
/// Outliers in a row after which the line is assumed wrong and restarted.
const RESTART_AFTER: u32 = 4;
/// A fitted period further than this fraction from nominal is rejected.
const MAX_RATE_ERROR: f64 = 0.10;

impl SampleClock {
    /// A clock for a sensor of nominal rate `nominal_hz`.
    pub fn new(nominal_hz: f32) -> SampleClock {
        let period = 1e6 / nominal_hz as f64;
        SampleClock {
            nominal_period_us: period,
            period_us: period,
            anchors: heapless::Deque::new(),
            consecutive_outliers: 0,
            outliers: 0,
            restarts: 0,
        }
    }

    /// Forgets the anchors (after samples were lost) but keeps the measured period.
    pub fn restart(&mut self) {
        self.anchors.clear();
        self.consecutive_outliers = 0;
    }

    /// True once at least one anchor is known.
    pub fn is_anchored(&self) -> bool {
        !self.anchors.is_empty()
    }

    /// Measured sample period in µs.
    pub fn period_us(&self) -> f64 {
        self.period_us
    }

    /// Measured sample rate in Hz.
    pub fn rate_hz(&self) -> f64 {
        1e6 / self.period_us
    }

    /// Anchors rejected as outliers so far.
    pub fn outliers(&self) -> u32 {
        self.outliers
    }

    /// Times the fit was restarted after repeated outliers.
    pub fn restarts(&self) -> u32 {
        self.restarts
    }

    /// Adds the observation "sample `index` was produced at `t_us`".
    pub fn anchor(&mut self, index: u64, t_us: Micros) -> AnchorOutcome {
        if self.anchors.len() >= 4 {
            let residual = t_us as f64 - self.predict_f64(index);
            if libm::fabs(residual) > OUTLIER_PERIODS * self.period_us {
                self.outliers += 1;
                self.consecutive_outliers += 1;
                if self.consecutive_outliers < RESTART_AFTER {
                    return AnchorOutcome::Outlier;
                }
                self.restarts += 1;
                self.restart();
                self.push(index, t_us);
                return AnchorOutcome::Restarted;
            }
        }
        self.consecutive_outliers = 0;
        self.push(index, t_us);
        self.refit_period();
        AnchorOutcome::Used
    }

    /// Time of sample `index` (None before the first anchor).
    pub fn time_of(&self, index: u64) -> Option<Micros> {
        if self.anchors.is_empty() {
            return None;
        }
        Some(libm::round(self.predict_f64(index)).max(0.0) as Micros)
    }

    fn push(&mut self, index: u64, t_us: Micros) {
        if self.anchors.is_full() {
            self.anchors.pop_front();
        }
        // Cannot fail: a slot was freed above.
        let _ = self.anchors.push_back((index, t_us));
    }

    /// Least-squares slope over the anchors, relative to the first one.
    fn refit_period(&mut self) {
        let n = self.anchors.len();
        if n < 2 {
            return;
        }
        let (i0, t0) = self.origin();
        let (mut si, mut st) = (0.0, 0.0);
        for &(i, t) in self.anchors.iter() {
            si += (i - i0) as f64;
            st += t as f64 - t0 as f64;
        }
        let (mi, mt) = (si / n as f64, st / n as f64);
        let (mut sit, mut sii) = (0.0, 0.0);
        for &(i, t) in self.anchors.iter() {
            let di = (i - i0) as f64 - mi;
            sit += di * (t as f64 - t0 as f64 - mt);
            sii += di * di;
        }
        if sii <= 0.0 {
            return;
        }
        let slope = sit / sii;
        if libm::fabs(slope / self.nominal_period_us - 1.0) <= MAX_RATE_ERROR {
            self.period_us = slope;
        }
    }

    /// Line through the anchors' centroid with the fitted period.
    fn predict_f64(&self, index: u64) -> f64 {
        let (i0, t0) = self.origin();
        let n = self.anchors.len() as f64;
        let (mut si, mut st) = (0.0, 0.0);
        for &(i, t) in self.anchors.iter() {
            si += i as f64 - i0 as f64;
            st += t as f64 - t0 as f64;
        }
        let (mi, mt) = (si / n, st / n);
        t0 as f64 + mt + (index as f64 - i0 as f64 - mi) * self.period_us
    }

    fn origin(&self) -> (u64, Micros) {
        self.anchors.front().copied().unwrap_or((0, 0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_an_off_nominal_period_from_jittered_anchors() {
        let true_period = 1e6 / (800.0 * 1.015);
        let mut clock = SampleClock::new(800.0);
        // Deterministic jitter of up to ±40 µs.
        let jitter = [13.0, -40.0, 27.0, 5.0, -18.0, 39.0, -31.0, 0.0];
        for k in 0..64u64 {
            let index = k * 16 + 15;
            let t = 1_000_000.0 + index as f64 * true_period + jitter[k as usize % 8];
            assert_ne!(clock.anchor(index, t as Micros), AnchorOutcome::Outlier);
        }
        assert!((clock.period_us() / true_period - 1.0).abs() < 1e-3);
        let predicted = clock.time_of(2000).unwrap() as f64;
        let truth = 1_000_000.0 + 2000.0 * true_period;
        assert!((predicted - truth).abs() < 0.1 * true_period);
    }

    #[test]
    fn a_late_anchor_is_an_outlier_and_repeated_ones_restart() {
        let mut clock = SampleClock::new(800.0);
        for k in 0..8u64 {
            clock.anchor(k * 16, k * 20_000);
        }
        assert_eq!(
            clock.anchor(8 * 16, 8 * 20_000 + 5_000),
            AnchorOutcome::Outlier
        );
        assert_eq!(clock.time_of(8 * 16), Some(8 * 20_000));
        for k in 9..11u64 {
            assert_eq!(
                clock.anchor(k * 16, k * 20_000 + 5_000),
                AnchorOutcome::Outlier
            );
        }
        assert_eq!(
            clock.anchor(11 * 16, 11 * 20_000 + 5_000),
            AnchorOutcome::Restarted
        );
        assert_eq!(clock.time_of(11 * 16), Some(11 * 20_000 + 5_000));
        assert_eq!(clock.restarts(), 1);
    }
}
