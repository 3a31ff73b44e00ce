//! The image's system configuration, `/etc/piflow/system.toml` on the
//! read-only root: kernel modules, partitions, watchdog, log bounds and the
//! daemon's command line. It belongs to the image, not to the user (whose
//! settings are `piflow.toml` on the boot partition), because it must be
//! readable before any other partition is mounted.

use serde::Deserialize;
use std::fmt;
use std::path::{Path, PathBuf};

/// Where PID 1 reads its configuration.
pub const SYSTEM_CONFIG: &str = "/etc/piflow/system.toml";
/// Where the first stage (initramfs, emulated board only) reads its configuration.
pub const STAGE1_CONFIG: &str = "/etc/piflow/stage1.toml";

/// Everything PID 1 needs to bring the system up.
#[derive(Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SystemConfig {
    /// Kernel modules to load (with their dependencies) before mounting.
    pub modules: Vec<String>,
    /// The user-editable boot partition, mounted read-only.
    pub boot: Partition,
    /// The persistent data partition, mounted read-write.
    pub data: DataPartition,
    pub watchdog: Watchdog,
    pub log: LogConfig,
    pub daemon: Daemon,
}

/// A partition to mount.
#[derive(Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Partition {
    pub device: PathBuf,
    pub mount_point: PathBuf,
    pub fstype: String,
    /// Mount options passed to the file system (`data` of mount(2)).
    #[serde(default)]
    pub options: String,
}

/// The data partition and the pristine file system that replaces it when
/// it is blank or unreadable.
#[derive(Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DataPartition {
    #[serde(flatten)]
    pub partition: Partition,
    /// A raw, empty file-system image on the root (compressed there by squashfs).
    pub template: PathBuf,
}

/// The hardware watchdog.
#[derive(Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Watchdog {
    /// Whether to arm it at all.
    pub enabled: bool,
    pub device: PathBuf,
    /// Seconds without a feed before the board resets.
    pub timeout_s: u32,
    /// Test only, never set on the card: the emulated board's boot test
    /// sets it in that image's own system.toml. When this file exists as
    /// supervision starts, PID 1's main loop stops making progress (see
    /// `Pid1::supervise`) so that the test sees the watchdog reset the
    /// board. The card's root is read-only and its system.toml names no
    /// such file, so nothing on the card can reach it.
    pub test_hang_file: Option<PathBuf>,
}

/// Bounds of the log on the data partition.
#[derive(Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// File name inside the data partition.
    pub file: String,
    pub max_bytes: u64,
    /// Rotated files kept besides the current one.
    pub keep: u32,
}

/// How the daemon is started.
#[derive(Debug, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Daemon {
    /// The daemon's command-line arguments (without the program name).
    pub args: Vec<String>,
    /// Seconds to wait after an unrecoverable state before rebooting.
    pub fatal_reboot_delay_s: u32,
}

impl Default for SystemConfig {
    fn default() -> Self {
        Self {
            modules: Vec::new(),
            boot: Partition {
                device: "/dev/mmcblk0p1".into(),
                mount_point: "/boot".into(),
                fstype: "vfat".into(),
                options: "umask=0022".into(),
            },
            data: DataPartition {
                partition: Partition {
                    device: "/dev/mmcblk0p3".into(),
                    mount_point: "/data".into(),
                    fstype: "ext4".into(),
                    options: String::new(),
                },
                template: "/usr/share/piflow/data.ext4".into(),
            },
            watchdog: Watchdog::default(),
            log: LogConfig::default(),
            daemon: Daemon::default(),
        }
    }
}

impl Default for Watchdog {
    fn default() -> Self {
        Self {
            enabled: true,
            device: "/dev/watchdog".into(),
            timeout_s: 15,
            test_hang_file: None,
        }
    }
}

impl Default for LogConfig {
    fn default() -> Self {
        Self {
            file: "piflowd.log".into(),
            max_bytes: 256 * 1024,
            keep: 3,
        }
    }
}

/// The first stage's settings; the root device, its type and the init to
/// start come from the kernel command line (`root=`, `rootfstype=`, `init=`).
#[derive(Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Stage1Config {
    /// Modules needed to reach and mount the root device.
    pub modules: Vec<String>,
    /// Seconds to wait for the root device to appear.
    pub root_wait_s: u32,
}

impl Default for Stage1Config {
    fn default() -> Self {
        Self {
            modules: Vec::new(),
            root_wait_s: 10,
        }
    }
}

/// A configuration file that could not be used.
#[derive(Debug)]
pub enum ConfigError {
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Not valid TOML, or not the expected keys and types.
    Parse {
        path: PathBuf,
        line: Option<usize>,
        message: String,
    },
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Self::Parse {
                path,
                line: Some(line),
                message,
            } => write!(f, "{} line {line}: {message}", path.display()),
            Self::Parse {
                path,
                line: None,
                message,
            } => write!(f, "{}: {message}", path.display()),
        }
    }
}

impl std::error::Error for ConfigError {}

/// Parses TOML text; errors carry the 1-based line they were found on.
pub fn parse<T: serde::de::DeserializeOwned>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|error| {
        let line = error
            .span()
            .map(|span| newlines(&text.as_bytes()[..span.start.min(text.len())]) + 1);
        ConfigError::Parse {
            path: path.to_path_buf(),
            line,
            message: error.message().trim().to_string(),
        }
    })
}

fn newlines(bytes: &[u8]) -> usize {
    bytes.iter().filter(|&&b| b == b'\n').count()
}

/// Reads and parses a TOML configuration file.
pub fn load<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse(path, &text)
}

/// One `key=value` (or bare `key`) parameter of the kernel command line.
pub fn kernel_param<'a>(cmdline: &'a str, key: &str) -> Option<&'a str> {
    cmdline
        .split_whitespace()
        .find_map(|word| match word.split_once('=') {
            Some((k, v)) if k == key => Some(v),
            None if word == key => Some(""),
            _ => None,
        })
}

/// The modules the kernel command line asks for with `modules-load=A,B`
/// (or `modules_load=`, as systemd spells both; every such word counts),
/// loaded after the system configuration's: a card can load a driver it
/// ships, e.g. `uvcvideo` for a USB camera, from `cmdline.txt` without a
/// new root. Names that cannot be module names are returned as errors.
pub fn cmdline_modules(cmdline: &str) -> (Vec<String>, Vec<String>) {
    let (mut names, mut bad) = (Vec::new(), Vec::new());
    let lists = cmdline
        .split_whitespace()
        .filter_map(|word| word.split_once('='))
        .filter(|(key, _)| matches!(*key, "modules-load" | "modules_load"));
    for name in lists.flat_map(|(_, list)| list.split(',')) {
        let valid = !name.is_empty()
            && name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        match (valid, names.iter().any(|n| n == name)) {
            (true, true) => {}
            (true, false) => names.push(name.to_string()),
            (false, _) => bad.push(name.to_string()),
        }
    }
    (names, bad)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_file_parses() {
        let text = r#"
modules = ["bcm2835_wdt", "ext4"]
[boot]
device = "/dev/mmcblk0p1"
mount_point = "/boot"
fstype = "vfat"
[data]
device = "/dev/mmcblk0p3"
mount_point = "/data"
fstype = "ext4"
template = "/usr/share/piflow/data.ext4"
[watchdog]
timeout_s = 10
test_hang_file = "/boot/hang"
[log]
max_bytes = 1000
[daemon]
args = ["--link", "serial:/dev/ttyAMA0:115200"]
"#;
        let config: SystemConfig = toml::from_str(text).unwrap();
        assert_eq!(config.modules, ["bcm2835_wdt", "ext4"]);
        assert_eq!(config.watchdog.timeout_s, 10);
        assert_eq!(config.watchdog.device, Path::new("/dev/watchdog"));
        assert_eq!(
            config.watchdog.test_hang_file.as_deref(),
            Some(Path::new("/boot/hang"))
        );
        assert_eq!(config.log.max_bytes, 1000);
        assert_eq!(config.log.keep, 3);
        assert_eq!(config.data.partition.fstype, "ext4");
        assert_eq!(config.daemon.args[1], "serial:/dev/ttyAMA0:115200");
    }

    #[test]
    fn unknown_keys_are_errors_in_every_table() {
        for text in [
            "colour = 1\n",
            "[watchdog]\ntimeout = 3\n",
            "[data]\ndevice = \"/dev/x\"\nmount_point = \"/d\"\nfstype = \"ext4\"\ntemplate = \"/t\"\nsize = 3\n",
        ] {
            assert!(toml::from_str::<SystemConfig>(text).is_err(), "{text:?} accepted");
        }
    }

    #[test]
    fn empty_file_gives_defaults() {
        let config: SystemConfig = toml::from_str("").unwrap();
        assert_eq!(config, SystemConfig::default());
    }

    #[test]
    fn errors_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("system.toml");
        std::fs::write(&path, "modules = []\n\n[watchdog]\ntimeout_s = \"soon\"\n").unwrap();
        let error = load::<SystemConfig>(&path).unwrap_err().to_string();
        assert!(error.contains("system.toml line 4:"), "{error}");
        std::fs::write(&path, "# comment\nmodules = [\n").unwrap();
        let error = load::<SystemConfig>(&path).unwrap_err().to_string();
        assert!(
            error.contains("line 2") && error.contains("unclosed"),
            "{error}"
        );
        std::fs::write(&path, "colour = 1\n").unwrap();
        let error = load::<SystemConfig>(&path).unwrap_err().to_string();
        assert!(
            error.contains("line 1") && error.contains("colour"),
            "{error}"
        );
    }

    #[test]
    fn kernel_command_line_parameters() {
        let cmdline =
            "console=ttyS1,115200 root=/dev/mmcblk0p2 rootfstype=squashfs ro init=/sbin/piflowd\n";
        assert_eq!(kernel_param(cmdline, "root"), Some("/dev/mmcblk0p2"));
        assert_eq!(kernel_param(cmdline, "rootfstype"), Some("squashfs"));
        assert_eq!(kernel_param(cmdline, "init"), Some("/sbin/piflowd"));
        assert_eq!(kernel_param(cmdline, "ro"), Some(""));
        assert_eq!(kernel_param(cmdline, "rootwait"), None);
    }

    #[test]
    fn modules_asked_for_on_the_kernel_command_line() {
        let cmdline = "ro modules-load=vivid,uvcvideo init=/sbin/piflowd \
                       modules_load=vivid,,v4l2-tpg modules-load=../x,a/b vivid.n_devs=1\n";
        let (names, bad) = cmdline_modules(cmdline);
        assert_eq!(names, ["vivid", "uvcvideo", "v4l2-tpg"]);
        assert_eq!(bad, ["", "../x", "a/b"]);
        assert_eq!(cmdline_modules("root=/dev/mmcblk0p2 ro"), (vec![], vec![]));
    }
}
