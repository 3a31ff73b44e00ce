//! `piflow sim` from the command line: output files, summary, errors.

use std::process::Command;

fn piflow(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_piflow"))
        .args(args)
        .output()
        .expect("piflow runs")
}

#[test]
fn writes_a_dataset_and_a_summary() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("run");
    let out_str = out.to_str().expect("utf-8 path");
    let args = [
        "sim",
        "--trajectory",
        "flight",
        "--texture",
        "gravel",
        "--duration",
        "0.5",
        "--fps",
        "20",
        "--rest",
        "0.25",
    ];
    let done = piflow(
        &[
            &args[..],
            &[
                "--width", "96", "--height", "64", "--frames", "--out", out_str,
            ],
        ]
        .concat(),
    );
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let stdout = String::from_utf8_lossy(&done.stdout);
    assert!(
        stdout.contains("10 frames") && stdout.contains("path length"),
        "{stdout}"
    );
    for file in [
        "vectors.imv",
        "meta.json",
        "frames.csv",
        "gyro.csv",
        "range.csv",
        "truth.csv",
        "frames/000009.pgm",
    ] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
    let d = piflow::dataset::Dataset::load(&out).expect("loads");
    assert_eq!((d.meta.frames, d.meta.fps, d.meta.width), (10, 20.0, 96));
    assert_eq!(
        d.meta.scenario.map(|s| (s.altitude_m, s.rest_s)),
        Some((2.0, 0.25))
    );
}

#[test]
fn a_rest_out_of_range_is_refused() {
    let done = piflow(&[
        "sim",
        "--trajectory",
        "squares",
        "--texture",
        "procedural",
        "--rest",
        "61",
        "--out",
        "/nonexistent",
    ]);
    assert!(!done.status.success());
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(stderr.contains("rest 61 s outside 0..60"), "{stderr}");
}

#[test]
fn bad_names_list_the_valid_ones() {
    let done = piflow(&[
        "sim",
        "--trajectory",
        "spiral",
        "--texture",
        "grass",
        "--out",
        "/nonexistent",
    ]);
    assert!(!done.status.success());
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(
        stderr.contains("squares, circles, hover-yaw, flight"),
        "{stderr}"
    );

    let done = piflow(&[
        "sim",
        "--trajectory",
        "squares",
        "--texture",
        "marble",
        "--out",
        "/nonexistent",
    ]);
    assert!(!done.status.success());
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(
        stderr.contains("marble.png") && stderr.contains("procedural"),
        "{stderr}"
    );
}
