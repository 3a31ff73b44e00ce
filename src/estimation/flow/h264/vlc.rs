//! Table-driven decoding of the CAVLC code words (`coeff_token`,
//! `total_zeros`, `run_before`).

use super::bits::Bits;
use super::tables;

/// Marks a first-level entry that points to a second-level table.
const SUB: u16 = 0x8000;

/// One prefix code: a 256-entry first level on the next 8 bits, and
/// second levels on the 8 bits after for longer code words (≤ 16 bits).
/// Entries are `length << 8 | value`; 0 is no code word.
pub(super) struct Vlc {
    table: Vec<u16>,
}

impl Vlc {
    /// Builds the decoder of `codes` (`(value, code word)`); `None` when
    /// the words are not a prefix code of at most 16 bits.
    pub(super) fn new(codes: &[(u8, &str)]) -> Option<Self> {
        let mut table = vec![0u16; 256];
        for &(value, word) in codes {
            let len = word.len();
            let code = u32::from_str_radix(word, 2).ok()?;
            if len == 0 || len > 16 {
                return None;
            }
            let entry = (len as u16) << 8 | u16::from(value);
            if len <= 8 {
                let first = (code << (8 - len)) as usize;
                for slot in &mut table[first..first + (1 << (8 - len))] {
                    if *slot != 0 {
                        return None;
                    }
                    *slot = entry;
                }
            } else {
                let head = (code >> (len - 8)) as usize;
                if table[head] == 0 {
                    let sub = table.len() / 256;
                    table[head] = SUB | sub as u16;
                    table.resize(table.len() + 256, 0);
                }
                if table[head] & SUB == 0 {
                    return None;
                }
                let base = usize::from(table[head] & !SUB) * 256;
                let tail = len - 8;
                let first = ((code & ((1 << tail) - 1)) << (8 - tail)) as usize;
                for slot in &mut table[base + first..base + first + (1 << (8 - tail))] {
                    if *slot != 0 {
                        return None;
                    }
                    *slot = entry;
                }
            }
        }
        Some(Self { table })
    }

    /// Decodes one code word; `None` when the bits start no code word.
    #[inline]
    pub(super) fn read(&self, bits: &mut Bits<'_>) -> Option<u8> {
        let next = bits.peek32() >> 16;
        let mut entry = self.table[(next >> 8) as usize];
        if entry & SUB != 0 {
            let base = usize::from(entry & !SUB) * 256;
            entry = *self.table.get(base + (next & 0xff) as usize)?;
        }
        let len = u32::from(entry >> 8);
        if len == 0 {
            return None;
        }
        bits.skip(len);
        Some(entry as u8)
    }
}

/// All CAVLC code tables, built once.
pub(super) struct CavlcTables {
    /// `coeff_token` for 0 ≤ nC < 2, 2 ≤ nC < 4, 4 ≤ nC < 8, 8 ≤ nC.
    pub coeff_token: [Vlc; 4],
    /// `coeff_token` for 4:2:0 chroma DC (nC = −1).
    pub coeff_token_chroma_dc: Vlc,
    /// `total_zeros` by TotalCoeff − 1.
    pub total_zeros: [Vlc; 15],
    /// `total_zeros` for 4:2:0 chroma DC, by TotalCoeff − 1.
    pub total_zeros_chroma_dc: [Vlc; 3],
    /// `run_before` by min(zerosLeft, 7) − 1.
    pub run_before: [Vlc; 7],
}

impl CavlcTables {
    /// Builds every table.
    pub(super) fn new() -> Self {
        // The tables are constants of this file's sibling; a failure is a
        // defect in them, caught by the unit tests below.
        let build = |codes: &[(u8, &str)]| {
            Vlc::new(codes).unwrap_or(Vlc {
                table: vec![0; 256],
            })
        };
        Self {
            coeff_token: [
                build(tables::COEFF_TOKEN_0),
                build(tables::COEFF_TOKEN_2),
                build(tables::COEFF_TOKEN_4),
                build(tables::COEFF_TOKEN_8),
            ],
            coeff_token_chroma_dc: build(tables::COEFF_TOKEN_CHROMA_DC),
            total_zeros: tables::TOTAL_ZEROS.map(build),
            total_zeros_chroma_dc: tables::TOTAL_ZEROS_CHROMA_DC.map(build),
            run_before: tables::RUN_BEFORE.map(build),
        }
    }

    /// The `coeff_token` table for `nc` ≥ 0.
    #[inline]
    pub(super) fn coeff_token_for(&self, nc: u32) -> &Vlc {
        let i = match nc {
            0..=1 => 0,
            2..=3 => 1,
            4..=7 => 2,
            _ => 3,
        };
        &self.coeff_token[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all() -> Vec<&'static [(u8, &'static str)]> {
        let mut v = vec![
            tables::COEFF_TOKEN_0,
            tables::COEFF_TOKEN_2,
            tables::COEFF_TOKEN_4,
            tables::COEFF_TOKEN_8,
            tables::COEFF_TOKEN_CHROMA_DC,
        ];
        v.extend(tables::TOTAL_ZEROS);
        v.extend(tables::TOTAL_ZEROS_CHROMA_DC);
        v.extend(tables::RUN_BEFORE);
        v
    }

    #[test]
    fn every_table_is_a_prefix_code_that_decodes_each_word() {
        for codes in all() {
            let vlc = Vlc::new(codes).expect("prefix code");
            for &(value, word) in codes {
                let mut bytes = [0u8; 4];
                for (i, c) in word.bytes().enumerate() {
                    if c == b'1' {
                        bytes[i / 8] |= 0x80 >> (i % 8);
                    }
                }
                let mut bits = Bits::new(&bytes, 0, 32);
                assert_eq!(vlc.read(&mut bits), Some(value), "{word}");
                assert_eq!(bits.pos(), word.len(), "{word}");
            }
        }
    }

    #[test]
    fn the_run_before_tables_are_complete_codes() {
        let kraft = |codes: &[(u8, &str)]| -> f64 {
            codes.iter().map(|(_, w)| 0.5f64.powi(w.len() as i32)).sum()
        };
        for codes in &tables::RUN_BEFORE[..6] {
            assert!((kraft(codes) - 1.0).abs() < 1e-12);
        }
        assert_eq!(tables::COEFF_TOKEN_0.len(), 62);
        assert_eq!(tables::COEFF_TOKEN_CHROMA_DC.len(), 14);
    }

    #[test]
    fn a_malformed_code_is_refused() {
        assert!(Vlc::new(&[(0, "1"), (1, "10")]).is_none());
        assert!(Vlc::new(&[(0, "00000000000000001")]).is_none());
    }
}
