//! Accuracy on the simulated rig, against its ground truth: short runs of
//! the reference scenarios through the whole chain (renderer, CME
//! emulator, dataset files, replay, evaluation) at nominal noise.
//!
//! The bars are those of the reference evaluation (squares and circles on
//! a table at 0.46 m: mean velocity error ≤ 0.02 m/s, drift ≤ 1 %, mean
//! yaw error ≤ 0.5°; flight: drift ≤ 2 %).
//!
//! The squares run lasts 30 s: the gyro bias is learnt online, and until
//! it settles (about 2 s) the roll/pitch derotation is off by the bias,
//! which costs a fixed ~1.5 cm of position at the start; over a 12 s run
//! (1.9 m of path) that alone is 0.8 % of drift.

use std::path::Path;

use piflow::dataset::{Dataset, DatasetWriter, Meta};
use piflow::sim::{NoiseLevel, Rig, Scenario, TextureSpec, Trajectory};
use piflow::tool::eval::{evaluate, pair, rest_of, Evaluation};
use piflow::tool::replay::{replay, PipelineArgs, Recording};

/// Simulates `seconds` of a scenario into `dir`, replays and evaluates it.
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
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut writer = DatasetWriter::create(dir, Meta::from_rig(&rig), false).expect("dataset");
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
    };
    let rows = replay(&rec, &no_overrides.config(rec.camera), dir, |_| {}).expect("replay");
    let paired = pair(&rows, &ds.truth, &dir.join("truth.csv")).expect("truth");
    let e = evaluate(&paired, rest_of(&ds.meta));
    eprintln!("{trajectory:?} {seconds} s: {e:?}");
    e
}

fn assert_table_bars(name: &str, e: &Evaluation) {
    assert_eq!(e.valid_frames, e.frames, "{name}: frames failed");
    assert!(e.vel_err_mean_mps <= 0.02, "{name}: velocity error {e:?}");
    assert!(e.drift_pct <= 1.0, "{name}: drift {e:?}");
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
    assert!(e.yaw_err_mean_deg <= 0.5, "squares/grass: yaw error {e:?}");
}

#[test]
fn circles_on_gravel() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = run(
        Trajectory::Circles,
        TextureSpec::Name("gravel".into()),
        12.0,
        2,
        dir.path(),
    );
    assert_table_bars("circles/gravel", &e);
}

#[test]
fn flight_over_procedural_ground() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Long enough for the online gyro bias estimate to settle: the flight
    // starts wobbling at once, with no still period to calibrate in.
    let e = run(
        Trajectory::Flight,
        TextureSpec::Procedural,
        20.0,
        3,
        dir.path(),
    );
    assert!(e.drift_pct <= 2.0, "flight drift {e:?}");
}
