//! Motion vectors from an H.264 bitstream (CAVLC P slices).
//!
//! An encoder's final vectors are in the bitstream: one per partition, in
//! quarter pixels. This module parses Annex B access units far enough to
//! recover every one of them exactly as a decoder would (the same vectors
//! as FFmpeg's `export_mvs` side data, checked on the fixtures of
//! `tests/h264_fixtures.rs`), without reconstructing a single pixel.
//!
//! Supported: Baseline, Constrained Baseline, and Main/High streams coded
//! with CAVLC (`entropy_coding_mode_flag = 0`), progressive 4:2:0, one
//! slice group, any number of slices per picture, any number of
//! reference frames, 8×8 transforms. The NAL units, SPS, PPS and slice
//! headers are read with the `h264-reader` crate; slice data (macroblock
//! layer, residual, motion-vector prediction) here. CABAC, interlaced
//! (field or MBAFF) streams, FMO, data partitioning and B/SP/SI slices are
//! refused with an [`H264Error`] naming what was found. I and IDR slices
//! carry no vectors and are not parsed past their header.
//!
//! The module needs `std` (h264-reader does); it stays in the estimation
//! layer because it imports nothing above it.

mod bits;
mod mb;
mod nal;
mod residual;
mod tables;
mod vlc;

use core::fmt;

use h264_reader::nal::pps::PicParameterSet;
use h264_reader::nal::slice::{FieldPic, NumRefIdxActive, SliceFamily, SliceHeader};
use h264_reader::nal::sps::{ChromaFormat, FrameMbsFlags, SeqParameterSet};
use h264_reader::nal::{NalHeader, UnitType};
use h264_reader::rbsp::{BitRead, BitReader};
use h264_reader::Context;

use super::{FlowError, FlowEstimator, FlowVector, MotionField, Payload, MAX_VECTORS};
use bits::Bits;
pub use mb::{MbInfo, Shape};
use mb::{Neighbours, SliceParams, INTRA};
use vlc::CavlcTables;

/// Why an access unit could not be read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum H264Error {
    /// The PPS selects CABAC (`entropy_coding_mode_flag = 1`, Main/High
    /// profile default); only CAVLC is parsed. Request Baseline profile
    /// (or CAVLC) from the encoder.
    Cabac,
    /// A stream feature outside the supported set (named).
    Unsupported(&'static str),
    /// A parameter set could not be parsed ("SPS", "PPS").
    ParameterSet(&'static str),
    /// A slice header could not be parsed (or names a missing PPS/SPS).
    SliceHeader,
    /// A syntax element of the slice data is malformed.
    BadCode(Element),
    /// The slice data ended inside a macroblock.
    Truncated,
    /// A slice reaches past the last macroblock of the picture.
    OutsidePicture,
}

impl fmt::Display for H264Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cabac => f.write_str(
                "the stream uses CABAC entropy coding (entropy_coding_mode_flag = 1); \
                 only CAVLC is supported: encode with the Baseline profile",
            ),
            Self::Unsupported(what) => write!(f, "unsupported H.264 stream: {what}"),
            Self::ParameterSet(which) => write!(f, "malformed {which}"),
            Self::SliceHeader => f.write_str("malformed slice header or missing SPS/PPS"),
            Self::BadCode(element) => write!(f, "malformed {} in slice data", element.name()),
            Self::Truncated => f.write_str("slice data ends inside a macroblock"),
            Self::OutsidePicture => f.write_str("slice reaches past the end of the picture"),
        }
    }
}

/// A syntax element of the slice data (for errors).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Element {
    /// `mb_skip_run`.
    MbSkipRun,
    /// `mb_type`.
    MbType,
    /// `sub_mb_type`.
    SubMbType,
    /// `ref_idx_l0`.
    RefIdx,
    /// `mvd_l0`.
    Mvd,
    /// `coded_block_pattern`.
    CodedBlockPattern,
    /// `mb_qp_delta`.
    MbQpDelta,
    /// `intra_chroma_pred_mode`.
    IntraChromaPredMode,
    /// `coeff_token`.
    CoeffToken,
    /// `level_prefix`.
    LevelPrefix,
    /// `total_zeros`.
    TotalZeros,
    /// `run_before`.
    RunBefore,
}

impl Element {
    /// The element's name in the standard.
    pub fn name(self) -> &'static str {
        match self {
            Self::MbSkipRun => "mb_skip_run",
            Self::MbType => "mb_type",
            Self::SubMbType => "sub_mb_type",
            Self::RefIdx => "ref_idx_l0",
            Self::Mvd => "mvd_l0",
            Self::CodedBlockPattern => "coded_block_pattern",
            Self::MbQpDelta => "mb_qp_delta",
            Self::IntraChromaPredMode => "intra_chroma_pred_mode",
            Self::CoeffToken => "coeff_token",
            Self::LevelPrefix => "level_prefix",
            Self::TotalZeros => "total_zeros",
            Self::RunBefore => "run_before",
        }
    }
}

/// What an access unit held.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PictureKind {
    /// No picture (parameter sets, SEI, or only redundant slices).
    None,
    /// Only I slices: no vectors.
    Intra,
    /// At least one P slice.
    Inter,
}

/// One vector in the layout of FFmpeg's `AV_FRAME_DATA_MOTION_VECTORS`
/// (`AVMotionVector` with `source = -1`, `motion_scale = 4`): 16×16,
/// 16×8, 8×16 or 8×8 blocks, an 8×8 block standing for its sub-partitions
/// by its top-left 4×4 block's vector, as libavcodec exports them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExportedVector {
    /// Block width.
    pub w: u8,
    /// Block height.
    pub h: u8,
    /// Block centre as libavcodec gives it (`dst_x`, `dst_y`).
    pub dst: [i16; 2],
    /// Motion vector, quarter pixels (`motion_x`, `motion_y`).
    pub mv: [i16; 2],
}

/// Counters of what the decoder saw.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct H264Stats {
    /// Access units given to [`Decoder::decode`].
    pub access_units: u64,
    /// Pictures with P slices.
    pub inter: u64,
    /// Pictures of I slices only.
    pub intra: u64,
    /// Access units refused with an error.
    pub errors: u64,
}

/// Picture geometry from the active SPS.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct Geometry {
    mb_width: usize,
    mb_height: usize,
    width: u32,
    height: u32,
}

/// The slice header's values that slice data parsing needs.
struct SliceInfo {
    family: SliceFamily,
    first_mb: usize,
    max_ref: u32,
    transform_8x8: bool,
    pcm_bits: u32,
    geometry: Geometry,
    data_bit: usize,
}

/// Parses access units and keeps the vectors of the last picture.
pub struct Decoder {
    ctx: Context,
    tables: CavlcTables,
    rbsp: Vec<u8>,
    last_sps: Vec<u8>,
    last_pps: Vec<u8>,
    mbs: Vec<MbInfo>,
    geometry: Geometry,
    next_slice: u32,
    picture_slice: u32,
    kind: PictureKind,
    stats: H264Stats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    /// A decoder with no parameter sets yet.
    pub fn new() -> Self {
        Self {
            ctx: Context::new(),
            tables: CavlcTables::new(),
            rbsp: Vec::with_capacity(1 << 16),
            last_sps: Vec::new(),
            last_pps: Vec::new(),
            mbs: Vec::new(),
            geometry: Geometry::default(),
            next_slice: 1,
            picture_slice: 1,
            kind: PictureKind::None,
            stats: H264Stats::default(),
        }
    }

    /// Parses one access unit (Annex B, one picture and the parameter sets
    /// before it). The vectors stay until the next call.
    pub fn decode(&mut self, access_unit: &[u8]) -> Result<PictureKind, H264Error> {
        self.stats.access_units += 1;
        self.picture_slice = self.next_slice;
        self.kind = PictureKind::None;
        let result = nal::units(access_unit).try_for_each(|unit| self.unit(unit));
        if let Err(e) = result {
            self.stats.errors += 1;
            self.kind = PictureKind::None;
            return Err(e);
        }
        match self.kind {
            PictureKind::Inter => self.stats.inter += 1,
            PictureKind::Intra => self.stats.intra += 1,
            PictureKind::None => {}
        }
        Ok(self.kind)
    }

    /// What the decoder counted.
    pub fn stats(&self) -> H264Stats {
        self.stats
    }

    /// Frame size in pixels (after cropping) of the last SPS used.
    pub fn frame_size(&self) -> (u32, u32) {
        (self.geometry.width, self.geometry.height)
    }

    /// One NAL unit.
    fn unit(&mut self, unit: &[u8]) -> Result<(), H264Error> {
        let Some(&first) = unit.first() else {
            return Ok(());
        };
        let Ok(header) = NalHeader::new(first) else {
            return Ok(()); // forbidden_zero_bit set: not a NAL unit we read
        };
        match header.nal_unit_type() {
            UnitType::SeqParameterSet => self.sps(unit),
            UnitType::PicParameterSet => self.pps(unit),
            UnitType::SliceLayerWithoutPartitioningIdr
            | UnitType::SliceLayerWithoutPartitioningNonIdr => self.slice(unit, header),
            UnitType::SliceDataPartitionALayer
            | UnitType::SliceDataPartitionBLayer
            | UnitType::SliceDataPartitionCLayer => {
                Err(H264Error::Unsupported("data partitioning"))
            }
            _ => Ok(()),
        }
    }

    /// A sequence parameter set (parsed again only when it changes).
    fn sps(&mut self, unit: &[u8]) -> Result<(), H264Error> {
        if self.last_sps == unit {
            return Ok(());
        }
        nal::unescape(unit, &mut self.rbsp);
        let data = &self.rbsp[..self.rbsp.len() - 8];
        let sps = SeqParameterSet::from_bits(BitReader::new(data))
            .map_err(|_| H264Error::ParameterSet("SPS"))?;
        self.ctx.put_seq_param_set(sps);
        self.last_sps.clear();
        self.last_sps.extend_from_slice(unit);
        Ok(())
    }

    /// A picture parameter set (parsed again only when it changes).
    fn pps(&mut self, unit: &[u8]) -> Result<(), H264Error> {
        if self.last_pps == unit {
            return Ok(());
        }
        nal::unescape(unit, &mut self.rbsp);
        let data = &self.rbsp[..self.rbsp.len() - 8];
        let pps = PicParameterSet::from_bits(&self.ctx, BitReader::new(data))
            .map_err(|_| H264Error::ParameterSet("PPS"))?;
        self.ctx.put_pic_param_set(pps);
        self.last_pps.clear();
        self.last_pps.extend_from_slice(unit);
        Ok(())
    }

    /// A coded slice: its header, then the data of P slices.
    fn slice(&mut self, unit: &[u8], header: NalHeader) -> Result<(), H264Error> {
        nal::unescape(unit, &mut self.rbsp);
        let data_len = self.rbsp.len() - 8;
        let Some(info) = slice_info(&self.ctx, &self.rbsp[..data_len], header)? else {
            return Ok(()); // redundant slice
        };
        self.set_geometry(info.geometry);
        match info.family {
            SliceFamily::I => {
                if self.kind == PictureKind::None {
                    self.kind = PictureKind::Intra;
                }
                return Ok(());
            }
            SliceFamily::P => self.kind = PictureKind::Inter,
            SliceFamily::B => return Err(H264Error::Unsupported("B slices")),
            SliceFamily::SP | SliceFamily::SI => {
                return Err(H264Error::Unsupported("SP/SI slices"))
            }
        }
        let end = bits::stop_bit(&self.rbsp[..data_len]).ok_or(H264Error::Truncated)?;
        let slice = self.new_slice_id();
        let params = SliceParams {
            tables: &self.tables,
            max_ref: info.max_ref,
            transform_8x8: info.transform_8x8,
            pcm_bits: info.pcm_bits,
        };
        let mut bits = Bits::new(&self.rbsp, info.data_bit, end);
        slice_data(
            &mut bits,
            &params,
            &mut self.mbs,
            info.geometry,
            slice,
            info.first_mb,
        )
    }

    /// Resizes the macroblock array when the picture size changes.
    fn set_geometry(&mut self, g: Geometry) {
        if g != self.geometry || self.mbs.len() != g.mb_width * g.mb_height {
            self.mbs.clear();
            self.mbs.resize(g.mb_width * g.mb_height, MbInfo::default());
            self.geometry = g;
        }
    }

    /// A fresh slice number (macroblocks of older slices are never taken
    /// for neighbours).
    fn new_slice_id(&mut self) -> u32 {
        if self.next_slice == u32::MAX {
            self.mbs.iter_mut().for_each(|m| m.slice = 0);
            self.next_slice = 1;
            self.picture_slice = 1;
        }
        let id = self.next_slice;
        self.next_slice += 1;
        id
    }

    /// The macroblocks of the last picture with their position (column,
    /// row); those not decoded in it (I slices, lost slices) read as intra.
    pub fn macroblocks(&self) -> impl Iterator<Item = (usize, usize, MbInfo)> + '_ {
        let w = self.geometry.mb_width.max(1);
        let inter = self.kind == PictureKind::Inter;
        self.mbs.iter().enumerate().map(move |(i, m)| {
            let mut m = *m;
            if !inter || m.slice < self.picture_slice {
                m.shape = Shape::Intra;
                m.ref_idx = [INTRA; 4];
                m.mv = [[0; 2]; 16];
            }
            (i % w, i / w, m)
        })
    }

    /// The last picture's vectors in FFmpeg's `export_mvs` layout, in
    /// macroblock raster order.
    pub fn exported_vectors(&self, out: &mut Vec<ExportedVector>) {
        out.clear();
        for (x, y, m) in self.macroblocks() {
            let (bx, by) = (16 * x as i16, 16 * y as i16);
            let mut push = |w: u8, h: u8, dx: i16, dy: i16, blk: usize| {
                out.push(ExportedVector {
                    w,
                    h,
                    dst: [bx + dx, by + dy],
                    mv: m.mv[blk],
                })
            };
            match m.shape {
                Shape::Intra => {}
                Shape::Skip | Shape::P16x16 => push(16, 16, 8, 8, 0),
                Shape::P16x8 => (0..2).for_each(|i| push(16, 8, 8, 4 + 8 * i, 8 * i as usize)),
                Shape::P8x16 => (0..2).for_each(|i| push(8, 16, 4 + 8 * i, 8, 2 * i as usize)),
                Shape::P8x8 => (0..4).for_each(|i| {
                    let (dx, dy) = (i & 1, i >> 1);
                    push(8, 8, 4 + 8 * dx, 4 + 8 * dy, (2 * dx + 8 * dy) as usize)
                }),
            }
        }
    }

    /// The last picture's vectors of reference index 0 (the previous
    /// frame) as a motion field: one vector per partition (8×8 blocks
    /// averaging their sub-partitions) when they fit, else one per
    /// macroblock (averaging its partitions).
    pub fn fill_field(&self, field: &mut MotionField) {
        field.clear();
        field.width = self.geometry.width;
        field.height = self.geometry.height;
        // Quarter-pel vectors.
        field.step_px = 0.25;
        if self.kind != PictureKind::Inter {
            return;
        }
        let per_partition = self.mbs.len() * 4 <= MAX_VECTORS;
        let w = self.geometry.mb_width.max(1);
        let size = [field.width as f32, field.height as f32];
        for (i, m) in self.mbs.iter().enumerate() {
            if m.shape == Shape::Intra || m.slice < self.picture_slice {
                continue;
            }
            let origin = [16.0 * (i % w) as f32, 16.0 * (i / w) as f32];
            let mut push = |centre: [f32; 2], blocks: &[usize]| {
                let cur = [origin[0] + centre[0], origin[1] + centre[1]];
                if cur[0] < size[0] && cur[1] < size[1] {
                    if let Some(mv) = mean_mv(m, blocks) {
                        let prev = [cur[0] + mv[0], cur[1] + mv[1]];
                        let _ = field.vectors.push(FlowVector { cur, prev, cost: 0 });
                    }
                }
            };
            match (per_partition, m.shape) {
                (_, Shape::Intra) => {}
                (_, Shape::Skip | Shape::P16x16) => push([7.5, 7.5], &[0]),
                (true, Shape::P16x8) => {
                    (0..2).for_each(|k| push([7.5, 3.5 + 8.0 * k as f32], &[8 * k]))
                }
                (true, Shape::P8x16) => {
                    (0..2).for_each(|k| push([3.5 + 8.0 * k as f32, 7.5], &[2 * k]))
                }
                (true, Shape::P8x8) => (0..4).for_each(|k| {
                    let b = 2 * (k & 1) + 8 * (k >> 1);
                    let centre = [3.5 + 8.0 * (k & 1) as f32, 3.5 + 8.0 * (k >> 1) as f32];
                    push(centre, &[b, b + 1, b + 4, b + 5]);
                }),
                (false, Shape::P16x8 | Shape::P8x16) => push([7.5, 7.5], &[0, 2, 8, 10]),
                (false, Shape::P8x8) => push([7.5, 7.5], &ALL_BLOCKS),
            }
        }
    }
}

/// The 4×4 blocks of a macroblock.
const ALL_BLOCKS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15];

/// Mean vector in pixels of the 4×4 blocks `blocks` of `m` that refer to
/// the previous frame (reference index 0); `None` when none does.
#[inline]
fn mean_mv(m: &MbInfo, blocks: &[usize]) -> Option<[f32; 2]> {
    let (mut sum, mut n) = ([0i32; 2], 0i32);
    for &b in blocks {
        if m.ref_idx[(b & 3) / 2 + 2 * (b / 8)] == 0 {
            let v = m.mv[b];
            sum = [sum[0] + i32::from(v[0]), sum[1] + i32::from(v[1])];
            n += 1;
        }
    }
    let scale = 0.25 / n as f32;
    (n > 0).then(|| [sum[0] as f32 * scale, sum[1] as f32 * scale])
}

/// Reads the slice header with h264-reader and checks what the slice data
/// parser supports; `None` for a redundant slice.
fn slice_info(
    ctx: &Context,
    rbsp: &[u8],
    header: NalHeader,
) -> Result<Option<SliceInfo>, H264Error> {
    let mut r = BitReader::new(rbsp);
    let (sh, sps, pps) =
        SliceHeader::from_bits(ctx, &mut r, header, None).map_err(|_| H264Error::SliceHeader)?;
    if sh.redundant_pic_cnt.is_some_and(|c| c > 0) {
        return Ok(None);
    }
    if pps.entropy_coding_mode_flag {
        return Err(H264Error::Cabac);
    }
    check_sps(sps)?;
    if pps.slice_groups.is_some() {
        return Err(H264Error::Unsupported("slice groups (FMO)"));
    }
    if sh.field_pic != FieldPic::Frame {
        return Err(H264Error::Unsupported("field pictures"));
    }
    // The bits up to the next byte boundary tell where the header ended.
    let mut partial = 0;
    while !r.byte_aligned() {
        r.read_bit("alignment")
            .map_err(|_| H264Error::SliceHeader)?;
        partial += 1;
    }
    let rest = r.into_reader().len();
    let data_bit = (rbsp.len() - rest) * 8 - partial;
    let max_ref = match sh.num_ref_idx_active {
        Some(NumRefIdxActive::P {
            num_ref_idx_l0_active_minus1,
        }) => num_ref_idx_l0_active_minus1,
        _ => pps.num_ref_idx_l0_default_active_minus1,
    };
    if max_ref > 31 {
        return Err(H264Error::SliceHeader);
    }
    let geometry = geometry(sps)?;
    let first_mb = sh.first_mb_in_slice as usize;
    if first_mb >= geometry.mb_width * geometry.mb_height {
        return Err(H264Error::OutsidePicture);
    }
    let depth = |minus8: u8| 8 + u32::from(minus8);
    let chroma = &sps.chroma_info;
    Ok(Some(SliceInfo {
        family: sh.slice_type.family,
        first_mb,
        max_ref,
        transform_8x8: pps
            .extension
            .as_ref()
            .is_some_and(|e| e.transform_8x8_mode_flag),
        pcm_bits: 256 * depth(chroma.bit_depth_luma_minus8)
            + 128 * depth(chroma.bit_depth_chroma_minus8),
        geometry,
        data_bit,
    }))
}

/// Refuses sequences the parser does not read.
fn check_sps(sps: &SeqParameterSet) -> Result<(), H264Error> {
    if sps.frame_mbs_flags != FrameMbsFlags::Frames {
        return Err(H264Error::Unsupported(
            "interlaced coding (frame_mbs_only_flag = 0)",
        ));
    }
    if sps.chroma_info.chroma_format != ChromaFormat::YUV420 {
        return Err(H264Error::Unsupported("chroma format other than 4:2:0"));
    }
    Ok(())
}

/// Macroblock grid and cropped frame size of `sps`.
fn geometry(sps: &SeqParameterSet) -> Result<Geometry, H264Error> {
    let (width, height) = sps
        .pixel_dimensions()
        .map_err(|_| H264Error::ParameterSet("SPS"))?;
    Ok(Geometry {
        mb_width: sps.pic_width_in_mbs() as usize,
        mb_height: sps.pic_height_in_map_units() as usize,
        width,
        height,
    })
}

/// `slice_data()` of a CAVLC P slice (7.3.4).
fn slice_data(
    bits: &mut Bits<'_>,
    p: &SliceParams<'_>,
    mbs: &mut [MbInfo],
    g: Geometry,
    slice: u32,
    first_mb: usize,
) -> Result<(), H264Error> {
    let total = mbs.len();
    let mut addr = first_mb;
    loop {
        let run = bits.ue().ok_or(H264Error::BadCode(Element::MbSkipRun))? as usize;
        if run > total - addr {
            return Err(H264Error::OutsidePicture);
        }
        for _ in 0..run {
            decode_mb(bits, p, mbs, g, slice, addr, true)?;
            addr += 1;
        }
        if run > 0 && !bits.more_data() {
            break;
        }
        if addr >= total {
            return Err(H264Error::OutsidePicture);
        }
        decode_mb(bits, p, mbs, g, slice, addr, false)?;
        addr += 1;
        if bits.overrun() {
            return Err(H264Error::Truncated);
        }
        if !bits.more_data() {
            break;
        }
    }
    if bits.overrun() {
        return Err(H264Error::Truncated);
    }
    Ok(())
}

/// Decodes macroblock `addr` (P_Skip when `skipped`).
fn decode_mb(
    bits: &mut Bits<'_>,
    p: &SliceParams<'_>,
    mbs: &mut [MbInfo],
    g: Geometry,
    slice: u32,
    addr: usize,
    skipped: bool,
) -> Result<(), H264Error> {
    // Every neighbour precedes the macroblock in raster order.
    let (before, rest) = mbs.split_at_mut(addr);
    let Some(cur) = rest.first_mut() else {
        return Err(H264Error::OutsidePicture);
    };
    let nb = neighbours(before, g, slice, addr);
    cur.slice = slice;
    if skipped {
        mb::skip(&nb, cur);
        Ok(())
    } else {
        mb::macroblock(bits, p, &nb, cur).map_err(H264Error::BadCode)
    }
}

/// The available neighbours of macroblock `addr` (same slice, inside the
/// picture).
fn neighbours(mbs: &[MbInfo], g: Geometry, slice: u32, addr: usize) -> Neighbours<'_> {
    let (x, y, w) = (addr % g.mb_width, addr / g.mb_width, g.mb_width);
    let get = |ok: bool, a: usize| {
        if ok {
            mbs.get(a).filter(|m| m.slice == slice)
        } else {
            None
        }
    };
    Neighbours {
        a: get(x > 0, addr.wrapping_sub(1)),
        b: get(y > 0, addr.wrapping_sub(w)),
        c: get(y > 0 && x + 1 < w, addr.wrapping_sub(w).wrapping_add(1)),
        d: get(y > 0 && x > 0, addr.wrapping_sub(w + 1)),
    }
}

/// The [`FlowEstimator`] of H.264 access units ([`Payload::H264`]).
pub struct H264Flow {
    decoder: Decoder,
}

impl Default for H264Flow {
    fn default() -> Self {
        Self::new()
    }
}

impl H264Flow {
    /// An estimator waiting for its first SPS and PPS.
    pub fn new() -> Self {
        Self {
            decoder: Decoder::new(),
        }
    }

    /// What the decoder counted.
    pub fn stats(&self) -> H264Stats {
        self.decoder.stats()
    }
}

impl FlowEstimator for H264Flow {
    fn h264_stats(&self) -> Option<H264Stats> {
        Some(self.decoder.stats())
    }

    fn estimate(&mut self, payload: Payload<'_>, field: &mut MotionField) -> Result<(), FlowError> {
        let Payload::H264(bytes) = payload else {
            return Err(FlowError::Unsupported {
                estimator: "H.264",
                payload: payload.kind(),
            });
        };
        let result = self.decoder.decode(bytes);
        field.clear();
        match result.map_err(FlowError::H264)? {
            PictureKind::Inter => self.decoder.fill_field(field),
            PictureKind::Intra | PictureKind::None => {
                (field.width, field.height) = self.decoder.frame_size();
            }
        }
        Ok(())
    }
}

/// Splits an Annex B stream into access units: a new one starts at the
/// first slice of a picture (`first_mb_in_slice` = 0) or at the parameter
/// sets, SEI or access unit delimiter before it.
pub fn access_units(stream: &[u8]) -> impl Iterator<Item = &[u8]> {
    nal::access_units(stream)
}

/// Whether an access unit holds a coded picture (a slice NAL unit), not
/// only parameter sets, SEI or delimiters (the header some encoders send
/// in a buffer of its own).
pub fn holds_picture(access_unit: &[u8]) -> bool {
    nal::units(access_unit).any(|unit| unit.first().is_some_and(|b| matches!(b & 0x1f, 1..=5)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_sets_alone_hold_no_picture() {
        let sps_pps = [0, 0, 0, 1, 0x67, 0x42, 0, 0, 0, 1, 0x68, 0xce];
        assert!(!holds_picture(&sps_pps));
        assert!(!holds_picture(&[]));
        let mut idr = sps_pps.to_vec();
        idr.extend_from_slice(&[0, 0, 1, 0x65, 0x88]);
        assert!(holds_picture(&idr));
        assert!(holds_picture(&[0, 0, 1, 0x41, 0x9a]), "a non-IDR slice");
    }
}
