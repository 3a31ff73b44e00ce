//! The H.264 parser's vectors against FFmpeg's: every motion vector of
//! every macroblock of the committed streams (`tests/fixtures/h264`, made
//! by `tests/interop/h264_streams.py` with libx264) equals what libavcodec
//! exports with `flags2=+export_mvs` (the `.mvs` files beside them).

use std::fs;
use std::path::{Path, PathBuf};

use std::collections::BTreeSet;

use piflow::estimation::flow::h264::{
    access_units, Decoder, ExportedVector, H264Error, PictureKind, Shape,
};

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/h264")
}

/// The reference: per frame, the vectors libavcodec exported.
fn read_mvs(path: &Path) -> Vec<Vec<ExportedVector>> {
    let data = fs::read(path).expect("reference file");
    assert_eq!(&data[..4], b"PFMV");
    let u32_at = |o: usize| u32::from_le_bytes(data[o..o + 4].try_into().expect("4 bytes"));
    let i16_at = |o: usize| i16::from_le_bytes([data[o], data[o + 1]]);
    let mut off = 8;
    (0..u32_at(4))
        .map(|_| {
            let n = u32_at(off) as usize;
            off += 4;
            let frame = (0..n)
                .map(|i| {
                    let o = off + 10 * i;
                    ExportedVector {
                        dst: [i16_at(o), i16_at(o + 2)],
                        w: data[o + 4],
                        h: data[o + 5],
                        mv: [i16_at(o + 6), i16_at(o + 8)],
                    }
                })
                .collect();
            off += 10 * n;
            frame
        })
        .collect()
}

/// What a stream exercised, summed over its P pictures.
#[derive(Default, Debug)]
struct Coverage {
    shapes: BTreeSet<String>,
    intra_in_p: usize,
    ref_above_0: usize,
    split_8x8: usize,
    max_slices: usize,
}

impl Coverage {
    fn add(&mut self, decoder: &Decoder) {
        let mut slices = BTreeSet::new();
        for (_, _, m) in decoder.macroblocks() {
            self.shapes.insert(format!("{:?}", m.shape));
            if m.shape == Shape::Intra {
                self.intra_in_p += 1;
                continue;
            }
            slices.insert(m.slice);
            self.ref_above_0 += usize::from(m.ref_idx.iter().any(|&r| r > 0));
            if m.shape == Shape::P8x8 {
                let split = (0..4).any(|i| {
                    let b = 2 * (i & 1) + 8 * (i >> 1);
                    [b + 1, b + 4, b + 5].iter().any(|&k| m.mv[k] != m.mv[b])
                });
                self.split_8x8 += usize::from(split);
            }
        }
        self.max_slices = self.max_slices.max(slices.len());
    }
}

/// Decodes `name`.h264 and compares each picture with the reference;
/// returns the number of vectors compared.
fn compare(name: &str) -> usize {
    compare_with_coverage(name).0
}

/// [`compare`], with what the stream exercised.
fn compare_with_coverage(name: &str) -> (usize, Coverage) {
    let mut coverage = Coverage::default();
    let stream = fs::read(dir().join(format!("{name}.h264"))).expect("stream");
    let reference = read_mvs(&dir().join(format!("{name}.mvs")));
    let mut decoder = Decoder::new();
    let mut ours = Vec::new();
    let mut frame = 0;
    let mut compared = 0;
    for au in access_units(&stream) {
        let kind = decoder
            .decode(au)
            .unwrap_or_else(|e| panic!("{name} frame {frame}: {e}"));
        if kind == PictureKind::None {
            continue;
        }
        decoder.exported_vectors(&mut ours);
        let theirs = &reference[frame];
        let first_diff = ours.iter().zip(theirs).position(|(a, b)| a != b);
        assert!(
            first_diff.is_none() && ours.len() == theirs.len(),
            "{name} frame {frame}: {} vectors, FFmpeg {}; first difference at {first_diff:?}: {:?} vs {:?}",
            ours.len(),
            theirs.len(),
            first_diff.map(|i| ours[i]),
            first_diff.map(|i| theirs[i]),
        );
        compared += ours.len();
        frame += 1;
        if kind == PictureKind::Inter {
            coverage.add(&decoder);
        }
    }
    assert_eq!(frame, reference.len(), "{name}: pictures");
    (compared, coverage)
}

#[test]
fn the_fixtures_exercise_every_part_of_the_parser() {
    let (_, slices) = compare_with_coverage("slices");
    assert_eq!(slices.max_slices, 4);
    let (_, refresh) = compare_with_coverage("intra_refresh");
    assert!(refresh.intra_in_p > 100, "{refresh:?}");
    let (_, two_refs) = compare_with_coverage("rotate");
    assert!(two_refs.ref_above_0 > 10, "{two_refs:?}");
    let (_, multi) = compare_with_coverage("multiref_p4x4");
    assert!(multi.ref_above_0 > 100, "{multi:?}");
    assert!(multi.split_8x8 > 20, "{multi:?}");
    for shape in ["Skip", "P16x16", "P16x8", "P8x16", "P8x8"] {
        assert!(multi.shapes.contains(shape), "{shape}: {multi:?}");
    }
    let (_, high) = compare_with_coverage("high_cavlc");
    assert!(high.shapes.contains("P8x8"), "{high:?}");
}

macro_rules! fixture {
    ($($name:ident),*) => {$(
        #[test]
        fn $name() {
            let n = compare(stringify!($name));
            assert!(n > 1000, "{n} vectors only");
        }
    )*};
}

fixture!(
    translate,
    rotate,
    zoom,
    flat,
    fast,
    slices,
    intra_refresh,
    skip_heavy,
    multiref_p4x4,
    high_cavlc
);

#[test]
fn cabac_streams_are_refused_naming_the_entropy_mode() {
    let stream = fs::read(dir().join("cabac.h264")).expect("stream");
    let mut decoder = Decoder::new();
    let first = access_units(&stream).next().expect("an access unit");
    let err = decoder.decode(first).expect_err("CABAC refused");
    assert_eq!(err, H264Error::Cabac);
    assert!(err.to_string().contains("CABAC"));
}
