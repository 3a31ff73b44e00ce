//! A bit reader over an RBSP (emulation prevention bytes removed).
//!
//! Reads past the end yield zero bits and never panic; the parser checks
//! [`Bits::overrun`] after each macroblock, so a truncated slice is an
//! error, not a read out of bounds.

/// Reads bits MSB first from a byte slice.
pub(super) struct Bits<'a> {
    buf: &'a [u8],
    /// Position in bits from the start of `buf`.
    pos: usize,
    /// Bits before the `rbsp_stop_one_bit`.
    end: usize,
}

impl<'a> Bits<'a> {
    /// A reader at bit `pos` of `buf`, whose data ends at bit `end`.
    pub(super) fn new(buf: &'a [u8], pos: usize, end: usize) -> Self {
        Self { buf, pos, end }
    }

    /// The next 32 bits without consuming them (zeros past the buffer).
    #[inline]
    pub(super) fn peek32(&self) -> u32 {
        let i = self.pos >> 3;
        let word = match self.buf.get(i..i + 8) {
            Some(b) => u64::from_be_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
            None => self.slow_word(i),
        };
        ((word << (self.pos & 7)) >> 32) as u32
    }

    /// The 8 bytes at `i`, zero-padded past the end of the buffer.
    fn slow_word(&self, i: usize) -> u64 {
        let mut b = [0u8; 8];
        for (k, slot) in b.iter_mut().enumerate() {
            *slot = self.buf.get(i + k).copied().unwrap_or(0);
        }
        u64::from_be_bytes(b)
    }

    /// Consumes `n` bits (n ≤ 32).
    #[inline]
    pub(super) fn skip(&mut self, n: u32) {
        self.pos += n as usize;
    }

    /// Reads `n` bits, 0 ≤ n ≤ 25.
    #[inline]
    pub(super) fn read(&mut self, n: u32) -> u32 {
        if n == 0 {
            return 0;
        }
        let v = self.peek32() >> (32 - n);
        self.pos += n as usize;
        v
    }

    /// Reads one bit.
    #[inline]
    pub(super) fn bit(&mut self) -> bool {
        self.read(1) != 0
    }

    /// Reads an unsigned Exp-Golomb code (`ue(v)`); `None` past 32 bits.
    #[inline]
    pub(super) fn ue(&mut self) -> Option<u32> {
        let v = self.peek32();
        let lz = v.leading_zeros();
        if lz < 16 {
            let len = 2 * lz + 1;
            self.pos += len as usize;
            return Some((v >> (32 - len)) - 1);
        }
        if lz > 31 {
            return None;
        }
        self.pos += lz as usize;
        let hi = self.read(lz + 1 - 16);
        let lo = self.read(16);
        Some(((hi << 16) | lo) - 1)
    }

    /// Reads a signed Exp-Golomb code (`se(v)`).
    #[inline]
    pub(super) fn se(&mut self) -> Option<i32> {
        let k = self.ue()?;
        let mag = k.div_ceil(2) as i32;
        Some(if k & 1 == 1 { mag } else { -mag })
    }

    /// Reads a truncated Exp-Golomb code (`te(v)`) whose largest value is
    /// `max` (≥ 1).
    #[inline]
    pub(super) fn te(&mut self, max: u32) -> Option<u32> {
        if max == 1 {
            Some(u32::from(!self.bit()))
        } else {
            self.ue()
        }
    }

    /// Bit position.
    #[cfg(test)]
    pub(super) fn pos(&self) -> usize {
        self.pos
    }

    /// Skips to the next byte boundary.
    pub(super) fn align(&mut self) {
        self.pos = self.pos.div_ceil(8) * 8;
    }

    /// `more_rbsp_data()`: bits remain before the stop bit.
    #[inline]
    pub(super) fn more_data(&self) -> bool {
        self.pos < self.end
    }

    /// The reader went past the slice's data.
    #[inline]
    pub(super) fn overrun(&self) -> bool {
        self.pos > self.end
    }
}

/// The bit position of the `rbsp_stop_one_bit` of `rbsp` (the last 1 bit),
/// or `None` when the RBSP holds no 1 bit at all.
pub(super) fn stop_bit(rbsp: &[u8]) -> Option<usize> {
    let last = rbsp.iter().rposition(|&b| b != 0)?;
    Some(last * 8 + 7 - rbsp[last].trailing_zeros() as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_golomb_codes_read_as_the_standard_defines() {
        // 1 | 010 | 011 | 00100 | twenty zeros, 1, 00000000000000001000
        let buf = [0b1010_0110, 0b0100_0000, 0, 0, 0b1000_0000, 0, 0b0100_0000];
        let mut b = Bits::new(&buf, 0, buf.len() * 8);
        assert_eq!(b.ue(), Some(0));
        assert_eq!(b.ue(), Some(1));
        assert_eq!(b.ue(), Some(2));
        assert_eq!(b.ue(), Some(3));
        assert_eq!(b.ue(), Some((1 << 20) - 1 + 8));
        let buf = [0b0100_1100, 0b1000_0000];
        let mut b = Bits::new(&buf, 0, 16);
        assert_eq!(b.se(), Some(1));
        assert_eq!(b.se(), Some(-1));
        assert_eq!(b.se(), Some(2));
    }

    #[test]
    fn reads_past_the_end_are_zero_and_flagged() {
        let buf = [0xff];
        let mut b = Bits::new(&buf, 0, 7);
        assert_eq!(b.read(8), 0xff);
        assert!(b.overrun());
        assert_eq!(b.read(16), 0);
        assert_eq!(b.ue(), None);
    }

    #[test]
    fn the_stop_bit_is_the_last_one_bit() {
        assert_eq!(stop_bit(&[0x12, 0x80, 0]), Some(8));
        assert_eq!(stop_bit(&[0x01]), Some(7));
        assert_eq!(stop_bit(&[0, 0]), None);
    }
}
