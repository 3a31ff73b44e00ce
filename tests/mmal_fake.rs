//! The MMAL backend linked against the project's fake libmmal
//! (`fakes/mmal`), which serves a simulated dataset's CME buffers with the
//! encoder's flag sequence. Run by `make mmal-test` (it sets the link and
//! `LD_LIBRARY_PATH`); the fake reads `FAKE_MMAL_DATASET` and
//! `FAKE_MMAL_FAULT`, so the tests take turns.

use std::path::Path;
use std::sync::Mutex;

use piflow::app::source::{CameraSource, FrameSource};
use piflow::camera::mmal::{MmalBackend, MmalConfig};
use piflow::camera::{PayloadKind, ReplayBackend, VideoBackend, VideoFrame};
use piflow::dataset::{Dataset, DatasetWriter};
use piflow::estimation::flow::cme::CmeFlow;
use piflow::estimation::frame::SensorFrame;
use piflow::sim::{NoiseLevel, Rig, Scenario, TextureSpec, Trajectory};

/// The fake's settings are process-wide.
static FAKE: Mutex<()> = Mutex::new(());

/// A 1.5 s squares flight on grass, written to `dir`.
fn dataset(dir: &Path) -> Dataset {
    let scenario = Scenario {
        trajectory: Trajectory::Squares,
        texture: TextureSpec::Name("grass".into()),
        duration_s: 1.5,
        noise: NoiseLevel::Nominal,
        ..Scenario::default()
    };
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut writer = DatasetWriter::create(dir, rig.dataset_meta(), false).expect("dataset");
    while let Some(step) = rig.step() {
        writer.write_step(&step).expect("write");
    }
    writer.finish().expect("finish");
    Dataset::load(dir).expect("load")
}

/// Runs `f` with the fake serving `dir` with `fault`.
fn with_fake<R>(dir: &Path, fault: &str, f: impl FnOnce() -> R) -> R {
    let _turn = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    std::env::set_var("FAKE_MMAL_DATASET", dir);
    std::env::set_var("FAKE_MMAL_FAULT", fault);
    f()
}

fn backend(ds: &Dataset) -> MmalBackend {
    let m = &ds.meta;
    MmalBackend::new(MmalConfig::new(m.width, m.height, m.fps).expect("config"))
}

/// The frames the backend delivers: (time, with motion, bytes).
fn frames(b: &mut MmalBackend, n: usize) -> Vec<(u64, bool, Vec<u8>)> {
    let mut video = VideoFrame::with_capacity(PayloadKind::Cme, b.max_frame_bytes());
    let mut samples = SensorFrame::boxed();
    (0..n)
        .map(|i| {
            b.next(&mut video, &mut samples)
                .unwrap_or_else(|e| panic!("frame {i}: {e}"));
            (video.t_us, video.motion, video.data.clone())
        })
        .collect()
}

#[test]
fn flow_from_the_fake_camera_is_the_replayed_flow() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    with_fake(dir.path(), "", || {
        let cme = || Box::new(CmeFlow::new(u16::MAX));
        let mut mmal = CameraSource::new(Box::new(backend(&ds)), cme());
        let replay = ReplayBackend::open(dir.path()).expect("replay");
        let mut replay = CameraSource::new(Box::new(replay), cme());
        let (mut a, mut b) = (SensorFrame::boxed(), SensorFrame::boxed());
        let fps = f64::from(ds.meta.fps);
        let mut last_t = None;
        let mut with_vectors = 0;
        for i in 0..ds.frame_times.len() {
            mmal.next_frame(&mut a)
                .unwrap_or_else(|e| panic!("mmal frame {i}: {e}"));
            replay.next_frame(&mut b).expect("replay frame");
            assert_eq!(a.field.vectors, b.field.vectors, "frame {i}");
            with_vectors += usize::from(!a.field.vectors.is_empty());
            if let Some(t) = last_t {
                let dt = (a.t_us - t) as f64 * 1e-6;
                assert!((dt * fps - 1.0).abs() < 0.5, "frame {i}: interval {dt} s");
            }
            last_t = Some(a.t_us);
        }
        assert_eq!(with_vectors, ds.frame_times.len() - 1);
        assert!(mmal.live() && !replay.live());
    });
}

/// The CME buffer of dataset frame `i`.
fn cme(ds: &Dataset, i: usize) -> Vec<u8> {
    ds.cme_frame(i).expect("frame").to_vec()
}

#[test]
fn a_missing_vector_buffer_gives_one_frame_without_motion() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    let got = with_fake(dir.path(), "missing:5", || frames(&mut backend(&ds), 8));
    assert!(!got[5].1 && got[5].2.is_empty(), "frame 5 has motion");
    for i in (1..8).filter(|&i| i != 5) {
        assert!(got[i].1 && got[i].2 == cme(&ds, i), "frame {i} mispaired");
    }
}

#[test]
fn an_intra_frame_gives_a_frame_without_motion() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    let got = with_fake(dir.path(), "intra:4", || frames(&mut backend(&ds), 7));
    assert!(!got[0].1 && !got[4].1);
    assert!(got[5].1 && got[5].2 == cme(&ds, 5));
}

#[test]
fn an_unknown_pts_drops_the_frame_and_the_next_restarts_the_interval() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    let got = with_fake(dir.path(), "unknown-pts:3", || frames(&mut backend(&ds), 6));
    // Delivered: 0 (intra), 1, 2, then 4 without motion (3 dropped), 5, 6.
    let motion: Vec<bool> = got.iter().map(|f| f.1).collect();
    assert_eq!(motion, [false, true, true, false, true, true]);
    assert_eq!(got[4].2, cme(&ds, 5));
    let interval = got[3].0 - got[2].0;
    assert!(interval > 45_000, "frame 4 is {interval} us after frame 2");
}

#[test]
fn a_stall_is_an_error_and_the_camera_restarts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    with_fake(dir.path(), "stall:3", || {
        let mut b = backend(&ds);
        frames(&mut b, 4);
        let mut video = VideoFrame::with_capacity(PayloadKind::Cme, b.max_frame_bytes());
        let mut samples = SensorFrame::boxed();
        let e = b.next(&mut video, &mut samples).expect_err("a stall");
        assert!(e.to_string().contains("no buffer"), "{e}");
        // Asked again, the backend starts the camera anew.
        let again = frames(&mut b, 3);
        assert_eq!(b.starts, 2);
        assert!(!again[0].1 && again[1].1 && again[1].2 == cme(&ds, 1));
    });
}

#[test]
fn no_camera_and_no_videocore_are_clear_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    for (fault, words) in [
        ("no-camera", "no camera found"),
        ("no-vchiq", "no VideoCore"),
    ] {
        with_fake(dir.path(), fault, || {
            let mut b = backend(&ds);
            let mut video = VideoFrame::with_capacity(PayloadKind::Cme, b.max_frame_bytes());
            let mut samples = SensorFrame::boxed();
            let e = b.next(&mut video, &mut samples).expect_err(fault);
            assert!(e.to_string().contains(words), "{fault}: {e}");
        });
    }
}
