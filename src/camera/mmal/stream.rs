//! The frame thread's side of the MMAL backend: buffers from the ring,
//! paired with frame times, mapped onto CLOCK_MONOTONIC, into a
//! [`VideoFrame`]. Pure Rust: it runs on the host against scripted
//! buffers.

use std::time::Duration;

use super::clock::ClockMap;
use super::pairing::{classify, BufferKind, PairCounts, Paired, Pairer};
use super::ring::{Consumer, Record};
use crate::camera::VideoFrame;
use crate::estimation::flow::cme;

/// Why no frame came.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StreamError {
    /// No buffer came for the stall timeout.
    Stall(Duration),
    /// A callback raised an MMAL error event with this status.
    Event(u32),
}

/// Counts of what the stream dropped, beside the pairing's.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StreamCounts {
    /// What the pairing saw.
    pub pairing: PairCounts,
    /// Vector buffers of the wrong size (or cut in the ring).
    pub bad_size: u32,
    /// Frames dropped because no STC mapping existed yet.
    pub untimed: u32,
    /// Buffers the callback dropped because the ring was full.
    pub overflows: u32,
}

/// Ring → pairing → clock mapping → frame.
pub struct CmeStream {
    rx: Consumer,
    pairer: Pairer,
    /// The STC → CLOCK_MONOTONIC mapping (the backend refreshes it).
    pub clock: ClockMap,
    width: u32,
    height: u32,
    bad_size: u32,
    untimed: u32,
}

impl CmeStream {
    /// Reads `rx` for frames of `width`×`height`.
    pub fn new(rx: Consumer, width: u32, height: u32) -> Self {
        Self {
            rx,
            pairer: Pairer::new(),
            clock: ClockMap::new(),
            width,
            height,
            bad_size: 0,
            untimed: 0,
        }
    }

    /// What was dropped or could not be paired so far.
    pub fn counts(&self) -> StreamCounts {
        StreamCounts {
            pairing: self.pairer.counts(),
            bad_size: self.bad_size,
            untimed: self.untimed,
            overflows: self.rx.overflows(),
        }
    }

    /// Fills `video` with the next frame: its CME vectors, or no motion
    /// (intra frame, lost vectors, resynchronisation). `Err` when no buffer
    /// at all came within `stall` of the last one, or when an error event
    /// was raised.
    pub fn next(&mut self, video: &mut VideoFrame, stall: Duration) -> Result<(), StreamError> {
        loop {
            let popped = self.rx.pop_wait(stall, |r| Self::copy_out(r, video));
            if let Some(status) = self.rx.alarmed() {
                return Err(StreamError::Event(status));
            }
            let seen = popped.ok_or(StreamError::Stall(stall))?;
            if self.take(seen, video) {
                return Ok(());
            }
        }
    }

    /// Copies a vector buffer's bytes into `video` (coded data is not
    /// kept) and returns what else the record says.
    fn copy_out(r: Record<'_>, video: &mut VideoFrame) -> Seen {
        if classify(r.flags) == BufferKind::Vectors {
            video.data.clear();
            video.data.extend_from_slice(r.data);
        }
        Seen {
            flags: r.flags,
            pts_us: r.pts_us,
            after_loss: r.after_loss,
            truncated: r.truncated,
        }
    }

    /// Pairs one buffer; `true` when `video` now holds a frame.
    fn take(&mut self, seen: Seen, video: &mut VideoFrame) -> bool {
        if seen.after_loss {
            self.pairer.discontinuity();
        }
        let expected = cme::frame_bytes(self.width, self.height);
        let vectors = classify(seen.flags) == BufferKind::Vectors;
        if vectors && (seen.truncated || video.data.len() != expected) {
            self.bad_size += 1;
            self.pairer.discontinuity();
            return false;
        }
        let (pts_us, motion) = match self.pairer.push(seen.flags, seen.pts_us) {
            Paired::Vectors { pts_us } => (pts_us, true),
            Paired::NoMotion { pts_us, .. } => (pts_us, false),
            Paired::Nothing => return false,
        };
        let Some(t_us) = self.clock.to_monotonic(pts_us) else {
            self.untimed += 1;
            self.pairer.resync();
            return false;
        };
        if motion {
            video.t_us = t_us;
            video.width = self.width;
            video.height = self.height;
            video.motion = true;
        } else {
            video.mark_no_motion(t_us, self.width, self.height);
        }
        true
    }
}

/// One ring record without its payload.
#[derive(Clone, Copy, Debug)]
struct Seen {
    flags: u32,
    pts_us: i64,
    after_loss: bool,
    truncated: bool,
}

#[cfg(test)]
mod tests {
    use super::super::pairing::{FLAG_CODECSIDEINFO, FLAG_CONFIG, FLAG_FRAME_END, FLAG_KEYFRAME};
    use super::super::ring::{ring, Producer};
    use super::*;
    use crate::camera::PayloadKind;

    const W: u32 = 64;
    const H: u32 = 32;
    const DATA: u32 = FLAG_FRAME_END;
    const KEY: u32 = FLAG_FRAME_END | FLAG_KEYFRAME;
    const SIDE: u32 = FLAG_CODECSIDEINFO | FLAG_FRAME_END;
    const WAIT: Duration = Duration::from_millis(20);

    fn setup() -> (Producer, CmeStream, VideoFrame) {
        let bytes = cme::frame_bytes(W, H);
        let (tx, rx) = ring(16, bytes);
        let mut stream = CmeStream::new(rx, W, H);
        // STC 0 is monotonic 1 s.
        stream.clock.update(0, 1_000_000, 1_000_000);
        (
            tx,
            stream,
            VideoFrame::with_capacity(PayloadKind::Cme, bytes),
        )
    }

    fn vectors(v: u8) -> Vec<u8> {
        vec![v; cme::frame_bytes(W, H)]
    }

    #[test]
    fn frames_carry_their_vectors_at_the_coded_frames_time() {
        let (mut tx, mut s, mut video) = setup();
        tx.push(FLAG_CONFIG | FLAG_FRAME_END, 0, &[]);
        tx.push(KEY, 0, &[]);
        tx.push(DATA, 33_333, &[]);
        tx.push(SIDE, 12, &vectors(2));
        s.next(&mut video, WAIT).unwrap();
        assert_eq!((video.t_us, video.motion), (1_000_000, false));
        assert!(video.data.is_empty());
        s.next(&mut video, WAIT).unwrap();
        assert_eq!((video.t_us, video.motion), (1_033_333, true));
        assert_eq!((video.width, video.height), (W, H));
        assert_eq!(video.data, vectors(2));
        assert_eq!(s.next(&mut video, WAIT), Err(StreamError::Stall(WAIT)));
    }

    #[test]
    fn an_error_event_ends_the_stream_with_its_status() {
        let (mut tx, mut s, mut video) = setup();
        tx.push(DATA, 10, &[]);
        s.rx.alarm().raise(3);
        assert_eq!(s.next(&mut video, WAIT), Err(StreamError::Event(3)));
    }

    #[test]
    fn wrong_sized_vectors_are_counted_and_resynchronise() {
        let (mut tx, mut s, mut video) = setup();
        tx.push(DATA, 10, &[]);
        tx.push(SIDE, 0, &[1, 2, 3]);
        tx.push(DATA, 20, &[]);
        tx.push(SIDE, 0, &vectors(1));
        s.next(&mut video, WAIT).unwrap();
        assert_eq!((video.t_us, video.motion), (1_000_020, false));
        assert_eq!(s.counts().bad_size, 1);
    }

    #[test]
    fn frames_before_the_first_clock_reading_are_dropped() {
        let bytes = cme::frame_bytes(W, H);
        let (mut tx, rx) = ring(8, bytes);
        let mut s = CmeStream::new(rx, W, H);
        let mut video = VideoFrame::with_capacity(PayloadKind::Cme, bytes);
        tx.push(DATA, 10, &[]);
        tx.push(SIDE, 0, &vectors(1));
        assert_eq!(s.next(&mut video, WAIT), Err(StreamError::Stall(WAIT)));
        s.clock.update(0, 500, 500);
        tx.push(DATA, 20, &[]);
        tx.push(SIDE, 0, &vectors(1));
        tx.push(DATA, 30, &[]);
        tx.push(SIDE, 0, &vectors(1));
        s.next(&mut video, WAIT).unwrap();
        assert_eq!((video.t_us, video.motion), (520, false));
        s.next(&mut video, WAIT).unwrap();
        assert_eq!((video.t_us, video.motion), (530, true));
        assert_eq!(s.counts().untimed, 1);
    }
}
