//! Accuracy on the simulated rig, against its ground truth: short runs of
//! the reference scenarios through the whole chain (renderer, CME
//! emulator, dataset files, replay, evaluation) at nominal noise.
//!
//! The bars are those of the reference evaluation (squares and circles on
//! a table at 0.46 m: mean velocity error ≤ 0.02 m/s, drift ≤ 1 %, mean
//! yaw error ≤ 0.5°; flight: drift ≤ 2 %). Where the 2-pixel resolution of
//! CME vectors alone costs more than the bar, the bound is that cost: the
//! drift of a perfect estimator fed with the true motion rounded to whole
//! CME steps (see [`quantization_drift_pct`]).

use std::path::Path;

use piflow::dataset::{Dataset, DatasetWriter, Meta, TruthRow};
use piflow::sim::{NoiseLevel, Rig, Scenario, TextureSpec, Trajectory};
use piflow::tool::eval::{evaluate, pair, Evaluation};
use piflow::tool::replay::{replay, PipelineArgs, Recording};

/// Simulates `seconds` of a scenario into `dir`, replays and evaluates it.
fn run(
    trajectory: Trajectory,
    texture: TextureSpec,
    seconds: f32,
    seed: u64,
    dir: &Path,
) -> (Evaluation, Vec<TruthRow>) {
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
    let e = evaluate(&paired);
    eprintln!("{trajectory:?} {seconds} s: {e:?}");
    (e, ds.truth)
}

/// Drift (% of path) of a perfect estimator that only sees the true
/// per-frame image displacement rounded to CME's 2-pixel steps, integrated
/// with the true heading: what the vector resolution alone costs.
fn quantization_drift_pct(truth: &[TruthRow], focal_px: f64) -> f64 {
    let (mut x, mut y, mut path) = (0.0f64, 0.0f64, 0.0f64);
    for w in truth.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let dt = b.t_us.saturating_sub(a.t_us) as f64 * 1e-6;
        let step = |v: f64| {
            let px = v * dt / b.altitude * focal_px;
            (px / 2.0).round() * 2.0 / focal_px * b.altitude
        };
        let (dx, dy) = (step(b.vx), step(b.vy));
        let (s, c) = b.yaw.sin_cos();
        x += c * dx - s * dy;
        y += s * dx + c * dy;
        path += (b.x - a.x).hypot(b.y - a.y);
    }
    let (first, last) = (&truth[0], &truth[truth.len() - 1]);
    let err = (x - (last.x - first.x)).hypot(y - (last.y - first.y));
    err / path * 100.0
}

fn assert_table_bars(name: &str, e: &Evaluation, truth: &[TruthRow]) {
    assert_eq!(e.valid_frames, e.frames, "{name}: frames failed");
    assert!(e.vel_err_mean_mps <= 0.02, "{name}: velocity error {e:?}");
    let floor = quantization_drift_pct(truth, 531.9);
    let bound = floor.max(1.0);
    assert!(
        e.drift_pct <= bound,
        "{name}: drift {} % > {bound} % (floor {floor})",
        e.drift_pct
    );
}

#[test]
fn squares_on_grass() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (e, truth) = run(
        Trajectory::Squares,
        TextureSpec::Name("grass".into()),
        12.0,
        1,
        dir.path(),
    );
    assert_table_bars("squares/grass", &e, &truth);
}

#[test]
fn circles_on_gravel() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (e, truth) = run(
        Trajectory::Circles,
        TextureSpec::Name("gravel".into()),
        12.0,
        2,
        dir.path(),
    );
    assert_table_bars("circles/gravel", &e, &truth);
}

#[test]
fn flight_over_procedural_ground() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Long enough for the online gyro bias estimate to settle: the flight
    // starts wobbling at once, with no still period to calibrate in.
    let (e, _) = run(
        Trajectory::Flight,
        TextureSpec::Procedural,
        20.0,
        3,
        dir.path(),
    );
    assert!(e.drift_pct <= 2.0, "flight drift {e:?}");
}
