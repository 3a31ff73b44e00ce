//! CAVLC residual blocks (clause 7.3.5.3.2, 9.2): parsed only as far as
//! needed to reach the next syntax element; the levels are not kept.

use super::bits::Bits;
use super::vlc::{CavlcTables, Vlc};
use super::Element;

/// Largest `level_prefix` accepted (a 25-bit suffix).
const MAX_LEVEL_PREFIX: u32 = 28;

/// The `coeff_token` context of a block.
#[derive(Clone, Copy)]
pub(super) enum Nc {
    /// Luma or chroma AC: nC ≥ 0 from the neighbouring blocks.
    Luma(u32),
    /// 4:2:0 chroma DC (nC = −1).
    ChromaDc,
}

/// Parses one `residual_block_cavlc` of at most `max_coeff` coefficients;
/// returns its TotalCoeff.
#[inline]
pub(super) fn block(
    bits: &mut Bits<'_>,
    t: &CavlcTables,
    nc: Nc,
    max_coeff: u32,
) -> Result<u8, Element> {
    let vlc = match nc {
        Nc::Luma(n) => t.coeff_token_for(n),
        Nc::ChromaDc => &t.coeff_token_chroma_dc,
    };
    let token = vlc.read(bits).ok_or(Element::CoeffToken)?;
    let total = u32::from(token >> 2);
    let ones = u32::from(token & 3);
    if total == 0 {
        return Ok(0);
    }
    if total > max_coeff {
        return Err(Element::CoeffToken);
    }
    bits.skip(ones);
    levels(bits, total, ones)?;
    if total < max_coeff {
        runs(bits, t, nc, total, max_coeff)?;
    }
    Ok(total as u8)
}

/// Reads the levels after the trailing ones (`level_prefix`, `level_suffix`).
#[inline]
fn levels(bits: &mut Bits<'_>, total: u32, ones: u32) -> Result<(), Element> {
    let mut suffix_len: u32 = u32::from(total > 10 && ones < 3);
    for i in ones..total {
        let word = bits.peek32();
        let prefix = word.leading_zeros();
        let mut code = if prefix < 14 {
            // The common case: a prefix and suffix_len bits, in one word.
            let suffix = if suffix_len > 0 {
                (word << (prefix + 1)) >> (32 - suffix_len)
            } else {
                0
            };
            bits.skip(prefix + 1 + suffix_len);
            i64::from((prefix << suffix_len) + suffix)
        } else {
            long_level(bits, prefix, suffix_len)?
        };
        if i == ones && ones < 3 {
            code += 2;
        }
        let magnitude = (code >> 1) + 1;
        if suffix_len == 0 {
            suffix_len = 1;
        }
        if magnitude > (3i64 << (suffix_len - 1)) && suffix_len < 6 {
            suffix_len += 1;
        }
    }
    Ok(())
}

/// levelCode of a level whose `level_prefix` is 14 or more (9.2.2.1).
#[cold]
fn long_level(bits: &mut Bits<'_>, prefix: u32, suffix_len: u32) -> Result<i64, Element> {
    if prefix > MAX_LEVEL_PREFIX {
        return Err(Element::LevelPrefix);
    }
    bits.skip(prefix + 1);
    let mut code = i64::from(prefix.min(15)) << suffix_len;
    let suffix_size = if prefix == 14 && suffix_len == 0 {
        4
    } else if prefix >= 15 {
        prefix - 3
    } else {
        suffix_len
    };
    code += i64::from(bits.read(suffix_size));
    if prefix >= 15 && suffix_len == 0 {
        code += 15;
    }
    if prefix >= 16 {
        code += (1i64 << (prefix - 3)) - 4096;
    }
    Ok(code)
}

/// Reads `total_zeros` and the `run_before`s.
fn runs(
    bits: &mut Bits<'_>,
    t: &CavlcTables,
    nc: Nc,
    total: u32,
    max_coeff: u32,
) -> Result<(), Element> {
    let tables: &[Vlc] = match nc {
        Nc::ChromaDc => &t.total_zeros_chroma_dc,
        Nc::Luma(_) => &t.total_zeros,
    };
    let vlc = tables.get(total as usize - 1).ok_or(Element::TotalZeros)?;
    let mut zeros = u32::from(vlc.read(bits).ok_or(Element::TotalZeros)?);
    if zeros + total > max_coeff {
        return Err(Element::TotalZeros);
    }
    for _ in 1..total {
        if zeros == 0 {
            break;
        }
        let vlc = &t.run_before[zeros.min(7) as usize - 1];
        let run = u32::from(vlc.read(bits).ok_or(Element::RunBefore)?);
        if run > zeros {
            return Err(Element::RunBefore);
        }
        zeros -= run;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bits from a string of '0' and '1'.
    fn bytes(s: &str) -> Vec<u8> {
        let s: Vec<u8> = s.bytes().filter(|c| *c != b' ').collect();
        let mut out = vec![0u8; s.len().div_ceil(8) + 8];
        for (i, c) in s.iter().enumerate() {
            if *c == b'1' {
                out[i / 8] |= 0x80 >> (i % 8);
            }
        }
        out
    }

    #[test]
    fn the_standards_worked_example_parses_to_its_end() {
        // Richardson's classic 4x4 example {0,3,-1,0, 0,-1,1,0, 1,0,...}:
        // coeff_token (5 coeffs, 3 trailing ones, nC 0) 0000100, signs 011,
        // levels 1 (prefix "1") and 3 (prefix "0010"), total_zeros 3 "111",
        // run_before 10, 1, 1, 01 — 24 bits.
        let b = bytes("0000100 011 1 0010 111 10 1 1 01");
        let t = CavlcTables::new();
        let mut bits = Bits::new(&b, 0, 24);
        assert_eq!(block(&mut bits, &t, Nc::Luma(0), 16), Ok(5));
        assert_eq!(bits.pos(), 24);
    }

    #[test]
    fn more_coefficients_than_the_block_holds_are_refused() {
        // coeff_token "0000000000000100": 16 coefficients, 0 trailing ones (nC 0).
        let b = bytes("0000000000000100");
        let t = CavlcTables::new();
        let mut bits = Bits::new(&b, 0, 16);
        assert_eq!(
            block(&mut bits, &t, Nc::Luma(0), 15),
            Err(Element::CoeffToken)
        );
    }
}
