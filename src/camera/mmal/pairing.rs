//! Pairing the encoder's vector buffers with frame times.
//!
//! With inline vectors on, the H.264 encoder's output port delivers, per
//! frame N: the coded data (flag FRAME_END on its last buffer, KEYFRAME on
//! an intra frame; stream headers carry CONFIG), then one buffer flagged
//! CODECSIDEINFO|FRAME_END with the CME vectors between frames N−1 and N.
//! The side-info buffer's own PTS is unreliable, so it takes the PTS of
//! the coded frame before it. An intra frame has no vectors; a vector
//! buffer may be missing. Neither is ever paired with another frame's time:
//! the frame is delivered without motion information instead, which
//! restarts the flow interval at its time.

/// `MMAL_BUFFER_HEADER_FLAG_FRAME_END`.
pub const FLAG_FRAME_END: u32 = 1 << 2;
/// `MMAL_BUFFER_HEADER_FLAG_KEYFRAME`.
pub const FLAG_KEYFRAME: u32 = 1 << 3;
/// `MMAL_BUFFER_HEADER_FLAG_CONFIG` (stream headers).
pub const FLAG_CONFIG: u32 = 1 << 5;
/// `MMAL_BUFFER_HEADER_FLAG_CODECSIDEINFO` (the vector buffers).
pub const FLAG_CODECSIDEINFO: u32 = 1 << 7;
/// `MMAL_TIME_UNKNOWN`: a PTS the component did not know.
pub const TIME_UNKNOWN: i64 = i64::MIN;

/// What one encoder output buffer is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BufferKind {
    /// SPS/PPS stream headers.
    Header,
    /// A piece of a coded frame; `end` on its last piece.
    Coded { end: bool, key: bool },
    /// The CME vectors of the frame before.
    Vectors,
}

/// Classifies a buffer by its flags.
pub fn classify(flags: u32) -> BufferKind {
    if flags & FLAG_CODECSIDEINFO != 0 {
        BufferKind::Vectors
    } else if flags & FLAG_CONFIG != 0 {
        BufferKind::Header
    } else {
        BufferKind::Coded {
            end: flags & FLAG_FRAME_END != 0,
            key: flags & FLAG_KEYFRAME != 0,
        }
    }
}

/// Why a frame is delivered without motion information.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gap {
    /// An intra frame: the encoder computes no vectors for it.
    Intra,
    /// Its vector buffer never came.
    MissingVectors,
    /// The frame before it could not be timed (unknown PTS or a
    /// discontinuity), so its vectors span an unknown interval.
    Resync,
}

/// What the pairing makes of one buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Paired {
    /// The buffer's vectors belong to the frame at `pts_us`.
    Vectors { pts_us: i64 },
    /// The frame at `pts_us` has no usable vectors.
    NoMotion { pts_us: i64, gap: Gap },
    /// Nothing to deliver yet.
    Nothing,
}

/// Counts of what the pairing could not pair.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PairCounts {
    /// Frames delivered with their vectors.
    pub paired: u32,
    /// Intra frames (no vectors).
    pub intra: u32,
    /// Non-intra frames whose vector buffer did not come.
    pub missing_vectors: u32,
    /// Vector buffers with no coded frame before them.
    pub unpaired_vectors: u32,
    /// Frames (or their vectors) dropped for an unknown PTS.
    pub unknown_pts: u32,
    /// Buffers lost before pairing (ring overrun, wrong size).
    pub discontinuities: u32,
}

/// A coded frame waiting for its vector buffer.
#[derive(Clone, Copy, Debug)]
struct Pending {
    pts_us: i64,
    key: bool,
}

/// The pairing state machine, fed every buffer in port order.
#[derive(Debug, Default)]
pub struct Pairer {
    pending: Option<Pending>,
    /// The next deliverable frame's vectors span an unknown interval.
    resync: bool,
    counts: PairCounts,
}

impl Pairer {
    /// A pairer at the start of a stream.
    pub fn new() -> Self {
        Self::default()
    }

    /// What could not be paired so far.
    pub fn counts(&self) -> PairCounts {
        self.counts
    }

    /// Feeds one buffer (its flags and PTS in µs, `TIME_UNKNOWN` if none).
    pub fn push(&mut self, flags: u32, pts_us: i64) -> Paired {
        match classify(flags) {
            BufferKind::Header | BufferKind::Coded { end: false, .. } => Paired::Nothing,
            BufferKind::Coded { end: true, key } => {
                let before = self.pending.replace(Pending { pts_us, key });
                before.map_or(Paired::Nothing, |p| self.without_vectors(p))
            }
            BufferKind::Vectors => match self.pending.take() {
                None => {
                    self.counts.unpaired_vectors += 1;
                    Paired::Nothing
                }
                Some(p) if p.key => self.without_vectors(p),
                Some(p) => self.with_vectors(p),
            },
        }
    }

    /// Buffers were lost between the last one fed and the next: forget the
    /// waiting frame, and deliver the next one without motion.
    pub fn discontinuity(&mut self) {
        self.counts.discontinuities += 1;
        self.resync();
    }

    /// Forgets the waiting frame and delivers the next one without motion
    /// (the caller could not use the last frame delivered).
    pub fn resync(&mut self) {
        self.pending = None;
        self.resync = true;
    }

    fn with_vectors(&mut self, p: Pending) -> Paired {
        if p.pts_us == TIME_UNKNOWN {
            self.counts.unknown_pts += 1;
            self.resync = true;
            return Paired::Nothing;
        }
        if self.resync {
            self.resync = false;
            return Paired::NoMotion {
                pts_us: p.pts_us,
                gap: Gap::Resync,
            };
        }
        self.counts.paired += 1;
        Paired::Vectors { pts_us: p.pts_us }
    }

    fn without_vectors(&mut self, p: Pending) -> Paired {
        let gap = if p.key {
            self.counts.intra += 1;
            Gap::Intra
        } else {
            self.counts.missing_vectors += 1;
            Gap::MissingVectors
        };
        if p.pts_us == TIME_UNKNOWN {
            self.counts.unknown_pts += 1;
            self.resync = true;
            return Paired::Nothing;
        }
        self.resync = false;
        Paired::NoMotion {
            pts_us: p.pts_us,
            gap,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: u32 = FLAG_CONFIG | FLAG_FRAME_END; // 0x24
    const DATA: u32 = FLAG_FRAME_END; // 0x04
    const KEY: u32 = FLAG_FRAME_END | FLAG_KEYFRAME; // 0x0c
    const SIDE: u32 = FLAG_CODECSIDEINFO | FLAG_FRAME_END; // 0x84

    /// Feeds (flags, pts) and collects what is delivered.
    fn run(pairer: &mut Pairer, script: &[(u32, i64)]) -> Vec<Paired> {
        script
            .iter()
            .map(|&(f, t)| pairer.push(f, t))
            .filter(|p| *p != Paired::Nothing)
            .collect()
    }

    #[test]
    fn the_flags_mean_what_the_encoder_sends() {
        assert_eq!((HEADER, DATA, SIDE), (0x24, 0x04, 0x84));
        assert_eq!(classify(HEADER), BufferKind::Header);
        assert_eq!(classify(SIDE), BufferKind::Vectors);
        assert_eq!(
            classify(0),
            BufferKind::Coded {
                end: false,
                key: false
            }
        );
        assert_eq!(
            classify(KEY),
            BufferKind::Coded {
                end: true,
                key: true
            }
        );
    }

    #[test]
    fn vectors_take_the_time_of_the_frame_before_them() {
        let mut p = Pairer::new();
        // Headers, intra frame 0 (no vectors), then P frames 1 and 2 split
        // in two pieces, each followed by its vectors with a bogus PTS.
        let script = [
            (HEADER, TIME_UNKNOWN),
            (KEY, 1000),
            (0, 2000),
            (DATA, 2000),
            (SIDE, 999_999),
            (0, 3000),
            (DATA, 3000),
            (SIDE, 7),
        ];
        let got = run(&mut p, &script);
        assert_eq!(
            got,
            [
                Paired::NoMotion {
                    pts_us: 1000,
                    gap: Gap::Intra
                },
                Paired::Vectors { pts_us: 2000 },
                Paired::Vectors { pts_us: 3000 },
            ]
        );
        assert_eq!((p.counts().paired, p.counts().intra), (2, 1));
    }

    #[test]
    fn a_missing_vector_buffer_is_counted_not_mispaired() {
        let mut p = Pairer::new();
        let script = [
            (DATA, 1000),
            (SIDE, 0),
            (DATA, 2000), // its vectors never come
            (DATA, 3000),
            (SIDE, 0),
        ];
        let got = run(&mut p, &script);
        assert_eq!(
            got,
            [
                Paired::Vectors { pts_us: 1000 },
                Paired::NoMotion {
                    pts_us: 2000,
                    gap: Gap::MissingVectors
                },
                Paired::Vectors { pts_us: 3000 },
            ]
        );
        assert_eq!(p.counts().missing_vectors, 1);
    }

    #[test]
    fn vectors_after_an_intra_frame_are_not_used() {
        let mut p = Pairer::new();
        let got = run(&mut p, &[(KEY, 1000), (SIDE, 0), (DATA, 2000), (SIDE, 0)]);
        assert_eq!(
            got,
            [
                Paired::NoMotion {
                    pts_us: 1000,
                    gap: Gap::Intra
                },
                Paired::Vectors { pts_us: 2000 },
            ]
        );
    }

    #[test]
    fn an_unknown_pts_drops_the_frame_and_resyncs_the_next() {
        let mut p = Pairer::new();
        let script = [
            (DATA, 1000),
            (SIDE, 0),
            (DATA, TIME_UNKNOWN),
            (SIDE, 0),
            (DATA, 3000),
            (SIDE, 0),
            (DATA, 4000),
            (SIDE, 0),
        ];
        let got = run(&mut p, &script);
        assert_eq!(
            got,
            [
                Paired::Vectors { pts_us: 1000 },
                Paired::NoMotion {
                    pts_us: 3000,
                    gap: Gap::Resync
                },
                Paired::Vectors { pts_us: 4000 },
            ]
        );
        assert_eq!(p.counts().unknown_pts, 1);
    }

    #[test]
    fn stray_vectors_and_lost_buffers_are_counted() {
        let mut p = Pairer::new();
        assert_eq!(p.push(SIDE, 0), Paired::Nothing);
        assert_eq!(p.counts().unpaired_vectors, 1);
        p.push(DATA, 1000);
        p.discontinuity();
        // The waiting frame is forgotten: these vectors have no frame.
        assert_eq!(p.push(SIDE, 0), Paired::Nothing);
        let got = run(&mut p, &[(DATA, 3000), (SIDE, 0), (DATA, 4000), (SIDE, 0)]);
        assert_eq!(
            got,
            [
                Paired::NoMotion {
                    pts_us: 3000,
                    gap: Gap::Resync
                },
                Paired::Vectors { pts_us: 4000 },
            ]
        );
        assert_eq!(
            (p.counts().unpaired_vectors, p.counts().discontinuities),
            (2, 1)
        );
    }
}
