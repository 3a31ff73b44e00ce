//! Dataset files: write → load roundtrip, and clear errors on damaged files.

use piflow::dataset::{Dataset, DatasetWriter, ScenarioMeta, TruthRow};
use piflow::estimation::flow::cme::frame_bytes;
use piflow::estimation::{GyroSample, RangeSample};
use piflow::sim::{NoiseLevel, Rig, Scenario, TextureSpec, Trajectory};
use std::path::Path;

struct Recorded {
    imv: Vec<u8>,
    times: Vec<u64>,
    gyro: Vec<GyroSample>,
    range: Vec<RangeSample>,
    truth: Vec<TruthRow>,
    frame: Vec<u8>,
}

/// Simulates a short run into `dir` and returns what the rig produced.
fn simulate(dir: &Path, frames: bool) -> Recorded {
    let scenario = Scenario {
        trajectory: Trajectory::Circles,
        texture: TextureSpec::Procedural,
        duration_s: 1.0,
        rest_s: 0.25,
        noise: NoiseLevel::Harsh,
        width: 80,
        height: 64,
        ..Scenario::default()
    };
    let mut rig = Rig::new(&scenario).expect("rig");
    let mut writer = DatasetWriter::create(dir, rig.dataset_meta(), frames).expect("create");
    let mut r = Recorded {
        imv: vec![],
        times: vec![],
        gyro: vec![],
        range: vec![],
        truth: vec![],
        frame: vec![],
    };
    while let Some(step) = rig.step() {
        writer.write_step(&step).expect("write");
        r.imv.extend_from_slice(step.cme);
        r.times.push(step.t_us);
        r.gyro.extend_from_slice(step.gyro);
        r.range.extend_from_slice(step.range);
        r.truth.push(step.truth);
        r.frame = step.frame.to_vec();
    }
    writer.finish().expect("finish");
    r
}

#[test]
fn write_then_load_gives_back_every_value() {
    let dir = tempfile::tempdir().expect("tempdir");
    let recorded = simulate(dir.path(), true);
    let d = Dataset::load(dir.path()).expect("load");
    assert_eq!(d.meta.frames, 30);
    assert_eq!((d.meta.width, d.meta.height, d.meta.fps), (80, 64, 30.0));
    assert_eq!(d.meta.intrinsics.cx, 39.5);
    let scenario = d.meta.scenario.as_ref().expect("scenario");
    assert_eq!(
        (scenario.trajectory.as_str(), scenario.noise.as_str()),
        ("circles", "harsh")
    );
    assert_eq!(scenario.texture, "procedural");
    assert_eq!((scenario.duration_s, scenario.rest_s), (1.0, 0.25));
    assert_eq!(d.imv, recorded.imv);
    assert_eq!(d.imv.len(), 30 * frame_bytes(80, 64));
    assert_eq!(d.frame_times, recorded.times);
    assert_eq!(d.gyro, recorded.gyro);
    assert_eq!(d.range, recorded.range);
    assert_eq!(d.truth, recorded.truth);
    assert_eq!(
        d.cme_frame(29),
        Some(&recorded.imv[29 * frame_bytes(80, 64)..])
    );
    assert_eq!(d.cme_frame(30), None);
    let pgm = std::fs::read(dir.path().join("frames/000029.pgm")).expect("pgm");
    assert!(pgm.starts_with(b"P5\n80 64\n255\n"));
    assert_eq!(&pgm[13..], &recorded.frame[..]);
}

fn load_error(dir: &Path) -> String {
    Dataset::load(dir)
        .expect_err("damaged dataset must not load")
        .to_string()
}

fn edit(dir: &Path, file: &str, f: impl FnOnce(String) -> String) {
    let path = dir.join(file);
    let text = std::fs::read_to_string(&path).expect("read");
    std::fs::write(&path, f(text)).expect("write");
}

#[test]
fn truncated_imv_names_the_file_and_sizes() {
    let dir = tempfile::tempdir().expect("tempdir");
    simulate(dir.path(), false);
    let path = dir.path().join("vectors.imv");
    let imv = std::fs::read(&path).expect("imv");
    std::fs::write(&path, &imv[..imv.len() - 7]).expect("truncate");
    let err = load_error(dir.path());
    assert!(
        err.contains("vectors.imv") && err.contains(&format!("{}", imv.len() - 7)),
        "{err}"
    );
    assert!(
        err.contains(&format!("{}", imv.len())),
        "expected size: {err}"
    );
    // A whole frame missing is a count mismatch with meta.json.
    std::fs::write(&path, &imv[..imv.len() - frame_bytes(80, 64)]).expect("drop frame");
    assert!(load_error(dir.path()).contains("30 frames"));
}

#[test]
fn csv_problems_name_file_line_and_column() {
    let dir = tempfile::tempdir().expect("tempdir");
    simulate(dir.path(), false);
    let d = dir.path();

    edit(d, "gyro.csv", |t| {
        t.replacen("t_us,wx,wy,wz", "t_us,wx,wz", 1)
    });
    let err = load_error(d);
    assert!(
        err.contains("gyro.csv:1") && err.contains("missing column 'wy'"),
        "{err}"
    );

    simulate(d, false);
    edit(d, "range.csv", |t| {
        let mut lines: Vec<String> = t.lines().map(String::from).collect();
        lines[3] = format!("{},abc", lines[3].split(',').next().unwrap_or("0"));
        lines.join("\n") + "\n"
    });
    let err = load_error(d);
    assert!(
        err.contains("range.csv:4") && err.contains("distance_m") && err.contains("'abc'"),
        "{err}"
    );

    simulate(d, false);
    edit(d, "frames.csv", |t| {
        t.lines().take(20).collect::<Vec<_>>().join("\n") + "\n"
    });
    let err = load_error(d);
    assert!(
        err.contains("frames.csv") && err.contains("19 rows") && err.contains("30 frames"),
        "{err}"
    );

    simulate(d, false);
    edit(d, "truth.csv", |t| {
        t.lines().take(30).collect::<Vec<_>>().join("\n") + "\n"
    });
    let err = load_error(d);
    assert!(
        err.contains("truth.csv") && err.contains("29 rows"),
        "{err}"
    );

    simulate(d, false);
    edit(d, "gyro.csv", |t| {
        let mut lines: Vec<&str> = t.lines().collect();
        lines.swap(5, 6);
        lines.join("\n") + "\n"
    });
    let err = load_error(d);
    assert!(
        err.contains("gyro.csv:7") && err.contains("not after"),
        "{err}"
    );

    simulate(d, false);
    edit(d, "meta.json", |t| {
        t.replace("\"width\": 80", "\"width\": \"wide\"")
    });
    let err = load_error(d);
    assert!(err.contains("meta.json:3"), "{err}");
}

#[test]
fn scenario_without_rest_loads_as_moving_from_the_start() {
    // meta.json written before the still period existed.
    let old = r#"{"trajectory": "squares", "texture": "grass", "altitude_m": 0.46,
        "noise": "nominal", "seed": 1, "duration_s": 60.0}"#;
    let scenario: ScenarioMeta = serde_json::from_str(old).expect("old scenario loads");
    assert_eq!((scenario.duration_s, scenario.rest_s), (60.0, 0.0));
}

#[test]
fn missing_files_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    simulate(dir.path(), false);
    std::fs::remove_file(dir.path().join("range.csv")).expect("rm");
    assert!(load_error(dir.path()).contains("range.csv"));
    // truth.csv is optional (recorded flights have none).
    simulate(dir.path(), false);
    std::fs::remove_file(dir.path().join("truth.csv")).expect("rm");
    let d = Dataset::load(dir.path()).expect("loads without truth");
    assert!(d.truth.is_empty());
}

#[test]
fn absurd_sizes_in_meta_json_are_reported_not_overflowed() {
    // The expected size used to overflow while the message was written.
    let dir = tempfile::tempdir().expect("tempdir");
    simulate(dir.path(), false);
    let huge = 4_000_000_000u32;
    let set = |keys: &[&str], value: u32| {
        edit(dir.path(), "meta.json", |text| {
            let mut meta: serde_json::Value = serde_json::from_str(&text).expect("json");
            for key in keys {
                meta[*key] = value.into();
            }
            meta.to_string()
        });
    };
    set(&["frames"], huge);
    let err = load_error(dir.path());
    let (width, height) = (80, 64);
    let total = frame_bytes(width, height) as u128 * u128::from(huge);
    assert!(err.contains(&format!("= {total} ")), "{err}");
    // A frame size whose buffer size a 32-bit sensor cannot compute.
    set(&["width", "height"], huge);
    let err = load_error(dir.path());
    assert!(err.contains("sides 1..=8192 px"), "{err}");
}
