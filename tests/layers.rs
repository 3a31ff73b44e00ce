//! The modules form layers: a module imports only from layers below its own.
//!
//! Reads every file under `src/` (except the binaries, which sit on top),
//! finds each `crate::MODULE` path and checks MODULE's layer against the
//! file's own, unit tests included. Modules on the same layer are
//! independent of each other.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

/// The layers, lowest first; the order of `src/lib.rs`'s table.
const LAYERS: &[&[&str]] = &[
    &["estimation"],
    &["drivers"],
    &["platform"],
    &["params"],
    &["sensors", "link", "dataset"],
    &["camera"],
    &["sim"],
    &["app"],
    &["system", "tool"],
];

fn layer_of(module: &str) -> Option<usize> {
    LAYERS.iter().position(|layer| layer.contains(&module))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in fs::read_dir(dir).expect("read src") {
        let path = entry.expect("dir entry").path();
        if path.is_dir() {
            if path.file_name().is_some_and(|n| n != "bin") {
                rust_files(&path, out);
            }
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The top-level module a file belongs to (`src/link/hub.rs` → `link`).
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).expect("under src");
    let first = rel.components().next().expect("non-empty path");
    let name = first.as_os_str().to_string_lossy();
    name.trim_end_matches(".rs").to_string()
}

/// Every top-level module named as `crate::NAME` in `text`.
fn imported_modules(text: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    for (i, _) in text.match_indices("crate::") {
        let before = text[..i].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$') {
            continue;
        }
        let name: String = text[i + 7..]
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        if !name.is_empty() {
            found.insert(name);
        }
    }
    found
}

#[test]
fn no_module_imports_from_its_own_layer_or_above() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut violations = Vec::new();
    for file in &files {
        let module = module_of(&src, file);
        if module == "lib" {
            continue;
        }
        let own = layer_of(&module)
            .unwrap_or_else(|| panic!("{}: module `{module}` has no layer", file.display()));
        let source = fs::read_to_string(file).expect("read source");
        for used in imported_modules(&source) {
            if used == module {
                continue;
            }
            match layer_of(&used) {
                Some(layer) if layer < own => {}
                Some(_) => violations.push(format!(
                    "{}: `{module}` (layer {own}) uses `crate::{used}`",
                    file.strip_prefix(&src).unwrap_or(file).display()
                )),
                None => violations.push(format!(
                    "{}: `crate::{used}` is not in the layer table",
                    file.display()
                )),
            }
        }
    }
    assert!(
        violations.is_empty(),
        "imports against the layers:\n{}",
        violations.join("\n")
    );
}

#[test]
fn every_top_level_module_has_a_layer() {
    let lib = fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs"))
        .expect("read lib.rs");
    let modules: Vec<&str> = lib
        .lines()
        .filter_map(|l| l.trim().strip_prefix("pub mod "))
        .map(|m| m.trim_end_matches(';'))
        .collect();
    assert!(modules.len() >= 10, "lib.rs lists {modules:?}");
    for m in modules {
        assert!(layer_of(m).is_some(), "module `{m}` has no layer");
    }
}

#[test]
fn the_checker_sees_an_upward_import() {
    let text = "use crate::link::hub;\nfn f() { crate::app::run(); }\n#[cfg(test)]\nmod tests { use crate::sim::Rig; }";
    let found = imported_modules(text);
    assert_eq!(
        found.into_iter().collect::<Vec<_>>(),
        ["app".to_string(), "link".to_string(), "sim".to_string()]
    );
    assert!(imported_modules("$crate::x and notcrate::y").is_empty());
}
