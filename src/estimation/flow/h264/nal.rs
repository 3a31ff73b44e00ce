//! Annex B byte streams: NAL units between start codes, and their RBSP.

/// The NAL units of an Annex B byte stream (start codes `00 00 01` or
/// `00 00 00 01`), each without its start code and trailing zero bytes.
pub(super) fn units(stream: &[u8]) -> impl Iterator<Item = &[u8]> {
    let mut rest = match find_start(stream) {
        Some((_, after)) => &stream[after..],
        None => &stream[stream.len()..],
    };
    core::iter::from_fn(move || {
        if rest.is_empty() {
            return None;
        }
        let (unit, next) = match find_start(rest) {
            Some((at, after)) => (&rest[..at], &rest[after..]),
            None => (rest, &rest[rest.len()..]),
        };
        rest = next;
        Some(trim_zeros(unit))
    })
}

/// Splits an Annex B stream into access units (see
/// [`super::access_units`]); each begins at a start code.
pub(super) fn access_units(stream: &[u8]) -> impl Iterator<Item = &[u8]> {
    let mut pos = find_start(stream).map_or(stream.len(), |(at, _)| at);
    core::iter::from_fn(move || {
        if pos >= stream.len() {
            return None;
        }
        let start = pos;
        let end = access_unit_end(stream, start);
        pos = end;
        Some(&stream[start..end])
    })
}

/// Where the access unit starting at the start code at `start` ends.
fn access_unit_end(stream: &[u8], start: usize) -> usize {
    let mut seen_vcl = false;
    let mut cursor = start;
    while let Some((_, after)) = find_start(&stream[cursor..]) {
        let after = cursor + after;
        let next = find_start(&stream[after..]).map_or(stream.len(), |(at, _)| after + at);
        let unit = &stream[after..next];
        let kind = unit.first().map_or(0, |b| b & 0x1f);
        // first_mb_in_slice = 0 is the one-bit code word "1".
        let first_slice = matches!(kind, 1 | 5) && unit.get(1).is_some_and(|b| b & 0x80 != 0);
        if seen_vcl && (first_slice || matches!(kind, 6..=9 | 14..=18)) {
            return cursor;
        }
        seen_vcl |= matches!(kind, 1..=5);
        if next >= stream.len() {
            break;
        }
        cursor = next;
    }
    stream.len()
}

/// The first start code of `data`: (its offset, the offset after it).
fn find_start(data: &[u8]) -> Option<(usize, usize)> {
    let mut i = 0;
    while i + 2 < data.len() {
        if data[i + 2] > 1 {
            i += 3;
        } else if data[i] == 0 && data[i + 1] == 0 && data[i + 2] == 1 {
            return Some((i, i + 3));
        } else {
            i += 1;
        }
    }
    None
}

/// `unit` without trailing zero bytes (`trailing_zero_8bits`, the first
/// zero of a 4-byte start code).
fn trim_zeros(unit: &[u8]) -> &[u8] {
    let end = unit.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    &unit[..end]
}

/// Copies the payload of `unit` (after its one-byte header) into `rbsp`
/// with the emulation prevention bytes (`00 00 03`) removed, followed by 8
/// zero bytes of padding for the bit reader. `rbsp` keeps its capacity.
pub(super) fn unescape(unit: &[u8], rbsp: &mut Vec<u8>) {
    rbsp.clear();
    let payload = unit.get(1..).unwrap_or(&[]);
    let mut zeros = 0;
    for &b in payload {
        if zeros >= 2 && b == 3 {
            zeros = 0;
            continue;
        }
        zeros = if b == 0 { zeros + 1 } else { 0 };
        rbsp.push(b);
    }
    rbsp.extend_from_slice(&[0; 8]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn start_codes_of_three_and_four_bytes_split_the_stream() {
        let s = [
            0, 0, 0, 1, 0x67, 1, 2, 0, 0, 1, 0x68, 3, 0, 0, 0, 1, 0x65, 0, 0, 2,
        ];
        let got: Vec<&[u8]> = units(&s).collect();
        assert_eq!(got, vec![&[0x67, 1, 2][..], &[0x68, 3], &[0x65, 0, 0, 2]]);
        assert_eq!(units(&[1, 2, 3]).count(), 0);
    }

    #[test]
    fn access_units_start_at_the_first_slice_of_a_picture_or_its_headers() {
        let s = [
            0, 0, 0, 1, 0x67, 9, 0, 0, 1, 0x68, 9, 0, 0, 1, 0x65, 0x88, // SPS PPS IDR(first)
            0, 0, 1, 0x65, 0x48, // IDR, first_mb != 0
            0, 0, 1, 0x41, 0x9a, // P, first
            0, 0, 1, 0x06, 5, 0, 0, 1, 0x41, 0x9b, // SEI, P first
        ];
        let aus: Vec<&[u8]> = access_units(&s).collect();
        assert_eq!(aus.len(), 3);
        assert_eq!(aus[0].len(), 20); // from the 3-byte code inside the first 4-byte one
        assert_eq!(aus[1], &[0, 0, 1, 0x41, 0x9a]);
        assert_eq!(aus[2][3], 0x06);
        assert_eq!(access_units(&[]).count(), 0);
    }

    #[test]
    fn emulation_prevention_bytes_are_removed() {
        let mut rbsp = Vec::new();
        unescape(&[0x41, 0, 0, 3, 1, 0, 0, 3, 0, 3], &mut rbsp);
        assert_eq!(rbsp, [0, 0, 1, 0, 0, 0, 3, 0, 0, 0, 0, 0, 0, 0, 0]);
    }
}
