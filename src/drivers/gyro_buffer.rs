//! The pipeline's side of the gyro queue: keeps recent samples and hands out,
//! for a frame interval [t_prev, t_cur], exactly the samples that bracket it
//! (the last at or before t_prev through the first at or after t_cur), so the
//! pipeline can interpolate at both ends and integrate in between. It says
//! when an interval is not fully covered (gyro lost, FIFO overrun, not yet
//! arrived) so the consumer reports it instead of integrating a hole.

use crate::drivers::gyro::GyroEvent;
use crate::estimation::time::Micros;
use crate::estimation::GyroSample;
use heapless::spsc::Consumer;
use heapless::Deque;

/// Samples kept (0.64 s at 800 Hz, several frame intervals at any frame rate).
pub const CAPACITY: usize = 512;
/// Gap markers kept.
pub const GAP_CAPACITY: usize = 16;

/// Why a window is not complete.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Incomplete {
    /// No sample in the buffer at all.
    NoData,
    /// No sample at or before the interval start (lost or already discarded).
    StartNotCovered,
    /// No sample at or after the interval end yet.
    EndNotCovered,
    /// A reported gap (overrun, bus error, gyro lost) overlaps the interval.
    Gap,
    /// Two consecutive samples are further apart than allowed.
    SparseSamples,
    /// The output slice was too small for every sample.
    Truncated,
}

/// The samples for one interval.
#[derive(Debug, PartialEq)]
pub struct GyroWindow<'a> {
    /// Samples in time order, bracketing the interval when complete.
    pub samples: &'a [GyroSample],
    /// Why the interval is not fully covered, if it is not.
    pub incomplete: Option<Incomplete>,
}

impl GyroWindow<'_> {
    /// Every instant of the interval is covered by samples.
    pub fn is_complete(&self) -> bool {
        self.incomplete.is_none()
    }

    /// ∫ rate dt over [t0, t1] in rad (linear interpolation between samples
    /// and at both ends, as the pipeline integrates); None unless the window
    /// is complete.
    pub fn integrate(&self, t0: Micros, t1: Micros) -> Option<[f32; 3]> {
        if !self.is_complete() {
            return None;
        }
        crate::estimation::motion::gyro::integrate(self.samples, t0, t1, 0, [0.0; 3])
            .map(|r| r.angle)
    }
}

/// Recent gyro samples and gap markers.
#[derive(Debug)]
pub struct GyroBuffer {
    samples: Deque<GyroSample, CAPACITY>,
    gaps: Deque<(Micros, Micros), GAP_CAPACITY>,
    max_spacing_us: Micros,
    out_of_order: u32,
}

impl GyroBuffer {
    /// A buffer that considers two samples further apart than
    /// `max_spacing_us` a hole (e.g. three nominal sample periods).
    pub fn new(max_spacing_us: Micros) -> GyroBuffer {
        GyroBuffer {
            samples: Deque::new(),
            gaps: Deque::new(),
            max_spacing_us,
            out_of_order: 0,
        }
    }

    /// Samples dropped because they were not newer than the previous one.
    pub fn out_of_order(&self) -> u32 {
        self.out_of_order
    }

    /// Newest sample time.
    pub fn newest_us(&self) -> Option<Micros> {
        self.samples.back().map(|s| s.t_us)
    }

    /// Adds one event; the oldest sample is discarded when full.
    pub fn push(&mut self, event: GyroEvent) {
        match event {
            GyroEvent::Sample(sample) => {
                if self.newest_us().is_some_and(|t| sample.t_us <= t) {
                    self.out_of_order += 1;
                    return;
                }
                if self.samples.is_full() {
                    self.samples.pop_front();
                }
                let _ = self.samples.push_back(sample);
            }
            GyroEvent::Gap {
                after_us,
                before_us,
            } => {
                if self.gaps.is_full() {
                    self.gaps.pop_front();
                }
                let _ = self.gaps.push_back((after_us, before_us));
            }
        }
    }

    /// Moves everything waiting in the queue into the buffer; returns the count.
    pub fn fill_from(&mut self, queue: &mut Consumer<'_, GyroEvent>) -> usize {
        let mut n = 0;
        while let Some(event) = queue.dequeue() {
            self.push(event);
            n += 1;
        }
        n
    }

    /// Copies the samples bracketing [t0, t1] into `out` and discards samples
    /// no later interval (starting at or after `t0`) can need.
    pub fn window<'o>(
        &mut self,
        t0: Micros,
        t1: Micros,
        out: &'o mut [GyroSample],
    ) -> GyroWindow<'o> {
        let (first, incomplete_start) = match self.samples.iter().rposition(|s| s.t_us <= t0) {
            Some(i) => (i, None),
            None if self.samples.is_empty() => {
                return GyroWindow {
                    samples: &out[..0],
                    incomplete: Some(Incomplete::NoData),
                }
            }
            None => (0, Some(Incomplete::StartNotCovered)),
        };
        let mut count = 0;
        let mut reached_end = false;
        let mut sparse = false;
        let mut previous: Option<Micros> = None;
        for sample in self.samples.iter().skip(first) {
            if count == out.len() {
                break;
            }
            if previous.is_some_and(|p| sample.t_us - p > self.max_spacing_us) {
                sparse = true;
            }
            previous = Some(sample.t_us);
            out[count] = *sample;
            count += 1;
            if sample.t_us >= t1 {
                reached_end = true;
                break;
            }
        }
        let gap = self.gaps.iter().any(|&(a, b)| a < t1 && b > t0);
        let truncated =
            !reached_end && count == out.len() && self.newest_us().is_some_and(|t| t >= t1);
        let incomplete = incomplete_start.or(if truncated {
            Some(Incomplete::Truncated)
        } else if !reached_end {
            Some(Incomplete::EndNotCovered)
        } else if gap {
            Some(Incomplete::Gap)
        } else if sparse {
            Some(Incomplete::SparseSamples)
        } else {
            None
        });
        self.discard_before(first);
        GyroWindow {
            samples: &out[..count],
            incomplete,
        }
    }

    fn discard_before(&mut self, index: usize) {
        for _ in 0..index {
            self.samples.pop_front();
        }
        let oldest = self.samples.front().map_or(Micros::MAX, |s| s.t_us);
        while self.gaps.front().is_some_and(|&(_, b)| b <= oldest) {
            self.gaps.pop_front();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t_us: Micros) -> GyroEvent {
        GyroEvent::Sample(GyroSample {
            t_us,
            rate: [t_us as f32, 0.0, 0.0],
        })
    }

    #[test]
    fn window_brackets_the_interval_exactly() {
        let mut buffer = GyroBuffer::new(3_750);
        for k in 0..100 {
            buffer.push(sample(1_000 + k * 1_250));
        }
        let mut out = [GyroSample::default(); 64];
        // Interval 10_000..40_000: last sample ≤ 10_000 is 9_750, first ≥ 40_000 is 41_000.
        let w = buffer.window(10_000, 40_000, &mut out);
        assert!(w.is_complete());
        assert_eq!(w.samples.first().unwrap().t_us, 9_750);
        assert_eq!(w.samples.last().unwrap().t_us, 41_000);
        assert_eq!(w.samples.len(), 26);
        // The next interval starts where this one ended.
        let w = buffer.window(40_000, 70_000, &mut out);
        assert!(w.is_complete());
        assert_eq!(w.samples.first().unwrap().t_us, 39_750);
        assert_eq!(w.samples.last().unwrap().t_us, 71_000);
    }

    #[test]
    fn integration_interpolates_at_both_ends() {
        let mut buffer = GyroBuffer::new(3_750);
        // Rate about x grows linearly: r(t) = t (in s) rad/s, sampled every 1.25 ms.
        for k in 0..100u64 {
            let t_us = 1_000 + k * 1_250;
            buffer.push(GyroEvent::Sample(GyroSample {
                t_us,
                rate: [t_us as f32 * 1e-6, 1.0, 0.0],
            }));
        }
        let mut out = [GyroSample::default(); 64];
        let (t0, t1) = (10_300, 43_900);
        let w = buffer.window(t0, t1, &mut out);
        let angle = w.integrate(t0, t1).unwrap();
        let (a, b) = (t0 as f32 * 1e-6, t1 as f32 * 1e-6);
        assert!((angle[0] - 0.5 * (b * b - a * a)).abs() < 1e-7);
        assert!((angle[1] - (b - a)).abs() < 1e-6);
        let w = buffer.window(43_900, 200_000, &mut out);
        assert_eq!(w.integrate(43_900, 200_000), None);
    }

    #[test]
    fn an_interval_past_the_newest_sample_is_not_covered() {
        let mut buffer = GyroBuffer::new(3_750);
        for k in 0..10 {
            buffer.push(sample(k * 1_250));
        }
        let mut out = [GyroSample::default(); 64];
        let w = buffer.window(5_000, 20_000, &mut out);
        assert_eq!(w.incomplete, Some(Incomplete::EndNotCovered));
    }

    #[test]
    fn gaps_and_holes_make_a_window_incomplete() {
        let mut buffer = GyroBuffer::new(3_750);
        for k in 0..10 {
            buffer.push(sample(k * 1_250));
        }
        buffer.push(GyroEvent::Gap {
            after_us: 11_250,
            before_us: 30_000,
        });
        for k in 0..10 {
            buffer.push(sample(30_000 + k * 1_250));
        }
        let mut out = [GyroSample::default(); 64];
        assert_eq!(buffer.window(2_000, 8_000, &mut out).incomplete, None);
        assert_eq!(
            buffer.window(8_000, 32_000, &mut out).incomplete,
            Some(Incomplete::Gap)
        );
        assert_eq!(buffer.window(32_000, 38_000, &mut out).incomplete, None);
        // A hole without a marker is caught by the spacing limit.
        buffer.push(sample(60_000));
        assert_eq!(
            buffer.window(38_000, 60_000, &mut out).incomplete,
            Some(Incomplete::SparseSamples)
        );
    }

    #[test]
    fn out_of_order_samples_are_dropped_and_counted() {
        let mut buffer = GyroBuffer::new(3_750);
        buffer.push(sample(2_000));
        buffer.push(sample(1_000));
        buffer.push(sample(2_000));
        assert_eq!(buffer.out_of_order(), 2);
        assert_eq!(buffer.newest_us(), Some(2_000));
    }

    #[test]
    fn fills_from_an_spsc_queue() {
        let mut queue: heapless::spsc::Queue<GyroEvent, 8> = heapless::spsc::Queue::new();
        let (mut producer, mut consumer) = queue.split();
        for k in 1..=5 {
            producer.enqueue(sample(k * 1_000)).unwrap();
        }
        let mut buffer = GyroBuffer::new(3_750);
        assert_eq!(buffer.fill_from(&mut consumer), 5);
        assert_eq!(buffer.newest_us(), Some(5_000));
    }
}
