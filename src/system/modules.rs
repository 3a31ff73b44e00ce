//! Kernel modules: `modules.dep` parsing, dependency ordering and loading
//! with `finit_module(2)`.
//!
//! `modules.dep` (made by `depmod -b ROOT VERSION` when the image is built)
//! has one line per module: `kernel/path/mod.ko: kernel/path/dep1.ko …`,
//! where every listed dependency must be loaded before the module itself.

use std::collections::{HashMap, HashSet};
use std::ffi::CString;
use std::fmt;
use std::fs::File;
use std::path::{Path, PathBuf};

/// The dependency table of one kernel's modules directory.
#[derive(Debug, Default)]
pub struct ModuleIndex {
    /// Module name (normalised, see [`normalize_name`]) → relative path.
    paths: HashMap<String, String>,
    /// Module name → names of its direct and indirect dependencies.
    deps: HashMap<String, Vec<String>>,
    /// Names of modules compiled into the kernel (`modules.builtin`).
    builtin: HashSet<String>,
}

/// Why a module list could not be resolved or loaded.
#[derive(Debug)]
pub enum ModuleError {
    /// `modules.dep` line `line` is not `path.ko: deps…`.
    Syntax { line: usize, text: String },
    /// The name is neither a module in `modules.dep` nor built in.
    Unknown(String),
    /// The dependencies of `0` refer back to it.
    Cycle(String),
    /// Reading an index file or a module failed.
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The kernel refused the module.
    Load {
        name: String,
        errno: nix::errno::Errno,
    },
}

impl fmt::Display for ModuleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Syntax { line, text } => {
                write!(
                    f,
                    "modules.dep line {line}: expected 'path.ko: deps', got {text:?}"
                )
            }
            Self::Unknown(name) => write!(f, "module {name} is not in modules.dep"),
            Self::Cycle(name) => write!(f, "module {name} depends on itself"),
            Self::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Self::Load { name, errno } => write!(f, "loading module {name}: {errno}"),
        }
    }
}

impl std::error::Error for ModuleError {}

/// Module names are the file name without `.ko`; `-` and `_` are the same.
pub fn normalize_name(name: &str) -> String {
    let file = name.rsplit('/').next().unwrap_or(name);
    let stem = file.split(".ko").next().unwrap_or(file);
    stem.replace('-', "_")
}

impl ModuleIndex {
    /// Parses the text of `modules.dep` and `modules.builtin`.
    pub fn parse(modules_dep: &str, modules_builtin: &str) -> Result<Self, ModuleError> {
        let mut index = ModuleIndex::default();
        for (number, line) in modules_dep.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let Some((path, deps)) = line.split_once(':') else {
                return Err(ModuleError::Syntax {
                    line: number + 1,
                    text: line.to_string(),
                });
            };
            let path = path.trim();
            if !path.contains(".ko") {
                return Err(ModuleError::Syntax {
                    line: number + 1,
                    text: line.to_string(),
                });
            }
            let name = normalize_name(path);
            index.paths.insert(name.clone(), path.to_string());
            index
                .deps
                .insert(name, deps.split_whitespace().map(normalize_name).collect());
        }
        index.builtin = modules_builtin
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(normalize_name)
            .collect();
        Ok(index)
    }

    /// Reads `DIR/modules.dep` and (if present) `DIR/modules.builtin`.
    pub fn read(dir: &Path) -> Result<Self, ModuleError> {
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read_to_string(&path).map_err(|source| ModuleError::Io { path, source })
        };
        let builtin = read("modules.builtin").unwrap_or_default();
        Self::parse(&read("modules.dep")?, &builtin)
    }

    /// Whether `name` is compiled into the kernel.
    pub fn is_builtin(&self, name: &str) -> bool {
        self.builtin.contains(&normalize_name(name))
    }

    /// The modules to load for `wanted`, every dependency before its users,
    /// each once; built-in modules are left out.
    pub fn load_order<S: AsRef<str>>(&self, wanted: &[S]) -> Result<Vec<String>, ModuleError> {
        let mut order = Vec::new();
        let mut done = HashSet::new();
        for name in wanted {
            let name = normalize_name(name.as_ref());
            if self.builtin.contains(&name) {
                continue;
            }
            self.visit(&name, &mut Vec::new(), &mut done, &mut order)?;
        }
        Ok(order)
    }

    fn visit(
        &self,
        name: &str,
        path: &mut Vec<String>,
        done: &mut HashSet<String>,
        order: &mut Vec<String>,
    ) -> Result<(), ModuleError> {
        if done.contains(name) {
            return Ok(());
        }
        if path.iter().any(|p| p == name) {
            return Err(ModuleError::Cycle(name.to_string()));
        }
        let deps = self
            .deps
            .get(name)
            .ok_or_else(|| ModuleError::Unknown(name.to_string()))?;
        path.push(name.to_string());
        // modules.dep lists dependencies so that loading them from the last to
        // the first works; visiting in that order keeps modprobe's order.
        for dep in deps.iter().rev() {
            self.visit(dep, path, done, order)?;
        }
        path.pop();
        done.insert(name.to_string());
        order.push(name.to_string());
        Ok(())
    }

    /// The path of a module relative to the modules directory.
    pub fn path_of(&self, name: &str) -> Option<&str> {
        self.paths.get(&normalize_name(name)).map(String::as_str)
    }
}

/// What [`load_modules`] did.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// Modules inserted now.
    pub loaded: Vec<String>,
    /// Modules that were already in the kernel.
    pub present: Vec<String>,
}

/// Loads `wanted` and their dependencies from `dir` (e.g.
/// `/lib/modules/$(uname -r)`), in dependency order.
pub fn load_modules<S: AsRef<str>>(dir: &Path, wanted: &[S]) -> Result<LoadReport, ModuleError> {
    let index = ModuleIndex::read(dir)?;
    let mut report = LoadReport::default();
    for name in index.load_order(wanted)? {
        let relative = index
            .path_of(&name)
            .ok_or_else(|| ModuleError::Unknown(name.clone()))?;
        let path = dir.join(relative);
        let file = File::open(&path).map_err(|source| ModuleError::Io {
            path: path.clone(),
            source,
        })?;
        let no_params = CString::default();
        match nix::kmod::finit_module(&file, &no_params, nix::kmod::ModuleInitFlags::empty()) {
            Ok(()) => report.loaded.push(name),
            Err(nix::errno::Errno::EEXIST) => report.present.push(name),
            Err(errno) => return Err(ModuleError::Load { name, errno }),
        }
    }
    Ok(report)
}

/// `/lib/modules/<running kernel release>`.
pub fn running_kernel_dir() -> PathBuf {
    let release = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    Path::new("/lib/modules").join(release.trim())
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEP: &str = "\
kernel/drivers/mmc/host/sdhci-iproc.ko: kernel/drivers/mmc/host/sdhci-pltfm.ko kernel/drivers/mmc/host/sdhci.ko
kernel/drivers/mmc/host/sdhci-pltfm.ko: kernel/drivers/mmc/host/sdhci.ko
kernel/drivers/mmc/host/sdhci.ko: kernel/drivers/mmc/core/mmc_core.ko
kernel/drivers/mmc/core/mmc_core.ko:
kernel/fs/ext4/ext4.ko: kernel/lib/crc16.ko kernel/fs/mbcache.ko kernel/fs/jbd2/jbd2.ko
kernel/lib/crc16.ko:
kernel/fs/mbcache.ko:
kernel/fs/jbd2/jbd2.ko:
kernel/drivers/watchdog/bcm2835_wdt.ko:
";

    fn position(order: &[String], name: &str) -> usize {
        order.iter().position(|n| n == name).unwrap_or(usize::MAX)
    }

    #[test]
    fn dependencies_come_before_their_users() {
        let index = ModuleIndex::parse(DEP, "").unwrap();
        let order = index.load_order(&["sdhci-iproc", "ext4"]).unwrap();
        assert_eq!(order.len(), 8);
        assert!(position(&order, "mmc_core") < position(&order, "sdhci"));
        assert!(position(&order, "sdhci") < position(&order, "sdhci_pltfm"));
        assert!(position(&order, "sdhci_pltfm") < position(&order, "sdhci_iproc"));
        for dep in ["crc16", "mbcache", "jbd2"] {
            assert!(position(&order, dep) < position(&order, "ext4"), "{dep}");
        }
    }

    #[test]
    fn shared_dependencies_are_loaded_once() {
        let index = ModuleIndex::parse(DEP, "").unwrap();
        let order = index
            .load_order(&["sdhci_pltfm", "sdhci-iproc", "sdhci"])
            .unwrap();
        assert_eq!(order, ["mmc_core", "sdhci", "sdhci_pltfm", "sdhci_iproc"]);
    }

    #[test]
    fn builtin_modules_are_skipped() {
        let builtin = "kernel/fs/squashfs/squashfs.ko\nkernel/drivers/mmc/core/mmc_core.ko\n";
        let index = ModuleIndex::parse(DEP, builtin).unwrap();
        assert!(index.is_builtin("squashfs"));
        assert_eq!(
            index.load_order(&["squashfs", "bcm2835-wdt"]).unwrap(),
            ["bcm2835_wdt"]
        );
    }

    #[test]
    fn unknown_module_and_cycle_are_errors() {
        let index = ModuleIndex::parse(DEP, "").unwrap();
        assert!(matches!(index.load_order(&["nope"]), Err(ModuleError::Unknown(n)) if n == "nope"));
        let cyclic = "a.ko: b.ko\nb.ko: a.ko\n";
        let index = ModuleIndex::parse(cyclic, "").unwrap();
        assert!(matches!(
            index.load_order(&["a"]),
            Err(ModuleError::Cycle(_))
        ));
    }

    #[test]
    fn malformed_line_names_its_number() {
        let err = ModuleIndex::parse("a.ko:\ngarbage\n", "").unwrap_err();
        assert!(matches!(err, ModuleError::Syntax { line: 2, .. }), "{err}");
    }

    #[test]
    fn reads_an_index_from_disk() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("modules.dep"), DEP).unwrap();
        let index = ModuleIndex::read(dir.path()).unwrap();
        assert_eq!(
            index.path_of("bcm2835-wdt"),
            Some("kernel/drivers/watchdog/bcm2835_wdt.ko")
        );
    }
}
