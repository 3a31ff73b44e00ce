//! Recording on the sensor: the daemon records what its (simulated) camera
//! and sensors produce, and `piflow replay` of the recording gives the
//! estimates of `piflow replay` of the simulator's own dataset for the same
//! scenario.

use std::path::Path;
use std::process::Command;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use piflow::app::source::SourceSpec;
use piflow::app::{config, run_daemon, Exit, Overrides};
use piflow::dataset::{Dataset, DatasetWriter};
use piflow::sim::{Rig, Scenario};
use piflow::tool::replay::{load_and_replay, PipelineArgs, ReplayRow};

const SOURCE: &str = "sim:circles,size=160x160,fps=20,duration=2,rest=0.25";

/// The scenario the daemon runs for [`SOURCE`], written by the simulator.
fn simulate(dir: &Path) {
    let Ok(SourceSpec::Sim {
        scenario,
        size: Some((width, height)),
        fps: Some(fps),
    }) = SOURCE.parse()
    else {
        panic!("{SOURCE} is not a sim source with size and fps");
    };
    let scenario = Scenario {
        width,
        height,
        fps,
        ..scenario
    };
    let mut rig = Rig::new(&scenario).unwrap();
    let mut writer = DatasetWriter::create(dir, rig.dataset_meta(), false).unwrap();
    while let Some(step) = rig.step() {
        writer.write_step(&step).unwrap();
    }
    writer.finish().unwrap();
}

fn replay(dir: &Path) -> Vec<ReplayRow> {
    let args = PipelineArgs {
        max_sad: None,
        threshold: None,
        seed: None,
        flow: Default::default(),
    };
    load_and_replay(dir, &args).unwrap().1
}

#[test]
fn a_recording_replays_like_the_simulators_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let record = tmp.path().join("rec");
    let overrides = Overrides {
        source: Some(SOURCE.into()),
        duration: Some(Duration::from_secs(3)),
        record: Some(record.clone()),
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    let exit = run_daemon(&daemon_config, &[], &AtomicBool::new(false)).unwrap();
    assert_eq!(exit, Exit::Elapsed);

    let recorded = record.join("0001");
    let ds = Dataset::load(&recorded).unwrap();
    assert!(!ds.meta.live && ds.truth.is_empty());
    assert_eq!(ds.meta.frames, 40, "every frame recorded");
    let simulated = tmp.path().join("sim");
    simulate(&simulated);

    let live = replay(&recorded);
    let reference = replay(&simulated);
    assert_eq!(live.len(), reference.len());
    assert!(live.len() > 30);
    // The recording is on CLOCK_MONOTONIC: the same frames, shifted.
    let shift = live[0].estimate.t_us - reference[0].estimate.t_us;
    for (a, b) in live.iter().zip(&reference) {
        assert_eq!(a.frame, b.frame);
        assert_eq!(a.estimate.t_us - b.estimate.t_us, shift);
        let (mut a, b) = (a.estimate, b.estimate);
        a.t_us = b.t_us;
        assert_eq!(a, b, "frame estimates differ");
    }
}

#[test]
fn eval_says_a_recording_has_no_truth_and_replay_works_without() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("set");
    simulate(&dir);
    std::fs::remove_file(dir.join("truth.csv")).unwrap();
    let piflow = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_piflow"))
            .args(args)
            .output()
            .unwrap()
    };
    let path = dir.to_str().unwrap();
    let replayed = piflow(&["replay", path]);
    assert!(replayed.status.success());
    let rows = String::from_utf8_lossy(&replayed.stdout).lines().count();
    assert!(rows > 30, "{rows} lines");
    let eval = piflow(&["eval", path]);
    assert!(!eval.status.success());
    let err = String::from_utf8_lossy(&eval.stderr);
    assert!(err.contains("no ground truth in this dataset"), "{err}");
}

/// REC_ENABLE set over MAVLink starts and closes recordings while the
/// daemon runs; with no `--record` they go to the data directory's `rec/`.
#[test]
fn rec_enable_over_mavlink_starts_and_stops_recordings() {
    use piflow::app::run_with_source;
    use piflow::app::settings::Settings;
    use piflow::app::source;
    use piflow::link::client::Client;

    let tmp = tempfile::tempdir().unwrap();
    let listen = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let overrides = Overrides {
        links: vec![format!("udpin:127.0.0.1:{listen}")],
        data_dir: Some(tmp.path().to_path_buf()),
        duration: Some(Duration::from_secs(5)),
        ..Overrides::default()
    };
    let (daemon_config, warnings) = config::resolve(None, &overrides);
    assert!(warnings.is_empty(), "{warnings:?}");
    let spec: SourceSpec = "sim:circles,size=160x160,fps=20,rest=0".parse().unwrap();
    let camera = Settings::from_params(&daemon_config.params()).camera;
    let source = source::open(&spec, piflow::estimation::flow::FlowKind::Cme, &camera).unwrap();
    let daemon = std::thread::spawn(move || {
        let stop = AtomicBool::new(false);
        run_with_source(&daemon_config, Some(Box::new(source)), None, &[], &stop)
    });

    let url = format!("udpout:127.0.0.1:{listen}").parse().unwrap();
    let mut gcs = Client::connect(&url, 0, Duration::from_secs(2)).unwrap();
    let rec = tmp.path().join("rec");
    assert_eq!(gcs.get("REC_ENABLE").unwrap().value, 0.0);
    std::thread::sleep(Duration::from_millis(500));
    assert!(!rec.exists(), "nothing recorded before REC_ENABLE");
    for (value, hold_ms) in [("1", 1000), ("0", 500), ("1", 800)] {
        assert_eq!(
            gcs.set("REC_ENABLE", value).unwrap().value.to_string(),
            value
        );
        std::thread::sleep(Duration::from_millis(hold_ms));
    }
    assert_eq!(daemon.join().unwrap().unwrap(), Exit::Elapsed);

    // 1 s at 20 fps, then 0.8 s until the daemon ended, give or take the
    // frames in flight when the parameter changed.
    let first = Dataset::load(&rec.join("0001")).unwrap();
    let second = Dataset::load(&rec.join("0002")).unwrap();
    assert!(!first.meta.live && !second.meta.live, "both closed");
    assert!(
        (12..=24).contains(&first.meta.frames),
        "{}",
        first.meta.frames
    );
    assert!(second.meta.frames >= 10, "{}", second.meta.frames);
    assert!(!first.motion[0] && first.motion[1..].iter().all(|&m| m));
    assert!(replay(&rec.join("0001")).len() + 1 >= first.meta.frames as usize);
    assert!(!rec.join("0003").exists());
}
