//! MaxBotix HRLV-MaxSonar-EZ4 (MB1043): serial frames, limits, filtering,
//! and the "distance unknown" timeout. no_std.
//!
//! The sensor free-runs at about 10 Hz and sends `R` + four ASCII digits (range
//! in mm) + CR at 9600 8N1. 300 mm is its minimum reading (closer targets also
//! read 300); 5000 mm means no target was detected. Its serial output uses
//! RS-232 polarity (idle low) at TTL voltage unless the TTL option is fitted,
//! so on a UART it needs an inverter (or the TTL variant).

use crate::estimation::time::Micros;
use crate::estimation::RangeSample;

/// Minimum reading, mm (targets closer than this also read 300).
pub const MIN_MM: u16 = 300;
/// Reading meaning "no target detected", mm.
pub const NO_TARGET_MM: u16 = 5000;

/// One decoded frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HrlvFrame {
    /// A target at this range, mm (300–4999).
    Range(u16),
    /// Nothing within range (the sensor sent 5000).
    NoTarget,
}

/// Parser counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ParserCounters {
    /// Frames decoded (ranges and no-target).
    pub frames: u32,
    /// Frames started with `R` but malformed (non-digit, missing CR).
    pub bad_frames: u32,
    /// Well-formed frames with a value outside 300–5000.
    pub out_of_range: u32,
    /// Bytes skipped while looking for `R`.
    pub skipped_bytes: u32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Searching,
    Digits { value: u16, count: u8 },
    ExpectCr { value: u16 },
}

/// Byte-at-a-time frame parser that resynchronises after garbage.
#[derive(Clone, Debug)]
pub struct HrlvParser {
    state: State,
    counters: ParserCounters,
}

impl Default for HrlvParser {
    fn default() -> Self {
        HrlvParser {
            state: State::Searching,
            counters: ParserCounters::default(),
        }
    }
}

impl HrlvParser {
    /// A parser waiting for the first `R`.
    pub fn new() -> HrlvParser {
        HrlvParser::default()
    }

    /// Counters so far.
    pub fn counters(&self) -> ParserCounters {
        self.counters
    }

    /// Feeds one byte; returns a frame when one is complete and valid.
    pub fn push(&mut self, byte: u8) -> Option<HrlvFrame> {
        match (self.state, byte) {
            (State::Searching, b'R') => self.start(),
            (State::Searching, _) => self.counters.skipped_bytes += 1,
            (State::Digits { value, count }, b'0'..=b'9') => {
                let value = value * 10 + (byte - b'0') as u16;
                self.state = if count == 3 {
                    State::ExpectCr { value }
                } else {
                    State::Digits {
                        value,
                        count: count + 1,
                    }
                };
            }
            (State::ExpectCr { value }, b'\r') => {
                self.state = State::Searching;
                return self.finish(value);
            }
            (_, b'R') => {
                self.counters.bad_frames += 1;
                self.start();
            }
            _ => {
                self.counters.bad_frames += 1;
                self.state = State::Searching;
            }
        }
        None
    }

    fn start(&mut self) {
        self.state = State::Digits { value: 0, count: 0 };
    }

    fn finish(&mut self, mm: u16) -> Option<HrlvFrame> {
        match mm {
            NO_TARGET_MM => {
                self.counters.frames += 1;
                Some(HrlvFrame::NoTarget)
            }
            MIN_MM..NO_TARGET_MM => {
                self.counters.frames += 1;
                Some(HrlvFrame::Range(mm))
            }
            _ => {
                self.counters.out_of_range += 1;
                None
            }
        }
    }
}

/// Which filter the range goes through.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FilterMode {
    /// Readings as they come.
    Raw,
    /// Median of the last three readings (removes single spikes).
    Median3,
    /// Median of three, then the α-β tracker PX4Flow tunes with SONAR_KAL_L1/L2.
    Median3AlphaBeta,
}

impl FilterMode {
    /// From a parameter value: 0 raw, 1 median, 2 median + α-β.
    pub fn from_index(index: u8) -> Option<FilterMode> {
        match index {
            0 => Some(FilterMode::Raw),
            1 => Some(FilterMode::Median3),
            2 => Some(FilterMode::Median3AlphaBeta),
            _ => None,
        }
    }

    /// The parameter value of this mode.
    pub fn index(self) -> u8 {
        match self {
            FilterMode::Raw => 0,
            FilterMode::Median3 => 1,
            FilterMode::Median3AlphaBeta => 2,
        }
    }
}

/// Gains of the α-β tracker, PX4Flow's SONAR_KAL_L1 and SONAR_KAL_L2.
///
/// With prediction x̂ = x + v·dt and residual r = z − x̂ the update is
/// x = x̂ + L1·r and v = v + L2·r: L1 is the position gain (dimensionless),
/// L2 the velocity gain in 1/s (β/dt of the textbook α-β filter; 6.2 at the
/// sensor's 10 Hz is β ≈ 0.62).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlphaBetaGains {
    /// Position gain (PX4Flow default 0.8461).
    pub l1: f32,
    /// Velocity gain, 1/s (PX4Flow default 6.2034).
    pub l2: f32,
}

impl Default for AlphaBetaGains {
    fn default() -> Self {
        AlphaBetaGains {
            l1: 0.8461,
            l2: 6.2034,
        }
    }
}

/// Readings further apart than this (several lost) restart the velocity at 0,
/// as PX4Flow does.
const ALPHA_BETA_MAX_DT_S: f32 = 0.25;

/// Range filter: raw, median of three, or median of three + α-β.
#[derive(Clone, Debug)]
pub struct RangeFilter {
    mode: FilterMode,
    gains: AlphaBetaGains,
    recent: [f32; 3],
    count: usize,
    state: Option<(Micros, f32, f32)>,
}

impl RangeFilter {
    /// A filter in `mode` with `gains` for the α-β stage.
    pub fn new(mode: FilterMode, gains: AlphaBetaGains) -> RangeFilter {
        RangeFilter {
            mode,
            gains,
            recent: [0.0; 3],
            count: 0,
            state: None,
        }
    }

    /// Changes the mode; the history is kept.
    pub fn set_mode(&mut self, mode: FilterMode) {
        self.mode = mode;
    }

    /// The mode in use.
    pub fn mode(&self) -> FilterMode {
        self.mode
    }

    /// Forgets the history (after a timeout or a no-target reading).
    pub fn reset(&mut self) {
        self.count = 0;
        self.state = None;
    }

    /// Filters a reading taken at `t_us`; returns the filtered distance.
    pub fn update(&mut self, t_us: Micros, distance_m: f32) -> f32 {
        self.recent[self.count % 3] = distance_m;
        self.count += 1;
        let median = if self.count >= 3 {
            median3(self.recent)
        } else {
            distance_m
        };
        let tracked = self.track(t_us, median);
        match self.mode {
            FilterMode::Raw => distance_m,
            FilterMode::Median3 => median,
            FilterMode::Median3AlphaBeta => tracked,
        }
    }

    /// α-β step, run in every mode so a mode switch starts from a settled state.
    fn track(&mut self, t_us: Micros, z: f32) -> f32 {
        let (x, v) = match self.state {
            None => (z, 0.0),
            Some((t_prev, x, v)) => {
                let dt = t_us.saturating_sub(t_prev) as f32 * 1e-6;
                let v = if dt > ALPHA_BETA_MAX_DT_S { 0.0 } else { v };
                let predicted = x + v * dt;
                let residual = z - predicted;
                (
                    predicted + self.gains.l1 * residual,
                    v + self.gains.l2 * residual,
                )
            }
        };
        self.state = Some((t_us, x, v));
        x
    }
}

fn median3(v: [f32; 3]) -> f32 {
    let [a, b, c] = v;
    a.max(b).min(a.min(b).max(c))
}

/// Filtered range with the "unknown after a timeout" rule (PX4Flow would
/// keep the last value forever).
#[derive(Clone, Debug)]
pub struct RangeTracker {
    filter: RangeFilter,
    timeout_us: Micros,
    last: Option<RangeSample>,
    last_frame_us: Option<Micros>,
    no_target: bool,
}

impl RangeTracker {
    /// A tracker that forgets the distance `timeout_us` after the last frame.
    pub fn new(filter: RangeFilter, timeout_us: Micros) -> RangeTracker {
        RangeTracker {
            filter,
            timeout_us,
            last: None,
            last_frame_us: None,
            no_target: false,
        }
    }

    /// The filter (to change its mode).
    pub fn filter_mut(&mut self) -> &mut RangeFilter {
        &mut self.filter
    }

    /// Takes a frame received at `t_us`; returns the filtered sample for a range.
    pub fn on_frame(&mut self, t_us: Micros, frame: HrlvFrame) -> Option<RangeSample> {
        if self
            .last_frame_us
            .is_some_and(|t| t_us.saturating_sub(t) > self.timeout_us)
        {
            self.filter.reset();
        }
        self.last_frame_us = Some(t_us);
        match frame {
            HrlvFrame::NoTarget => {
                self.no_target = true;
                self.filter.reset();
                None
            }
            HrlvFrame::Range(mm) => {
                self.no_target = false;
                let distance_m = self.filter.update(t_us, mm as f32 / 1000.0);
                let sample = RangeSample { t_us, distance_m };
                self.last = Some(sample);
                Some(sample)
            }
        }
    }

    /// The current distance, or None when unknown (no target, timed out, none yet).
    pub fn current(&self, now_us: Micros) -> Option<RangeSample> {
        let last = self.last?;
        let fresh = self
            .last_frame_us
            .is_some_and(|t| now_us.saturating_sub(t) <= self.timeout_us);
        (fresh && !self.no_target).then_some(last)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse_all(bytes: &[u8]) -> (heapless::Vec<HrlvFrame, 64>, ParserCounters) {
        let mut parser = HrlvParser::new();
        let mut frames = heapless::Vec::new();
        for &b in bytes {
            if let Some(f) = parser.push(b) {
                frames.push(f).unwrap();
            }
        }
        (frames, parser.counters())
    }

    #[test]
    fn parses_ranges_limits_and_no_target() {
        let (frames, counters) = parse_all(b"R0300\rR1234\rR4999\rR5000\r");
        assert_eq!(
            frames.as_slice(),
            [
                HrlvFrame::Range(300),
                HrlvFrame::Range(1234),
                HrlvFrame::Range(4999),
                HrlvFrame::NoTarget
            ]
        );
        assert_eq!(counters.frames, 4);
        assert_eq!(counters.bad_frames, 0);
    }

    #[test]
    fn resynchronises_after_garbage_and_counts_it() {
        let (frames, counters) =
            parse_all(b"\x00\xffR12R0456\rR12x4\rR0299\rR6000\rR07890\rR0800\r");
        assert_eq!(
            frames.as_slice(),
            [HrlvFrame::Range(456), HrlvFrame::Range(800)]
        );
        assert_eq!(counters.skipped_bytes, 5);
        assert_eq!(counters.bad_frames, 3);
        assert_eq!(counters.out_of_range, 2);
    }

    #[test]
    fn median_removes_a_single_spike() {
        let mut f = RangeFilter::new(FilterMode::Median3, AlphaBetaGains::default());
        let out: [f32; 5] = core::array::from_fn(|k| {
            let z = if k == 3 { 3.0 } else { 1.0 };
            f.update(k as Micros * 100_000, z)
        });
        assert_eq!(out, [1.0; 5]);
    }

    #[test]
    fn alpha_beta_follows_a_ramp_without_lag() {
        let mut f = RangeFilter::new(FilterMode::Median3AlphaBeta, AlphaBetaGains::default());
        let mut last = 0.0;
        for k in 0..60u64 {
            let z = 1.0 + 0.5 * k as f32 * 0.1; // 0.5 m/s climb, 10 Hz
            last = f.update(k * 100_000, z) - z;
        }
        // The median of three lags a ramp by one sample (5 cm); the tracker
        // settles to that lag, not more.
        assert!((last + 0.05).abs() < 0.005, "steady-state error {last}");
    }

    #[test]
    fn distance_becomes_unknown_after_the_timeout_and_on_no_target() {
        let mut t = RangeTracker::new(
            RangeFilter::new(FilterMode::Raw, AlphaBetaGains::default()),
            300_000,
        );
        assert_eq!(t.current(0), None);
        t.on_frame(1_000_000, HrlvFrame::Range(1500));
        assert_eq!(t.current(1_200_000).map(|s| s.distance_m), Some(1.5));
        assert_eq!(t.current(1_300_001), None);
        t.on_frame(1_400_000, HrlvFrame::NoTarget);
        assert_eq!(t.current(1_400_000), None);
        t.on_frame(1_500_000, HrlvFrame::Range(900));
        assert_eq!(t.current(1_500_000).map(|s| s.distance_m), Some(0.9));
    }
}
