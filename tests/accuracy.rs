//! Accuracy on the simulated rig, against its ground truth: short runs of
//! the reference scenarios through the whole chain (renderer, CME
//! emulator, dataset files, replay, evaluation) at nominal noise.
//!
//! The bars are those of the reference evaluation (squares and circles on
//! a table at 0.46 m: mean velocity error ≤ 0.02 m/s, drift ≤ 1 %, mean
//! yaw error ≤ 0.5°; flight: drift ≤ 2 %).
//!
//! Every run starts with the simulator's 2 s still period, in which the
//! pipeline calibrates the gyro bias; the errors are scored after it. The
//! yaw then follows the gyro, so its error is the calibration's: a bias
//! known to ~1e-4 rad/s from 2 s of L3GD20H noise, i.e. a few tenths of a
//! degree over half a minute at worst.

use std::path::Path;

use piflow::dataset::{Dataset, DatasetWriter};
use piflow::estimation::flow::FlowKind;
use piflow::sim::{NoiseLevel, Rig, Scenario, TextureSpec, Trajectory};
use piflow::tool::eval::{evaluate, pair, rest_of, Evaluation};
use piflow::tool::replay::{replay, replay_with, PipelineArgs, Recording};

/// Simulates `seconds` of a scenario at nominal noise into `dir`, replays
/// and evaluates it.
fn run(
    trajectory: Trajectory,
    texture: TextureSpec,
    seconds: f32,
    seed: u64,
    dir: &Path,
) -> Evaluation {
    let scenario = Scenario {
        trajectory,
        texture,
        duration_s: seconds,
        noise: NoiseLevel::Nominal,
        seed,
        ..Scenario::default()
    };
    run_scenario(&scenario, dir)
}

/// Simulates `scenario` into `dir`, replays and evaluates it.
fn run_scenario(scenario: &Scenario, dir: &Path) -> Evaluation {
    let trajectory = scenario.trajectory;
    let seconds = scenario.duration_s;
    let mut rig = Rig::new(scenario).expect("rig");
    let mut writer = DatasetWriter::create(dir, rig.dataset_meta(), false).expect("dataset");
    while let Some(step) = rig.step() {
        writer.write_step(&step).expect("write");
    }
    writer.finish().expect("finish");

    let ds = Dataset::load(dir).expect("load");
    let rec = Recording::from_dataset(&ds);
    let no_overrides = PipelineArgs {
        max_sad: None,
        threshold: None,
        seed: None,
        flow: Default::default(),
    };
    let rows = replay(&rec, &no_overrides.config(rec.camera), dir, |_| {}).expect("replay");
    let paired = pair(&rows, &ds.truth, &dir.join("truth.csv")).expect("truth");
    let e = evaluate(&paired, rest_of(&ds.meta));
    eprintln!("{trajectory:?} {seconds} s: {e:?}");
    e
}

/// A rig standing still over a noiseless image gives identical frames, so
/// every CME buffer after the first is all zeros: a still scene, with the
/// quality of any good frame (not the "no motion information" of the
/// stream's first buffer).
#[test]
fn a_still_noiseless_scene_reads_still_with_full_quality() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scenario = Scenario {
        texture: TextureSpec::Name("grass".into()),
        duration_s: 3.0,
        rest_s: 3.0,
        noise: NoiseLevel::None,
        ..Scenario::default()
    };
    let e = run_scenario(&scenario, dir.path());
    assert_eq!(e.valid_frames, e.frames, "still frames failed: {e:?}");
    assert!(e.quality_mean >= 200.0, "quality of a still scene: {e:?}");
}

fn assert_table_bars(name: &str, e: &Evaluation) {
    assert_eq!(e.valid_frames, e.frames, "{name}: frames failed");
    let velocity = e.vel_err_mean_mps.expect("a valid frame");
    assert!(velocity <= 0.02, "{name}: velocity error {e:?}");
    assert!(e.drift_pct <= 1.0, "{name}: drift {e:?}");
    assert!(e.yaw_err_mean_deg <= 0.5, "{name}: yaw error {e:?}");
}

#[test]
fn squares_on_grass() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = run(
        Trajectory::Squares,
        TextureSpec::Name("grass".into()),
        30.0,
        1,
        dir.path(),
    );
    assert_table_bars("squares/grass", &e);
}

#[test]
fn circles_on_gravel() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = run(
        Trajectory::Circles,
        TextureSpec::Name("gravel".into()),
        20.0,
        2,
        dir.path(),
    );
    assert_table_bars("circles/gravel", &e);
}

#[test]
fn flight_over_procedural_ground() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = run(
        Trajectory::Flight,
        TextureSpec::Procedural,
        20.0,
        3,
        dir.path(),
    );
    assert!(e.drift_pct <= 2.0, "flight drift {e:?}");
}

#[test]
fn turning_in_place_keeps_the_heading() {
    // No bar in the reference; the turns start and stop slowly, which the
    // 2-px vectors alone lose (this run from the first frame, without the
    // still start: 0.38°; 30 s with seed 1: 1.4–1.6°).
    let dir = tempfile::tempdir().expect("tempdir");
    let e = run(
        Trajectory::HoverYaw,
        TextureSpec::Name("gravel".into()),
        15.0,
        4,
        dir.path(),
    );
    assert_eq!(e.valid_frames, e.frames, "hover-yaw: frames failed");
    assert!(e.yaw_err_mean_deg <= 0.5, "hover-yaw: yaw error {e:?}");
}

/// The CPU estimators on the simulator's luma planes, through the same
/// chain: a short squares run on grass, every estimator on the same
/// dataset and truth. Sub-pixel flow beats the CME's 2-px vectors.
#[test]
fn cpu_flow_on_luma_planes_beats_cme_vectors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scenario = Scenario {
        trajectory: Trajectory::Squares,
        texture: TextureSpec::Name("grass".into()),
        duration_s: 8.0,
        noise: NoiseLevel::Nominal,
        ..Scenario::default()
    };
    let mut rig = Rig::new(&scenario).expect("rig");
    let writer = DatasetWriter::create(dir.path(), rig.dataset_meta(), false).expect("dataset");
    let mut writer = writer.with_luma().expect("luma.raw");
    while let Some(step) = rig.step() {
        writer.write_step(&step).expect("write");
    }
    writer.finish().expect("finish");
    let ds = Dataset::load(dir.path()).expect("load");
    let rec = Recording::from_dataset(&ds);
    let args = PipelineArgs {
        max_sad: None,
        threshold: None,
        seed: None,
        flow: Default::default(),
    };
    let config = args.config(rec.camera);
    let mut errors = Vec::new();
    for flow in FlowKind::ALL {
        let rows = replay_with(&rec, &config, flow, dir.path(), |_| {}).expect("replay");
        let paired = pair(&rows, &ds.truth, &dir.path().join("truth.csv")).expect("truth");
        let e = evaluate(&paired, rest_of(&ds.meta));
        eprintln!("{flow}: {e:?}");
        assert_eq!(e.valid_frames, e.frames, "{flow}: frames failed");
        errors.push(e.vel_err_mean_mps.expect("a valid frame"));
    }
    let (cme, sad, lk) = (errors[0], errors[1], errors[2]);
    assert!(sad <= 0.015 && lk <= 0.015, "sad {sad}, lk {lk} m/s");
    assert!(
        sad < cme / 2.0 && lk < cme / 2.0,
        "cme {cme}, sad {sad}, lk {lk}"
    );
}
