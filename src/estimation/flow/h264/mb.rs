//! The macroblock layer of CAVLC P slices (clause 7.3.5) and the
//! motion-vector prediction of clause 8.4.1.

use super::bits::Bits;
use super::residual::{self, Nc};
use super::vlc::CavlcTables;
use super::Element;

/// `refIdx` of a neighbour that is not available (outside the picture or
/// the slice, or not yet decoded).
const NA: i8 = -2;
/// `refIdx` of an intra-coded neighbour (available, no prediction).
pub(super) const INTRA: i8 = -1;

/// `coded_block_pattern` by codeNum for Intra_4x4/Intra_8x8 (Table 9-4).
const CBP_INTRA: [u8; 48] = [
    47, 31, 15, 0, 23, 27, 29, 30, 7, 11, 13, 14, 39, 43, 45, 46, 16, 3, 5, 10, 12, 19, 21, 26, 28,
    35, 37, 42, 44, 1, 2, 4, 8, 17, 18, 20, 24, 6, 9, 22, 25, 32, 33, 34, 36, 40, 38, 41,
];
/// `coded_block_pattern` by codeNum for inter macroblocks (Table 9-4).
const CBP_INTER: [u8; 48] = [
    0, 16, 1, 2, 4, 8, 32, 3, 5, 10, 12, 15, 47, 7, 11, 13, 14, 6, 9, 31, 35, 37, 42, 44, 33, 34,
    36, 40, 39, 43, 45, 46, 17, 18, 20, 24, 19, 21, 26, 28, 23, 27, 29, 30, 22, 25, 38, 41,
];

/// How a macroblock was predicted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Shape {
    /// Intra-coded (or not decoded in this picture): no vectors.
    #[default]
    Intra,
    /// P_Skip: one 16×16 vector, predicted.
    Skip,
    /// P_L0_16x16.
    P16x16,
    /// P_L0_L0_16x8: two 16×8 partitions.
    P16x8,
    /// P_L0_L0_8x16: two 8×16 partitions.
    P8x16,
    /// P_8x8 / P_8x8ref0: four 8×8 partitions, each possibly split.
    P8x8,
}

/// What later macroblocks and the export need of one macroblock.
#[derive(Clone, Copy, Debug, Default)]
pub struct MbInfo {
    /// Slice the macroblock was decoded in (0: none yet).
    pub slice: u32,
    /// Prediction.
    pub shape: Shape,
    /// Motion vectors per 4×4 block, raster order, quarter pixels.
    pub mv: [[i16; 2]; 16],
    /// `ref_idx_l0` per 8×8 block, raster order ([`INTRA`] for intra).
    pub ref_idx: [i8; 4],
    /// TotalCoeff per 4×4 luma block (raster), then Cb and Cr AC (2×2
    /// raster each).
    pub(super) nz: [u8; 24],
}

/// The neighbouring macroblocks A (left), B (above), C (above right) and
/// D (above left), when available.
pub(super) struct Neighbours<'m> {
    pub a: Option<&'m MbInfo>,
    pub b: Option<&'m MbInfo>,
    pub c: Option<&'m MbInfo>,
    pub d: Option<&'m MbInfo>,
}

/// The slice-wide parameters of macroblock parsing.
pub(super) struct SliceParams<'t> {
    /// The code tables.
    pub tables: &'t CavlcTables,
    /// `num_ref_idx_l0_active_minus1`.
    pub max_ref: u32,
    /// `transform_8x8_mode_flag` of the PPS.
    pub transform_8x8: bool,
    /// Bits of one I_PCM macroblock's samples.
    pub pcm_bits: u32,
}

/// Motion vectors and reference indices around and inside the current
/// macroblock: 6 columns (x = −1..4) by 5 rows (y = −1..3) of 4×4 blocks.
struct Cache {
    mv: [[i16; 2]; 30],
    r: [i8; 30],
}

/// Index of 4×4 block (x, y) relative to the macroblock in [`Cache`].
#[inline]
fn ci(x: i32, y: i32) -> usize {
    ((y + 1) * 6 + x + 1) as usize
}

impl Cache {
    /// The neighbours' vectors; everything inside the macroblock and right
    /// of it not available yet.
    fn new(nb: &Neighbours<'_>) -> Self {
        let mut c = Self {
            mv: [[0; 2]; 30],
            r: [NA; 30],
        };
        if let Some(b) = nb.b {
            for x in 0..4 {
                c.set(x, -1, b.mv[12 + x as usize], b.ref_idx[2 + x as usize / 2]);
            }
        }
        if let Some(a) = nb.a {
            for y in 0..4 {
                c.set(
                    -1,
                    y,
                    a.mv[3 + 4 * y as usize],
                    a.ref_idx[1 + 2 * (y as usize / 2)],
                );
            }
        }
        if let Some(m) = nb.c {
            c.set(4, -1, m.mv[12], m.ref_idx[2]);
        }
        if let Some(m) = nb.d {
            c.set(-1, -1, m.mv[15], m.ref_idx[3]);
        }
        c
    }

    #[inline]
    fn set(&mut self, x: i32, y: i32, mv: [i16; 2], r: i8) {
        self.mv[ci(x, y)] = mv;
        self.r[ci(x, y)] = r;
    }

    /// Fills the `w`×`h` 4×4 blocks at (x, y) of the macroblock.
    fn fill(&mut self, x: i32, y: i32, w: i32, h: i32, mv: [i16; 2], r: i8) {
        for yy in y..y + h {
            for xx in x..x + w {
                self.set(xx, yy, mv, r);
            }
        }
    }

    /// Neighbour C of a partition at (x, y), `w` blocks wide, replaced by
    /// D when not available (8.4.1.3.2).
    #[inline]
    fn c_or_d(&self, x: i32, y: i32, w: i32) -> usize {
        let c = ci(x + w, y - 1);
        if self.r[c] == NA {
            ci(x - 1, y - 1)
        } else {
            c
        }
    }

    /// The median prediction (8.4.1.3.1) of a partition at (x, y), `w`
    /// blocks wide, with reference `r`.
    fn median(&self, x: i32, y: i32, w: i32, r: i8) -> [i16; 2] {
        let (a, b, c) = (ci(x - 1, y), ci(x, y - 1), self.c_or_d(x, y, w));
        let (ra, rb, rc) = (self.r[a], self.r[b], self.r[c]);
        let matches = u8::from(ra == r) + u8::from(rb == r) + u8::from(rc == r);
        if matches == 1 {
            let only = if ra == r {
                a
            } else if rb == r {
                b
            } else {
                c
            };
            return self.mv[only];
        }
        if matches == 0 && rb == NA && rc == NA && ra != NA {
            return self.mv[a];
        }
        let (ma, mb, mc) = (self.mv[a], self.mv[b], self.mv[c]);
        [median3(ma[0], mb[0], mc[0]), median3(ma[1], mb[1], mc[1])]
    }

    /// P_Skip's vector (8.4.1.1).
    fn skip(&self) -> [i16; 2] {
        let (a, b) = (ci(-1, 0), ci(0, -1));
        let zero_a = self.r[a] == 0 && self.mv[a] == [0, 0];
        let zero_b = self.r[b] == 0 && self.mv[b] == [0, 0];
        if self.r[a] == NA || self.r[b] == NA || zero_a || zero_b {
            [0, 0]
        } else {
            self.median(0, 0, 4, 0)
        }
    }

    /// The vectors and references of the macroblock's own 4×4 blocks.
    fn store(&self, mb: &mut MbInfo) {
        for y in 0..4 {
            for x in 0..4 {
                mb.mv[(x + 4 * y) as usize] = self.mv[ci(x, y)];
            }
        }
        for (i, r) in mb.ref_idx.iter_mut().enumerate() {
            *r = self.r[ci(2 * (i as i32 & 1), 2 * (i as i32 >> 1))];
        }
    }
}

#[inline]
fn median3(a: i16, b: i16, c: i16) -> i16 {
    a.max(b).min(a.min(b).max(c))
}

/// Decodes a P_Skip macroblock into `mb`.
pub(super) fn skip(nb: &Neighbours<'_>, mb: &mut MbInfo) {
    let mut c = Cache::new(nb);
    let mv = c.skip();
    c.fill(0, 0, 4, 4, mv, 0);
    c.store(mb);
    mb.shape = Shape::Skip;
    mb.nz = [0; 24];
}

/// Parses one `macroblock_layer()` of a P slice into `mb`.
pub(super) fn macroblock(
    bits: &mut Bits<'_>,
    p: &SliceParams<'_>,
    nb: &Neighbours<'_>,
    mb: &mut MbInfo,
) -> Result<(), Element> {
    let mb_type = bits.ue().ok_or(Element::MbType)?;
    mb.nz = [0; 24];
    match mb_type {
        0..=4 => inter(bits, p, nb, mb, mb_type),
        5..=30 => intra(bits, p, nb, mb, mb_type - 5),
        _ => Err(Element::MbType),
    }
}

/// Reads one `ref_idx_l0`.
fn ref_idx(bits: &mut Bits<'_>, p: &SliceParams<'_>) -> Result<i8, Element> {
    if p.max_ref == 0 {
        return Ok(0);
    }
    match bits.te(p.max_ref) {
        Some(r) if r <= p.max_ref => Ok(r as i8),
        _ => Err(Element::RefIdx),
    }
}

/// Reads one `mvd_l0` and adds it to `pred`.
fn mvd(bits: &mut Bits<'_>, pred: [i16; 2]) -> Result<[i16; 2], Element> {
    let x = bits.se().ok_or(Element::Mvd)?;
    let y = bits.se().ok_or(Element::Mvd)?;
    Ok([
        (i32::from(pred[0]).wrapping_add(x)) as i16,
        (i32::from(pred[1]).wrapping_add(y)) as i16,
    ])
}

/// P_L0_16x16, P_L0_L0_16x8, P_L0_L0_8x16, P_8x8 and P_8x8ref0.
fn inter(
    bits: &mut Bits<'_>,
    p: &SliceParams<'_>,
    nb: &Neighbours<'_>,
    mb: &mut MbInfo,
    mb_type: u32,
) -> Result<(), Element> {
    let mut c = Cache::new(nb);
    let mut no_sub_8x8 = true;
    match mb_type {
        0 => {
            let r = ref_idx(bits, p)?;
            let mv = mvd(bits, c.median(0, 0, 4, r))?;
            c.fill(0, 0, 4, 4, mv, r);
            mb.shape = Shape::P16x16;
        }
        1 => {
            two_partitions(bits, p, &mut c, true)?;
            mb.shape = Shape::P16x8;
        }
        2 => {
            two_partitions(bits, p, &mut c, false)?;
            mb.shape = Shape::P8x16;
        }
        _ => {
            no_sub_8x8 = eight_by_eight(bits, p, &mut c, mb_type == 4)?;
            mb.shape = Shape::P8x8;
        }
    }
    c.store(mb);
    let code = bits.ue().ok_or(Element::CodedBlockPattern)?;
    let cbp = *CBP_INTER
        .get(code as usize)
        .ok_or(Element::CodedBlockPattern)?;
    if cbp & 15 != 0 && p.transform_8x8 && no_sub_8x8 {
        bits.skip(1); // transform_size_8x8_flag: CAVLC parses 8×8 as 4×4s
    }
    if cbp != 0 {
        qp_delta(bits)?;
        residual(bits, p, nb, mb, cbp & 15, cbp >> 4, false)?;
    }
    Ok(())
}

/// The two partitions of a 16×8 (`horizontal`) or 8×16 macroblock, with
/// the directional predictions of 8.4.1.3.
fn two_partitions(
    bits: &mut Bits<'_>,
    p: &SliceParams<'_>,
    c: &mut Cache,
    horizontal: bool,
) -> Result<(), Element> {
    let r = [ref_idx(bits, p)?, ref_idx(bits, p)?];
    for (part, &r) in r.iter().enumerate() {
        let k = part as i32 * 2;
        let (x, y, w, h) = if horizontal {
            (0, k, 4, 2)
        } else {
            (k, 0, 2, 4)
        };
        let directional = match (horizontal, part) {
            (true, 0) => ci(0, -1),
            (true, _) => ci(-1, 2),
            (false, 0) => ci(-1, 0),
            (false, _) => c.c_or_d(2, 0, 2),
        };
        let pred = if c.r[directional] == r {
            c.mv[directional]
        } else {
            c.median(x, y, w, r)
        };
        let mv = mvd(bits, pred)?;
        c.fill(x, y, w, h, mv, r);
    }
    Ok(())
}

/// `sub_mb_pred()` of P_8x8 (`ref0`: P_8x8ref0); returns whether no
/// sub-macroblock partition is smaller than 8×8.
fn eight_by_eight(
    bits: &mut Bits<'_>,
    p: &SliceParams<'_>,
    c: &mut Cache,
    ref0: bool,
) -> Result<bool, Element> {
    let mut sub = [0u32; 4];
    for s in &mut sub {
        *s = bits.ue().filter(|&t| t <= 3).ok_or(Element::SubMbType)?;
    }
    let mut r = [0i8; 4];
    if !ref0 {
        for ri in &mut r {
            *ri = ref_idx(bits, p)?;
        }
    }
    for (i, (&s, &ri)) in sub.iter().zip(&r).enumerate() {
        let (x0, y0) = (2 * (i as i32 & 1), 2 * (i as i32 >> 1));
        c.fill(x0, y0, 2, 2, [0, 0], ri);
        let (w, h, n) = match s {
            0 => (2, 2, 1),
            1 => (2, 1, 2),
            2 => (1, 2, 2),
            _ => (1, 1, 4),
        };
        for j in 0..n {
            let (x, y) = match s {
                1 => (x0, y0 + j),
                _ => (x0 + (j & 1), y0 + (j >> 1)),
            };
            let mv = mvd(bits, c.median(x, y, w, ri))?;
            c.fill(x, y, w, h, mv, ri);
        }
    }
    Ok(sub.iter().all(|&s| s == 0))
}

/// Intra macroblocks of a P slice (`t` = mb_type − 5: I_NxN, I_16x16_*,
/// I_PCM).
fn intra(
    bits: &mut Bits<'_>,
    p: &SliceParams<'_>,
    nb: &Neighbours<'_>,
    mb: &mut MbInfo,
    t: u32,
) -> Result<(), Element> {
    mb.shape = Shape::Intra;
    mb.mv = [[0; 2]; 16];
    mb.ref_idx = [INTRA; 4];
    if t == 25 {
        bits.align();
        bits.skip(p.pcm_bits);
        mb.nz = [16; 24];
        return Ok(());
    }
    if t == 0 {
        let t8 = p.transform_8x8 && bits.bit();
        for _ in 0..if t8 { 4 } else { 16 } {
            if !bits.bit() {
                bits.skip(3); // rem_intra_pred_mode
            }
        }
    }
    bits.ue()
        .filter(|&m| m <= 3)
        .ok_or(Element::IntraChromaPredMode)?;
    if t == 0 {
        let code = bits.ue().ok_or(Element::CodedBlockPattern)?;
        let cbp = *CBP_INTRA
            .get(code as usize)
            .ok_or(Element::CodedBlockPattern)?;
        if cbp != 0 {
            qp_delta(bits)?;
            residual(bits, p, nb, mb, cbp & 15, cbp >> 4, false)?;
        }
        return Ok(());
    }
    let luma = if t >= 13 { 15 } else { 0 };
    let chroma = (((t - 1) >> 2) % 3) as u8;
    qp_delta(bits)?;
    residual(bits, p, nb, mb, luma, chroma, true)
}

/// Reads `mb_qp_delta`.
fn qp_delta(bits: &mut Bits<'_>) -> Result<(), Element> {
    match bits.se() {
        Some(d) if (-26..=25).contains(&d) => Ok(()),
        _ => Err(Element::MbQpDelta),
    }
}

/// Combines the neighbouring blocks' TotalCoeff into nC (9.2.1).
#[inline]
fn nc(a: Option<u8>, b: Option<u8>) -> u32 {
    match (a, b) {
        (Some(a), Some(b)) => (u32::from(a) + u32::from(b)).div_ceil(2),
        (Some(n), None) | (None, Some(n)) => u32::from(n),
        (None, None) => 0,
    }
}

/// nC of luma 4×4 block (x, y).
#[inline]
fn nc_luma(nb: &Neighbours<'_>, mb: &MbInfo, x: usize, y: usize) -> u32 {
    let i = x + 4 * y;
    let a = if x > 0 {
        Some(mb.nz[i - 1])
    } else {
        nb.a.map(|m| m.nz[3 + 4 * y])
    };
    let b = if y > 0 {
        Some(mb.nz[i - 4])
    } else {
        nb.b.map(|m| m.nz[12 + x])
    };
    nc(a, b)
}

/// nC of chroma AC block (x, y) of component `comp`.
#[inline]
fn nc_chroma(nb: &Neighbours<'_>, mb: &MbInfo, comp: usize, x: usize, y: usize) -> u32 {
    let base = 16 + 4 * comp;
    let a = if x > 0 {
        Some(mb.nz[base + 2 * y])
    } else {
        nb.a.map(|m| m.nz[base + 1 + 2 * y])
    };
    let b = if y > 0 {
        Some(mb.nz[base + x])
    } else {
        nb.b.map(|m| m.nz[base + 2 + x])
    };
    nc(a, b)
}

/// `residual(0, 15)` for 4:2:0 (7.3.5.3); `i16`: Intra_16x16.
fn residual(
    bits: &mut Bits<'_>,
    p: &SliceParams<'_>,
    nb: &Neighbours<'_>,
    mb: &mut MbInfo,
    cbp_luma: u8,
    cbp_chroma: u8,
    i16: bool,
) -> Result<(), Element> {
    let t = p.tables;
    if i16 {
        residual::block(bits, t, Nc::Luma(nc_luma(nb, mb, 0, 0)), 16)?;
    }
    let max = if i16 { 15 } else { 16 };
    for b8 in 0..4 {
        if cbp_luma & (1 << b8) == 0 {
            continue;
        }
        for b4 in 0..4 {
            let x = 2 * (b8 & 1) + (b4 & 1);
            let y = 2 * (b8 >> 1) + (b4 >> 1);
            let n = residual::block(bits, t, Nc::Luma(nc_luma(nb, mb, x, y)), max)?;
            mb.nz[x + 4 * y] = n;
        }
    }
    if cbp_chroma == 0 {
        return Ok(());
    }
    for _ in 0..2 {
        residual::block(bits, t, Nc::ChromaDc, 4)?;
    }
    if cbp_chroma < 2 {
        return Ok(());
    }
    for comp in 0..2 {
        for i in 0..4 {
            let (x, y) = (i & 1, i >> 1);
            let n = residual::block(bits, t, Nc::Luma(nc_chroma(nb, mb, comp, x, y)), 15)?;
            mb.nz[16 + 4 * comp + i] = n;
        }
    }
    Ok(())
}
