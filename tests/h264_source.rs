//! `--source h264:FILE`: a recorded stream and its timestamp file through
//! the source the daemon opens, into motion fields of the right sign and
//! size (the `translate` fixture moves the camera by (+1.3, −0.7) px per
//! frame, so the ground is seen at cur + (1.3, −0.7) in the previous frame).

use std::fs;
use std::path::Path;

use piflow::app::settings::{CameraSettings, Settings};
use piflow::app::source::{open, FrameSource, SensorFrame, SourceSpec};
use piflow::estimation::flow::FlowKind;
use piflow::params::Params;

fn fixture(name: &str) -> Vec<u8> {
    fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/h264")
            .join(name),
    )
    .expect("fixture")
}

fn camera() -> CameraSettings {
    CameraSettings {
        width: 480,
        height: 480,
        fps: 30.0,
        max_sad: u16::MAX,
        ..Settings::from_params(&Params::default()).camera
    }
}

/// Writes `translate.h264` and a 30 fps timestamp file into `dir`.
fn recording(dir: &Path, frames: usize) -> std::path::PathBuf {
    let stream = dir.join("translate.h264");
    fs::write(&stream, fixture("translate.h264")).expect("write stream");
    let mut pts = String::from("# timecode format v2\n");
    for i in 0..frames {
        pts.push_str(&format!("{:.3}\n", 1000.0 + i as f64 * 1000.0 / 30.0));
    }
    fs::write(dir.join("translate.h264.pts"), pts).expect("write pts");
    stream
}

#[test]
fn a_recorded_stream_plays_its_vectors_at_its_times() {
    let dir = tempfile::tempdir().expect("tempdir");
    let stream = recording(dir.path(), 24);
    let mut source = open(&SourceSpec::H264(stream), FlowKind::Cme, &camera()).expect("source");
    let mut frame = SensorFrame::boxed();
    let mut n = 0;
    while source.next_frame(&mut frame).expect("frame") {
        assert_eq!(
            frame.t_us,
            1_000_000 + (n as f64 * 1e6 / 30.0).round() as u64
        );
        assert_eq!((frame.field.width, frame.field.height), (256, 192));
        if n == 0 {
            assert!(
                frame.field.vectors.is_empty(),
                "the IDR picture has no vectors"
            );
        } else {
            let mut dx: Vec<f32> = frame
                .field
                .vectors
                .iter()
                .map(|v| v.prev[0] - v.cur[0])
                .collect();
            let mut dy: Vec<f32> = frame
                .field
                .vectors
                .iter()
                .map(|v| v.prev[1] - v.cur[1])
                .collect();
            assert!(dx.len() > 100, "frame {n}: {} vectors", dx.len());
            dx.sort_by(f32::total_cmp);
            dy.sort_by(f32::total_cmp);
            let (mx, my) = (dx[dx.len() / 2], dy[dy.len() / 2]);
            assert!(
                (mx - 1.3).abs() <= 0.25 && (my + 0.7).abs() <= 0.25,
                "frame {n}: {mx} {my}"
            );
        }
        n += 1;
    }
    assert_eq!(n, 24);
}

#[test]
fn timestamps_that_do_not_match_the_pictures_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let stream = recording(dir.path(), 23);
    let e = open(&SourceSpec::H264(stream.clone()), FlowKind::Cme, &camera())
        .err()
        .expect("refused");
    assert!(e.0.contains("24 pictures but 23 timestamps"), "{e}");
    fs::remove_file(dir.path().join("translate.h264.pts")).expect("rm");
    let e = open(&SourceSpec::H264(stream), FlowKind::Cme, &camera())
        .err()
        .expect("refused");
    assert!(e.0.contains(".pts"), "{e}");
}

#[test]
fn a_cabac_recording_is_refused_when_opened() {
    let dir = tempfile::tempdir().expect("tempdir");
    let stream = dir.path().join("cabac.h264");
    fs::write(&stream, fixture("cabac.h264")).expect("write");
    fs::write(
        dir.path().join("cabac.h264.pts"),
        "# timecode format v2\n0\n33\n67\n",
    )
    .expect("pts");
    let e = open(&SourceSpec::H264(stream), FlowKind::Cme, &camera())
        .err()
        .expect("refused");
    assert!(e.0.contains("CABAC"), "{e}");
}

#[path = "common/named.rs"]
mod named;

#[test]
fn the_decoders_counters_reach_the_link() {
    let dir = tempfile::tempdir().expect("tempdir");
    let stream = recording(dir.path(), 24);
    let source = open(&SourceSpec::H264(stream), FlowKind::Cme, &camera()).expect("source");
    let sent = named::named_values(Box::new(source), 3);
    for (name, value) in [
        ("H264_AU", 24),
        ("H264_INTER", 23),
        ("H264_INTRA", 1),
        ("H264_ERR", 0),
    ] {
        assert_eq!(named::last(&sent, name), Some(value), "{name}: {sent:?}");
    }
    assert_eq!(named::last(&sent, "M2M_IN"), None, "no encoder: {sent:?}");
}
