//! `piflow bench --dataset`: per-stage times on a dataset's own frames,
//! the fields it writes for the OpenCV comparison, and its errors.

use std::path::Path;
use std::process::Command;

fn piflow(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_piflow"))
        .args(args)
        .output()
        .expect("piflow runs")
}

/// A 1.5 s squares flight at 160×128 (45 frames), with luma planes if asked.
fn simulate(out: &Path, luma: bool) {
    let out = out.to_str().expect("utf-8 path");
    let mut args = vec![
        "sim",
        "--trajectory",
        "squares",
        "--texture",
        "procedural",
        "--duration",
        "1.5",
        "--rest",
        "0.25",
        "--width",
        "160",
        "--height",
        "128",
        "--out",
        out,
    ];
    if luma {
        args.push("--luma");
    }
    let done = piflow(&args);
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
}

/// The fields of a `--write-fits` file: (pairs, has model, inliers).
fn read_fits(bytes: &[u8]) -> Vec<(usize, bool, usize)> {
    assert_eq!(&bytes[..8], b"PFFITS01");
    let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
    let mut at = 12;
    let mut fits = Vec::new();
    for _ in 0..word(8) {
        let (n, has) = (word(at), word(at + 4) == 1);
        at += 8 + 20 + 16 * n;
        let inliers = bytes[at..at + n].iter().filter(|&&b| b == 1).count();
        at += n;
        fits.push((n, has, inliers));
    }
    assert_eq!(at, bytes.len(), "nothing after the last field");
    fits
}

#[test]
fn stage_times_and_fields_of_a_dataset() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("run");
    simulate(&data, true);
    let fits = dir.path().join("fits.bin");
    let done = piflow(&[
        "bench",
        "--dataset",
        data.to_str().unwrap(),
        "--flow",
        "sad",
        "--passes",
        "1",
        "--json",
        "--write-fits",
        fits.to_str().unwrap(),
    ]);
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&done.stdout).expect("JSON");
    assert_eq!(report["flow"], "sad");
    assert_eq!(report["frames"], 44, "every frame after the first");
    let mean = |stage: &str| report[stage]["mean_us"].as_f64().expect(stage);
    for stage in ["flow_stage", "selection", "fit", "process", "total"] {
        assert!(mean(stage) > 0.0, "{stage}: {report}");
    }
    let sum = mean("flow_stage") + mean("process");
    assert!((mean("total") - sum).abs() < 1e-6 * sum, "{report}");
    let fields = read_fits(&std::fs::read(&fits).expect("fits written"));
    assert_eq!(fields.len(), 44);
    // Block matching on a textured ground: every field fitted, most of
    // its vectors inliers.
    for (n, has, inliers) in fields {
        assert!(
            has && n > 30 && inliers * 10 >= n * 7,
            "{n} {has} {inliers}"
        );
    }
}

#[test]
fn a_cpu_estimator_without_luma_planes_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("run");
    simulate(&data, false);
    let done = piflow(&["bench", "--dataset", data.to_str().unwrap(), "--flow", "lk"]);
    assert!(!done.status.success());
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(stderr.contains("luma.raw"), "{stderr}");
    let done = piflow(&["bench", "--dataset", data.to_str().unwrap()]);
    assert!(done.status.success(), "cme reads the vectors");
}
