//! The MMAL backend linked against the project's fake libmmal
//! (`fakes/mmal`), which serves a simulated dataset's CME buffers with the
//! encoder's flag sequence. Run by `make mmal-test` (it sets the link and
//! `LD_LIBRARY_PATH`); the fake reads `FAKE_MMAL_DATASET` and
//! `FAKE_MMAL_FAULT`, so the tests take turns.

use std::path::Path;
use std::sync::Mutex;

use piflow::app::source::{CameraSource, FrameSource};
use piflow::camera::mmal::{CameraControls, Exposure, MmalBackend, MmalConfig, Orientation};
use piflow::camera::{CameraNotice, PayloadKind, ReplayBackend, VideoBackend, VideoFrame};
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

/// Runs `f` with the fake serving `dir` as camera `camera` with `fault`,
/// its parameter log in a fresh file; returns `f`'s result and the log.
fn with_camera<R>(dir: &Path, camera: &str, fault: &str, f: impl FnOnce() -> R) -> (R, String) {
    let log = dir.join("fake-mmal.log");
    let _ = std::fs::remove_file(&log);
    let r = with_fake(dir, fault, || {
        std::env::set_var("FAKE_MMAL_CAMERA", camera);
        std::env::set_var("FAKE_MMAL_LOG", &log);
        let r = f();
        std::env::remove_var("FAKE_MMAL_CAMERA");
        std::env::remove_var("FAKE_MMAL_LOG");
        r
    });
    (r, std::fs::read_to_string(&log).unwrap_or_default())
}

/// A backend for the dataset's frame size at `fps` in sensor `mode`.
fn backend_at(ds: &Dataset, fps: f32, mode: u32) -> MmalBackend {
    let m = &ds.meta;
    let mut c = MmalConfig::new(m.width, m.height, fps).expect("config");
    c.mode = mode;
    MmalBackend::new(c)
}

/// Every notice the backend has.
fn notices(b: &mut MmalBackend) -> Vec<CameraNotice> {
    std::iter::from_fn(|| b.take_notice()).collect()
}

#[test]
fn the_camera_found_is_reported_with_its_mode() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    for (camera, words) in [
        (
            "imx219",
            "camera: IMX219 (v2), 3280x2464, mode 4 (1640x1232",
        ),
        ("ov5647", "camera: OV5647 (v1), 2592x1944, mode 4 (1296x972"),
        (
            "imx477",
            "camera: unknown sensor \"imx477\" (at most 30 fps",
        ),
    ] {
        let (got, _) = with_camera(dir.path(), camera, "", || {
            let mut b = backend(&ds);
            frames(&mut b, 2);
            notices(&mut b)
        });
        assert_eq!(got.len(), 1, "{camera}: {got:?}");
        assert!(
            !got[0].warning && got[0].text.starts_with(words),
            "{camera}: {got:?}"
        );
    }
    let (e, _) = with_camera(dir.path(), "none", "", || {
        let mut b = backend(&ds);
        let mut video = VideoFrame::with_capacity(PayloadKind::Cme, b.max_frame_bytes());
        b.next(&mut video, &mut SensorFrame::boxed())
            .expect_err("no camera")
    });
    assert!(e.to_string().contains("no camera found"), "{e}");
}

#[test]
fn camera_parameters_reach_the_camera() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    let ((), log) = with_camera(dir.path(), "ov5647", "", || {
        let mut c = MmalConfig::new(ds.meta.width, ds.meta.height, 60.0).expect("config");
        c.mode = 6;
        c.controls = CameraControls {
            shutter_us: 2000,
            exposure: Exposure::Sports,
            awb: 2,
        };
        c.orientation = Orientation {
            hflip: true,
            vflip: false,
            rotation: 180,
        };
        let mut b = MmalBackend::new(c);
        frames(&mut b, 2);
    });
    for line in [
        "sensor_mode 6",
        "video 480x480 60",
        "rotation 180",
        "mirror 2",
        "exposure 6",
        "awb 2",
        "shutter 2000",
    ] {
        assert!(log.lines().any(|l| l == line), "{line:?} not in\n{log}");
    }
}

#[test]
fn a_mode_the_camera_cannot_do_is_clamped_and_reported() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    // OV5647 mode 7 runs above 60 fps only: 30 fps there is not possible.
    let (got, log) = with_camera(dir.path(), "ov5647", "", || {
        let mut b = backend_at(&ds, 30.0, 7);
        let f = frames(&mut b, 3);
        (f.len(), notices(&mut b))
    });
    assert_eq!(got.0, 3, "frames after the clamp");
    let warnings: Vec<_> = got.1.iter().filter(|n| n.warning).collect();
    assert_eq!(warnings.len(), 1, "{:?}", got.1);
    assert!(
        warnings[0].text.contains("does not run at 30 fps")
            && warnings[0].text.contains("CAM_MODE 7 at 61 fps"),
        "{:?}",
        warnings[0]
    );
    assert!(
        log.contains("sensor_mode 7\n") && log.contains("video 480x480 61\n"),
        "{log}"
    );
}

#[test]
fn the_focal_length_comes_from_the_camera_found_unless_set() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    for (camera, fx) in [("imx219", 528.76), ("ov5647", 634.92)] {
        let (model, _) = with_camera(dir.path(), camera, "", || {
            let mut b = backend(&ds);
            assert!(b.camera().is_none(), "no camera before the start");
            frames(&mut b, 1);
            b.camera().expect("a model")
        });
        let i = model.intrinsics;
        assert!((i.fx - fx).abs() < 0.05 && i.fx == i.fy, "{camera}: {i:?}");
        assert_eq!((i.cx, i.cy), (239.5, 239.5), "{camera}");
    }
    let (model, _) = with_camera(dir.path(), "imx219", "", || {
        let m = &ds.meta;
        let mut c = MmalConfig::new(m.width, m.height, m.fps).expect("config");
        c.lens.intrinsics.fx = 600.0;
        c.lens.intrinsics.fy = 601.0;
        c.focal_set = true;
        let mut b = MmalBackend::new(c);
        frames(&mut b, 1);
        b.camera().expect("a model")
    });
    assert_eq!((model.intrinsics.fx, model.intrinsics.fy), (600.0, 601.0));
}

#[test]
fn error_events_are_reported_with_their_status_and_the_camera_restarts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    for fault in ["event-error:3", "output-error:3"] {
        let ((e, again, counters), _) = with_camera(dir.path(), "imx219", fault, || {
            let mut b = backend(&ds);
            frames(&mut b, 4);
            let mut video = VideoFrame::with_capacity(PayloadKind::Cme, b.max_frame_bytes());
            let start = std::time::Instant::now();
            let e = b
                .next(&mut video, &mut SensorFrame::boxed())
                .expect_err(fault);
            // Reported at once, not after the stall timeout.
            assert!(
                start.elapsed() < b_stall(&ds),
                "{fault}: {:?}",
                start.elapsed()
            );
            let again = frames(&mut b, 2);
            (e, again, b.counters().expect("counters"))
        });
        let e = e.to_string();
        assert!(
            e.contains("camera error event: I/O error (7)"),
            "{fault}: {e}"
        );
        assert!(
            !again[0].1 && again[1].1 && again[1].2 == cme(&ds, 1),
            "{fault}"
        );
        assert_eq!(
            (counters.errors, counters.restarts, counters.stalls),
            (1, 1, 0)
        );
    }
}

/// The stall timeout of the dataset's rate.
fn b_stall(ds: &Dataset) -> std::time::Duration {
    MmalConfig::new(ds.meta.width, ds.meta.height, ds.meta.fps)
        .expect("config")
        .stall_timeout()
}

#[test]
fn the_backend_counts_what_it_could_not_pair_and_its_restarts() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    let (c, _) = with_camera(dir.path(), "imx219", "missing:2", || {
        let mut b = backend(&ds);
        frames(&mut b, 4);
        b.counters().expect("counters")
    });
    assert_eq!((c.missing_vectors, c.intra, c.restarts), (1, 1, 0), "{c:?}");
    let (c, _) = with_camera(dir.path(), "imx219", "stall:2", || {
        let mut b = backend(&ds);
        frames(&mut b, 3);
        let mut video = VideoFrame::with_capacity(PayloadKind::Cme, b.max_frame_bytes());
        b.next(&mut video, &mut SensorFrame::boxed())
            .expect_err("stall");
        frames(&mut b, 1);
        b.counters().expect("counters")
    });
    assert_eq!((c.stalls, c.restarts, c.intra), (1, 1, 2), "{c:?}");
}

#[test]
fn exposure_and_white_balance_are_set_on_the_running_camera() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = dataset(dir.path());
    let ((before, more, warned), log) = with_camera(dir.path(), "imx219", "", || {
        let mut b = backend(&ds);
        frames(&mut b, 2);
        notices(&mut b);
        let before = std::fs::read_to_string(dir.path().join("fake-mmal.log")).unwrap_or_default();
        let c = CameraControls {
            shutter_us: 50_000,
            exposure: Exposure::Off,
            awb: 5,
        };
        b.set_controls(&c).expect("set");
        let more = frames(&mut b, 2);
        (before, more.len(), notices(&mut b))
    });
    assert_eq!(more, 2, "frames go on");
    assert!(log.starts_with(&before), "{log}");
    let after: Vec<&str> = log[before.len()..].lines().collect();
    // One frame at 30 fps is 33333 us: the longer exposure is cut to it.
    assert_eq!(after, ["exposure 0", "awb 5", "shutter 33333"], "{log}");
    assert_eq!(warned.len(), 1, "{warned:?}");
    assert!(warned[0].warning && warned[0].text.contains("CAM_SHUTTER 50000 us"));
}
