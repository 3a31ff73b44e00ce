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
