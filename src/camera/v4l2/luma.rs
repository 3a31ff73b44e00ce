//! The pure parts of V4L2 capture: pixel formats and their luma planes,
//! buffer timestamps and frame-sequence gaps. No device needed.

use super::ffi::{fourcc, Timeval, BUF_FLAG_TIMESTAMP_MASK, BUF_FLAG_TIMESTAMP_MONOTONIC};
use crate::estimation::time::Micros;

/// A pixel format whose luma the backend reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    /// `GREY`: 8-bit luma only.
    Grey,
    /// `YUYV`: packed 4:2:2, luma in every other byte.
    Yuyv,
    /// `NV12`: 4:2:0, the luma plane first, then interleaved chroma.
    Nv12,
    /// `YU12` (I420): 4:2:0, the luma plane first, then U and V planes.
    Yu12,
}

impl PixelFormat {
    /// Every format, in the order the backend asks for them.
    pub const ALL: [PixelFormat; 4] = [Self::Grey, Self::Yuyv, Self::Nv12, Self::Yu12];

    /// The V4L2 code.
    pub fn fourcc(self) -> u32 {
        fourcc(match self {
            Self::Grey => b"GREY",
            Self::Yuyv => b"YUYV",
            Self::Nv12 => b"NV12",
            Self::Yu12 => b"YU12",
        })
    }

    /// The four-character name.
    pub fn name(self) -> String {
        fourcc_text(self.fourcc())
    }

    /// The format of a V4L2 code, if the backend reads it.
    pub fn from_fourcc(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.fourcc() == code)
    }

    /// The format named (case-insensitive).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(name))
    }

    /// Bytes of one row of luma samples at `width`, without padding.
    fn row_bytes(self, width: u32) -> usize {
        match self {
            Self::Yuyv => 2 * width as usize,
            _ => width as usize,
        }
    }
}

/// The text of a V4L2 format code, for messages.
pub fn fourcc_text(code: u32) -> String {
    code.to_le_bytes()
        .iter()
        .map(|&b| if b.is_ascii_graphic() { b as char } else { '?' })
        .collect()
}

/// A captured buffer that does not hold a whole frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ShortBuffer {
    /// Bytes the frame needs.
    pub needed: usize,
    /// Bytes the buffer holds.
    pub got: usize,
}

/// Copies the luma plane of a `width`×`height` frame of `format` with
/// rows `stride` bytes apart from `src` into `dst`, packed (`width` bytes
/// per row). Allocates nothing while `dst` has room for the frame.
pub fn copy_luma(
    format: PixelFormat,
    src: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    dst: &mut Vec<u8>,
) -> Result<(), ShortBuffer> {
    let row = format.row_bytes(width);
    let stride = stride.max(row);
    let needed = match height as usize {
        0 => 0,
        h => (h - 1) * stride + row,
    };
    if src.len() < needed {
        return Err(ShortBuffer {
            needed,
            got: src.len(),
        });
    }
    dst.clear();
    for line in src.chunks(stride).take(height as usize) {
        let line = &line[..row];
        match format {
            PixelFormat::Yuyv => dst.extend(line.iter().step_by(2)),
            _ => dst.extend_from_slice(line),
        }
    }
    Ok(())
}

/// Where a buffer's timestamp comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TimestampSource {
    /// The driver's CLOCK_MONOTONIC timestamp.
    Monotonic,
    /// The driver's timestamps are of another clock (or none): the time the
    /// frame was dequeued is taken instead.
    Dequeued,
}

impl TimestampSource {
    /// What the buffer flags say.
    pub fn of_flags(flags: u32) -> Self {
        if flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC {
            Self::Monotonic
        } else {
            Self::Dequeued
        }
    }
}

/// A buffer's time on CLOCK_MONOTONIC, µs: its own timestamp when the
/// driver takes it from that clock (and it is a valid time), else
/// `dequeued_us`.
pub fn frame_time(flags: u32, stamp: Timeval, dequeued_us: Micros) -> (Micros, TimestampSource) {
    if TimestampSource::of_flags(flags) == TimestampSource::Monotonic {
        let sec = u64::try_from(stamp.sec).ok();
        let usec = u64::try_from(stamp.usec).ok().filter(|&u| u < 1_000_000);
        if let Some(us) = sec
            .zip(usec)
            .and_then(|(s, u)| s.checked_mul(1_000_000)?.checked_add(u))
        {
            return (us, TimestampSource::Monotonic);
        }
    }
    (dequeued_us, TimestampSource::Dequeued)
}

/// Counts the frames the driver dropped, from the buffers' sequence
/// numbers (which count every frame the device captured).
#[derive(Clone, Copy, Debug, Default)]
pub struct SequenceGaps {
    last: Option<u32>,
    /// Frames missing between delivered ones, so far.
    pub dropped: u64,
}

impl SequenceGaps {
    /// Takes the next delivered buffer's sequence number; the frames
    /// missing before it.
    pub fn next(&mut self, sequence: u32) -> u32 {
        let missing = match self.last {
            Some(last) => sequence.wrapping_sub(last).wrapping_sub(1),
            None => 0,
        };
        // A number that went backwards is a restarted count, not 4 billion
        // lost frames.
        let missing = if missing > u32::MAX / 2 { 0 } else { missing };
        self.last = Some(sequence);
        self.dropped += u64::from(missing);
        missing
    }

    /// Forgets the last number (the stream restarted).
    pub fn restart(&mut self) {
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::v4l2::ffi::BUF_FLAG_ERROR;

    #[test]
    fn every_format_gives_its_luma_packed_whatever_the_stride() {
        // A 3×2 frame; luma values 10 + 10·row + column.
        let luma = [10u8, 11, 12, 20, 21, 22];
        let grey_padded = [10, 11, 12, 0, 20, 21, 22, 0];
        let yuyv = [10, 1, 11, 2, 12, 3, 20, 4, 21, 5, 22, 6];
        let nv12 = [10, 11, 12, 20, 21, 22, 128, 128, 128, 128];
        let mut out = Vec::with_capacity(6);
        let cases: [(PixelFormat, &[u8], usize); 4] = [
            (PixelFormat::Grey, &grey_padded, 4),
            (PixelFormat::Yuyv, &yuyv, 6),
            (PixelFormat::Nv12, &nv12, 3),
            (PixelFormat::Yu12, &nv12, 0),
        ];
        for (format, src, stride) in cases {
            copy_luma(format, src, 3, 2, stride, &mut out).unwrap();
            assert_eq!(out, luma, "{format:?}");
        }
        assert_eq!(out.capacity(), 6, "no allocation");
        // The last row needs no padding after it.
        copy_luma(PixelFormat::Grey, &grey_padded[..7], 3, 2, 4, &mut out).unwrap();
        assert_eq!(
            copy_luma(PixelFormat::Yuyv, &yuyv[..11], 3, 2, 6, &mut out),
            Err(ShortBuffer {
                needed: 12,
                got: 11
            })
        );
    }

    #[test]
    fn formats_by_name_and_code() {
        for f in PixelFormat::ALL {
            assert_eq!(PixelFormat::from_fourcc(f.fourcc()), Some(f));
            assert_eq!(PixelFormat::from_name(&f.name().to_lowercase()), Some(f));
        }
        let names: Vec<String> = PixelFormat::ALL.iter().map(|f| f.name()).collect();
        assert_eq!(names, ["GREY", "YUYV", "NV12", "YU12"]);
        assert_eq!(PixelFormat::Yuyv.fourcc(), 0x5659_5559);
        assert_eq!(PixelFormat::from_fourcc(fourcc(b"MJPG")), None);
        assert_eq!(PixelFormat::from_name("RGB3"), None);
        assert_eq!(fourcc_text(0x0102_0304), "????");
    }

    #[test]
    fn monotonic_stamps_are_used_others_replaced_by_the_dequeue_time() {
        let stamp = Timeval {
            sec: 12,
            usec: 345_678,
        };
        let mono = BUF_FLAG_TIMESTAMP_MONOTONIC | BUF_FLAG_ERROR;
        assert_eq!(
            frame_time(mono, stamp, 99),
            (12_345_678, TimestampSource::Monotonic)
        );
        // Unknown (0) and copy (0x4000) timestamps are not CLOCK_MONOTONIC.
        for flags in [0, 0x4000] {
            assert_eq!(
                frame_time(flags, stamp, 99),
                (99, TimestampSource::Dequeued)
            );
        }
        for bad in [
            Timeval { sec: -1, usec: 0 },
            Timeval {
                sec: 1,
                usec: 1_000_000,
            },
        ] {
            assert_eq!(frame_time(mono, bad, 7).1, TimestampSource::Dequeued);
        }
    }

    #[test]
    fn sequence_gaps_count_dropped_frames_and_survive_wrap_and_restart() {
        let mut gaps = SequenceGaps::default();
        let missing: Vec<u32> = [5, 6, 9, 10].iter().map(|&s| gaps.next(s)).collect();
        assert_eq!(missing, [0, 0, 2, 0]);
        assert_eq!(gaps.next(u32::MAX), 0, "a count that restarted lower");
        assert_eq!(gaps.next(1), 1, "wrapped past 0");
        gaps.restart();
        assert_eq!(gaps.next(100), 0);
        assert_eq!(gaps.dropped, 3);
    }
}
