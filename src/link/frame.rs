//! MAVLink frame boundaries and CRC, as a pure parser: bytes in, CRC-valid
//! frames and a count of junk bytes out. No I/O, no allocation, no state
//! beyond what [`StreamParser`] buffers, so it can be fuzzed directly.
//!
//! Two ways in, one per kind of link:
//! - [`scan_datagram`]: one UDP datagram is one unit. A frame that does not
//!   end inside the datagram is junk; nothing carries over to the next one,
//!   so garbage in one datagram cannot delay a frame in the next.
//! - [`StreamParser`]: a serial byte stream. An incomplete frame at the end
//!   of a read waits for the bytes that complete it.
//!
//! A candidate frame starts at a marker (0xFE MAVLink 1, 0xFD MAVLink 2) and
//! is accepted when its CRC (with the common dialect's CRC_EXTRA) matches;
//! otherwise the search resumes at the byte after the marker, so a frame
//! hidden inside a bad candidate is still found. MAVLink 2 frames with
//! incompatibility flags other than "signed" are refused, as the protocol
//! requires.

use mavlink::dialects::common::MavMessage;
use mavlink::{calculate_crc, MavlinkVersion, Message, MAV_STX, MAV_STX_V2};

/// Bytes after the marker of a MAVLink 1 header.
const V1_HEADER: usize = 5;
/// Bytes after the marker of a MAVLink 2 header.
const V2_HEADER: usize = 9;
/// Bytes of the CRC.
const CRC_LEN: usize = 2;
/// Bytes of a MAVLink 2 signature (link id, timestamp, signature).
pub const SIGNATURE_LEN: usize = 13;
/// MAVLink 2 incompatibility flag: the frame is signed.
pub const IFLAG_SIGNED: u8 = 0x01;
/// The longest frame on the wire (MAVLink 2, 255-byte payload, signed).
pub const MAX_FRAME_LEN: usize = 1 + V2_HEADER + 255 + CRC_LEN + SIGNATURE_LEN;

/// One CRC-valid frame, borrowed from the bytes it was found in.
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    bytes: &'a [u8],
    version: MavlinkVersion,
}

impl<'a> Frame<'a> {
    /// The whole frame as it was on the wire.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// MAVLink 1 or 2.
    pub fn version(&self) -> MavlinkVersion {
        self.version
    }

    fn header_len(&self) -> usize {
        match self.version {
            MavlinkVersion::V1 => V1_HEADER,
            MavlinkVersion::V2 => V2_HEADER,
        }
    }

    /// Offset of the sequence number, the field the two headers share in order.
    fn seq_offset(&self) -> usize {
        match self.version {
            MavlinkVersion::V1 => 2,
            MavlinkVersion::V2 => 4,
        }
    }

    /// Packet sequence number.
    pub fn sequence(&self) -> u8 {
        self.bytes[self.seq_offset()]
    }

    /// Sender system id.
    pub fn system_id(&self) -> u8 {
        self.bytes[self.seq_offset() + 1]
    }

    /// Sender component id.
    pub fn component_id(&self) -> u8 {
        self.bytes[self.seq_offset() + 2]
    }

    /// Message id.
    pub fn message_id(&self) -> u32 {
        match self.version {
            MavlinkVersion::V1 => u32::from(self.bytes[5]),
            MavlinkVersion::V2 => {
                u32::from_le_bytes([self.bytes[7], self.bytes[8], self.bytes[9], 0])
            }
        }
    }

    /// The payload as sent (MAVLink 2 may have truncated trailing zeros).
    pub fn payload(&self) -> &'a [u8] {
        let start = 1 + self.header_len();
        &self.bytes[start..start + usize::from(self.bytes[1])]
    }

    /// True for a MAVLink 2 frame that carries a signature.
    pub fn is_signed(&self) -> bool {
        self.version == MavlinkVersion::V2 && self.bytes[2] & IFLAG_SIGNED != 0
    }
}

/// What a run of bytes held.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Scan {
    /// CRC-valid frames found.
    pub frames: usize,
    /// Bytes that belong to no valid frame.
    pub junk: usize,
    /// Bytes consumed: all of them, except an incomplete frame at the end
    /// of a stream, which waits for more.
    pub consumed: usize,
}

/// What the bytes at a marker are.
enum Candidate {
    /// A CRC-valid frame of this length.
    Frame(usize, MavlinkVersion),
    /// Could still become a frame with more bytes.
    Incomplete,
    /// Not a frame.
    Invalid,
}

fn candidate(bytes: &[u8]) -> Candidate {
    let (version, header) = match bytes.first() {
        Some(&MAV_STX) => (MavlinkVersion::V1, V1_HEADER),
        Some(&MAV_STX_V2) => (MavlinkVersion::V2, V2_HEADER),
        _ => return Candidate::Invalid,
    };
    let Some(&len) = bytes.get(1) else {
        return Candidate::Incomplete;
    };
    let crc_at = 1 + header + usize::from(len);
    let mut total = crc_at + CRC_LEN;
    if version == MavlinkVersion::V2 {
        let Some(&flags) = bytes.get(2) else {
            return Candidate::Incomplete;
        };
        if flags & !IFLAG_SIGNED != 0 {
            return Candidate::Invalid;
        }
        if flags & IFLAG_SIGNED != 0 {
            total += SIGNATURE_LEN;
        }
    }
    let Some(frame) = bytes.get(..total) else {
        return Candidate::Incomplete;
    };
    let id = match version {
        MavlinkVersion::V1 => u32::from(frame[5]),
        MavlinkVersion::V2 => u32::from_le_bytes([frame[7], frame[8], frame[9], 0]),
    };
    let crc = calculate_crc(&frame[1..crc_at], MavMessage::extra_crc(id));
    if crc.to_le_bytes() == frame[crc_at..crc_at + CRC_LEN] {
        Candidate::Frame(total, version)
    } else {
        Candidate::Invalid
    }
}

/// Finds the frames in `bytes`; `complete` says no more bytes will follow
/// (a datagram), so that an incomplete frame at the end is junk.
fn scan(bytes: &[u8], complete: bool, on_frame: &mut impl FnMut(Frame<'_>)) -> Scan {
    let mut out = Scan::default();
    let mut at = 0;
    while at < bytes.len() {
        let Some(skip) = bytes[at..]
            .iter()
            .position(|&b| b == MAV_STX || b == MAV_STX_V2)
        else {
            out.junk += bytes.len() - at;
            at = bytes.len();
            break;
        };
        out.junk += skip;
        at += skip;
        match candidate(&bytes[at..]) {
            Candidate::Frame(len, version) => {
                on_frame(Frame {
                    bytes: &bytes[at..at + len],
                    version,
                });
                out.frames += 1;
                at += len;
            }
            Candidate::Incomplete if !complete => break,
            Candidate::Incomplete | Candidate::Invalid => {
                out.junk += 1;
                at += 1;
            }
        }
    }
    out.consumed = at;
    out
}

/// Finds the frames in one datagram, calling `on_frame` for each in order.
/// Every byte is either part of a returned frame or counted as junk.
pub fn scan_datagram(bytes: &[u8], mut on_frame: impl FnMut(Frame<'_>)) -> Scan {
    scan(bytes, true, &mut on_frame)
}

/// Bytes a [`StreamParser`] holds: room for an incomplete frame and as
/// much again of new input.
const STREAM_BUFFER: usize = 2 * MAX_FRAME_LEN;

/// Frames from a byte stream (serial links): keeps an incomplete frame at
/// the end of one read until the next completes it. Fixed size, no
/// allocation.
pub struct StreamParser {
    buffer: [u8; STREAM_BUFFER],
    len: usize,
}

impl Default for StreamParser {
    fn default() -> Self {
        Self::new()
    }
}

impl StreamParser {
    /// An empty parser.
    pub const fn new() -> Self {
        Self {
            buffer: [0; STREAM_BUFFER],
            len: 0,
        }
    }

    /// Bytes held back as the start of a possible frame.
    pub fn buffered(&self) -> usize {
        self.len
    }

    /// Feeds `input`, calling `on_frame` for each frame it completes;
    /// returns the number of bytes found to be junk.
    pub fn push(&mut self, mut input: &[u8], mut on_frame: impl FnMut(Frame<'_>)) -> usize {
        let mut junk = 0;
        while !input.is_empty() {
            // An incomplete frame is shorter than MAX_FRAME_LEN: there is room.
            let n = input.len().min(STREAM_BUFFER - self.len);
            self.buffer[self.len..self.len + n].copy_from_slice(&input[..n]);
            self.len += n;
            input = &input[n..];
            let found = scan(&self.buffer[..self.len], false, &mut on_frame);
            junk += found.junk;
            self.buffer.copy_within(found.consumed..self.len, 0);
            self.len -= found.consumed;
        }
        junk
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, PARAM_REQUEST_READ_DATA};
    use mavlink::MavHeader;

    fn header() -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 7,
        }
    }

    fn v2(message: &MavMessage) -> Vec<u8> {
        let mut out = Vec::new();
        mavlink::write_v2_msg(&mut out, header(), message).unwrap();
        out
    }

    fn v1(message: &MavMessage) -> Vec<u8> {
        let mut out = Vec::new();
        mavlink::write_v1_msg(&mut out, header(), message).unwrap();
        out
    }

    fn read_request() -> MavMessage {
        MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 81,
            target_component: 50,
            param_id: "SYS_ID".into(),
        })
    }

    fn ids(bytes: &[u8]) -> (Vec<u32>, Scan) {
        let mut found = Vec::new();
        let scan = scan_datagram(bytes, |f| found.push(f.message_id()));
        (found, scan)
    }

    #[test]
    fn finds_frames_of_both_versions_and_their_fields() {
        let mut bytes = v1(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
        bytes.extend(v2(&read_request()));
        let mut frames = Vec::new();
        let scan = scan_datagram(&bytes, |f| {
            frames.push((f.version(), f.message_id(), f.system_id(), f.component_id()));
            assert_eq!((f.sequence(), f.is_signed()), (7, false));
            if f.message_id() == 20 {
                assert_eq!(f.payload()[2], 81, "target system in the payload");
            }
        });
        assert_eq!(
            frames,
            vec![
                (MavlinkVersion::V1, 0, 255, 190),
                (MavlinkVersion::V2, 20, 255, 190)
            ]
        );
        assert_eq!((scan.frames, scan.junk, scan.consumed), (2, 0, bytes.len()));
    }

    #[test]
    fn junk_and_bad_crc_are_counted_and_skipped() {
        let good = v2(&read_request());
        let mut bad = good.clone();
        *bad.last_mut().unwrap() ^= 0xFF;
        let mut bytes = vec![0x00, 0x55, 0xFD];
        bytes.extend(&bad);
        bytes.extend(&good);
        let (found, scan) = ids(&bytes);
        assert_eq!(found, vec![20]);
        assert_eq!(scan.junk, 3 + bad.len());
    }

    #[test]
    fn a_truncated_frame_in_a_datagram_is_junk_not_pending() {
        // The marker and a length of 255 promise 263 bytes that never come.
        let (found, scan) = ids(&[0xFE, 0xFF]);
        assert!(found.is_empty());
        assert_eq!((scan.junk, scan.consumed), (2, 2));
        // Nor does it hide a frame that follows it in the same datagram.
        let mut bytes = vec![0xFE, 0xFF];
        bytes.extend(v2(&read_request()));
        assert_eq!(ids(&bytes).0, vec![20]);
    }

    #[test]
    fn unsupported_incompatibility_flags_are_refused() {
        let mut bytes = v2(&read_request());
        bytes[2] = 0x02;
        assert_eq!(ids(&bytes).0, Vec::<u32>::new());
    }

    #[test]
    fn a_stream_keeps_a_frame_split_across_reads() {
        let good = v2(&read_request());
        let mut parser = StreamParser::new();
        let mut count = 0;
        let (a, b) = good.split_at(10);
        assert_eq!(parser.push(&[0x11, 0x22], |_| count += 1), 2);
        assert_eq!(parser.push(a, |_| count += 1), 0);
        assert_eq!((count, parser.buffered()), (0, 10));
        assert_eq!(parser.push(b, |_| count += 1), 0);
        assert_eq!((count, parser.buffered()), (1, 0));
    }

    #[test]
    fn a_stream_survives_input_larger_than_its_buffer() {
        let good = v2(&read_request());
        let mut bytes = vec![0xFD; 3 * STREAM_BUFFER];
        for _ in 0..20 {
            bytes.extend(&good);
        }
        let mut parser = StreamParser::new();
        let mut count = 0;
        let junk = parser.push(&bytes, |_| count += 1);
        assert_eq!(count, 20);
        assert_eq!(junk, 3 * STREAM_BUFFER);
        assert_eq!(parser.buffered(), 0);
    }
}
