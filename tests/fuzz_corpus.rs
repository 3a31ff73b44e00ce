//! Replays the committed fuzz corpora (`fuzz/corpus/TARGET/`) through the
//! fuzz targets' own bodies (`fuzz/src/lib.rs`, included here): every input
//! the campaign kept, and every input that once found a bug, still passes
//! its target's checks. This is the fuzzing that `cargo test` (and so
//! `make test`) runs; `make fuzz-smoke` and `make fuzz` run the fuzzer.

use std::fs;
use std::path::Path;

#[path = "../fuzz/src/lib.rs"]
mod targets;

/// Runs every file of `fuzz/corpus/NAME` through the target NAME.
fn replay(name: &str) {
    let (_, target) = targets::TARGETS
        .iter()
        .find(|(n, _)| *n == name)
        .expect("a target of that name");
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(name);
    let mut files: Vec<_> = fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.expect("corpus entry").path())
        .collect();
    files.sort();
    assert!(files.len() >= 3, "{}: corpus too small", dir.display());
    for path in files {
        let bytes = fs::read(&path).expect("corpus file");
        let outcome = std::panic::catch_unwind(|| target(&bytes));
        assert!(outcome.is_ok(), "{name}: {} fails", path.display());
    }
}

#[test]
fn every_target_has_a_corpus() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
    let mut dirs: Vec<String> = fs::read_dir(&root)
        .expect("fuzz/corpus")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    dirs.sort();
    let mut names: Vec<String> = targets::TARGETS
        .iter()
        .map(|(n, _)| n.to_string())
        .collect();
    names.sort();
    assert_eq!(dirs, names);
}

#[test]
fn mavlink_in_corpus() {
    replay("mavlink_in");
}

#[test]
fn sonar_corpus() {
    replay("sonar");
}

#[test]
fn imv_corpus() {
    replay("imv");
}

#[test]
fn config_corpus() {
    replay("config");
}

#[test]
fn params_store_corpus() {
    replay("params_store");
}

#[test]
fn dataset_corpus() {
    replay("dataset");
}

#[test]
fn h264_corpus() {
    replay("h264");
}
