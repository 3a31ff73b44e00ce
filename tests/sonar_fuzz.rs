//! The HRLV-EZ4 parser under arbitrary input.

use piflow::drivers::hrlv::{HrlvFrame, HrlvParser};
use proptest::prelude::*;

fn frame_bytes(mm: u16) -> Vec<u8> {
    format!("R{mm:04}\r").into_bytes()
}

fn expected(mm: u16) -> HrlvFrame {
    if mm == 5000 {
        HrlvFrame::NoTarget
    } else {
        HrlvFrame::Range(mm)
    }
}

proptest! {
    #[test]
    fn arbitrary_bytes_never_panic_and_every_byte_is_accounted(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let mut parser = HrlvParser::new();
        let mut frames = 0u32;
        for &b in &bytes {
            if let Some(frame) = parser.push(b) {
                frames += 1;
                if let HrlvFrame::Range(mm) = frame {
                    prop_assert!((300..5000).contains(&mm));
                }
            }
        }
        let c = parser.counters();
        prop_assert_eq!(c.frames, frames);
        // A frame is six bytes; each bad frame or skipped byte consumed at least one.
        prop_assert!(6 * (c.frames + c.out_of_range) as usize + (c.bad_frames + c.skipped_bytes) as usize <= bytes.len());
    }

    #[test]
    fn valid_frames_embedded_in_garbage_are_all_recovered(
        pieces in proptest::collection::vec(
            (proptest::collection::vec(any::<u8>().prop_filter("no CR", |b| *b != b'\r'), 0..20), 300u16..=5000),
            1..40,
        ),
        tail in proptest::collection::vec(any::<u8>(), 0..20),
    ) {
        let mut stream = Vec::new();
        let mut want = Vec::new();
        for (garbage, mm) in &pieces {
            stream.extend_from_slice(garbage);
            stream.extend_from_slice(&frame_bytes(*mm));
            want.push(expected(*mm));
        }
        stream.extend_from_slice(&tail);
        let mut parser = HrlvParser::new();
        let got: Vec<HrlvFrame> = stream.iter().filter_map(|&b| parser.push(b)).collect();
        // Garbage has no CR, so it cannot complete a frame of its own; only
        // the tail may add one.
        prop_assert!(got.len() == want.len() || got.len() == want.len() + 1);
        prop_assert_eq!(&got[..want.len()], &want[..]);
    }
}
