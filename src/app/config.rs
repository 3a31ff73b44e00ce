//! Daemon configuration: built-in defaults < TOML config file < values set
//! over MAVLink (the store) < command-line overrides. The store holds only
//! what was set over MAVLink, so an edit of the file takes effect unless
//! the parameter was set over MAVLink since; a file value the store
//! overrides is reported at every start.
//!
//! The config file (e.g. `piflow.toml` on the boot partition):
//!
//! ```toml
//! source = "replay:/data/dataset"
//! links = ["serial:/dev/ttySC0:115200"]
//! data_dir = "/data"
//! sonar = "/dev/ttyAMA0"
//! gyro = "i2c:1:24"
//! record = "/data/rec"
//! record_limit_mib = 256
//!
//! [params]
//! BFLOW_RATE = 20
//! SYS_ID = 81
//! ```

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::app::inputs::{GyroSpec, SensorSpec};
use crate::app::record::{RecordConfig, DEFAULT_LIMIT_MIB, MAX_LIMIT_MIB, RECORD_SUBDIR};
use crate::app::source::SourceSpec;
use crate::estimation::flow::FlowKind;
use crate::link::transport::LinkUrl;
use crate::platform::files::read_bounded_text;

/// Largest config file read (a real one is a few hundred bytes).
const MAX_CONFIG_BYTES: u64 = 64 * 1024;
use crate::params::{format_value, ParamId, ParamLayer, ParamSources, Params, Store, StoreError};

/// The TOML config file, as written.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigFile {
    /// Frame source (`sim:…`, `replay:DIR` or `mmal[:…]`).
    pub source: Option<String>,
    /// Flow estimator (`cme`, `sad`, `lk`).
    pub flow: Option<String>,
    /// MAVLink links.
    pub links: Option<Vec<String>>,
    /// Directory of the persisted parameters.
    pub data_dir: Option<PathBuf>,
    /// HRLV-EZ4 serial device (overrides the frame source's range).
    pub sonar: Option<String>,
    /// L3GD20H location, `i2c:BUS[:GPIO]` (overrides the frame source's gyro).
    pub gyro: Option<String>,
    /// Recording directory (see [`crate::app::record`]); giving one
    /// starts recording at boot (REC_ENABLE 1 unless `[params]` says).
    pub record: Option<PathBuf>,
    /// Bound of the recording directory, MiB.
    pub record_limit_mib: Option<u64>,
    /// Parameter values by name.
    pub params: Option<toml::Table>,
}

/// A config file that cannot be used.
#[derive(Debug)]
pub struct ConfigError(pub String);

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ConfigError {}

impl ConfigFile {
    /// Reads and parses `path`; errors name the file (its last component,
    /// to keep STATUSTEXT short) and the line.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| path.display().to_string());
        let text = read_bounded_text(path, MAX_CONFIG_BYTES)
            .map_err(|e| ConfigError(format!("{name}: {e}")))?;
        Self::parse(&text).map_err(|e| ConfigError(format!("{name}: {e}")))
    }

    /// Parses TOML text.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| {
            let line = e
                .span()
                .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
            let msg = e.message().to_string();
            ConfigError(match line {
                Some(l) => format!("line {l}: {msg}"),
                None => msg,
            })
        })
    }
}

/// What the command line says (each field overrides the config file).
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// `--source`.
    pub source: Option<String>,
    /// `--flow`.
    pub flow: Option<String>,
    /// `--link` (replaces the file's links when not empty).
    pub links: Vec<String>,
    /// `--data-dir`.
    pub data_dir: Option<PathBuf>,
    /// `--duration`.
    pub duration: Option<Duration>,
    /// `--set NAME=VALUE`.
    pub params: Vec<String>,
    /// `--sonar`.
    pub sonar: Option<String>,
    /// `--gyro`.
    pub gyro: Option<String>,
    /// `--record`.
    pub record: Option<PathBuf>,
    /// `--record-limit` (MiB).
    pub record_limit_mib: Option<u64>,
}

/// Everything the daemon needs to run.
#[derive(Clone, Debug)]
pub struct DaemonConfig {
    /// Frame source; `None` runs without camera (HEARTBEAT, parameters).
    pub source: Option<SourceSpec>,
    /// The flow estimator reading the source's frames.
    pub flow: FlowKind,
    /// MAVLink links.
    pub links: Vec<LinkUrl>,
    /// Where parameters persist; `None` keeps them in memory only.
    pub data_dir: Option<PathBuf>,
    /// Stop after this long (tests).
    pub duration: Option<Duration>,
    /// Where the parameter values come from.
    pub sources: ParamSources,
    /// Real sensors replacing the frame source's gyro and range.
    pub sensors: SensorSpec,
    /// Where REC_ENABLE records to; `None`: no directory (no `--record`,
    /// `record` or data directory), REC_ENABLE is refused.
    pub record: Option<RecordConfig>,
}

impl DaemonConfig {
    /// The value of every parameter.
    pub fn params(&self) -> Params {
        self.sources.resolve()
    }
}

/// The text of a `[params]` value: a number, or `true`/`false` for a 0/1
/// switch; any other type is an error naming the parameter.
fn toml_number(name: &str, value: &toml::Value) -> Result<String, String> {
    let switch = crate::params::lookup(name)
        .and_then(|i| crate::params::TABLE.get(i))
        .is_some_and(|d| d.kind == crate::params::ParamKind::Int && d.min == 0.0 && d.max == 1.0);
    match value {
        toml::Value::Integer(i) => Ok(i.to_string()),
        toml::Value::Float(f) => Ok(f.to_string()),
        toml::Value::Boolean(b) if switch => Ok(u8::from(*b).to_string()),
        other => Err(format!(
            "{name}: expected a number{}, got a {}",
            if switch { " or true/false" } else { "" },
            other.type_str()
        )),
    }
}

/// The resolved configuration and the problems met on the way (each is
/// reported; none stops the daemon).
pub fn resolve(file: Option<&ConfigFile>, cli: &Overrides) -> (DaemonConfig, Vec<String>) {
    let mut warnings = Vec::new();
    let empty = ConfigFile::default();
    let file = file.unwrap_or(&empty);
    let mut sources = ParamSources {
        file: file_params(file, &mut warnings),
        ..ParamSources::default()
    };
    // A recording directory given means "record from the start".
    let start_recording = |layer: &mut ParamLayer| {
        let index = ParamId::RecEnable as usize;
        if layer.get(index).is_none() {
            // Valid: REC_ENABLE takes 0 and 1.
            let _ = layer.set(index, 1.0);
        }
    };
    if file.record.is_some() {
        start_recording(&mut sources.file);
    }
    let data_dir = cli.data_dir.clone().or_else(|| file.data_dir.clone());
    if let Some(dir) = &data_dir {
        sources.stored = load_persisted(&Store::new(dir), &mut warnings);
    }
    if let Err(e) = sources.cli.apply_overrides(&cli.params) {
        warnings.push(format!("command line: {e}"));
    }
    if cli.record.is_some() {
        start_recording(&mut sources.cli);
    }
    for (def, file_value, stored) in sources.shadowed() {
        warnings.push(format!(
            "config file: {} = {} not used: {} was set over MAVLink",
            def.name,
            format_value(def, file_value),
            format_value(def, stored)
        ));
    }
    let source = match cli.source.as_ref().or(file.source.as_ref()) {
        Some(s) => match s.parse::<SourceSpec>() {
            Ok(spec) => Some(spec),
            Err(e) => {
                warnings.push(format!("source: {e}"));
                None
            }
        },
        None => None,
    };
    let flow = match cli.flow.as_ref().or(file.flow.as_ref()) {
        Some(s) => s.parse::<FlowKind>().unwrap_or_else(|e| {
            warnings.push(format!("flow {s:?}: {e}; using cme"));
            FlowKind::Cme
        }),
        None => FlowKind::Cme,
    };
    let link_texts = if cli.links.is_empty() {
        file.links.clone().unwrap_or_default()
    } else {
        cli.links.clone()
    };
    let mut links = Vec::new();
    for text in &link_texts {
        match text.parse::<LinkUrl>() {
            Ok(url) => links.push(url),
            Err(e) => warnings.push(e.to_string()),
        }
    }
    let gyro = match cli.gyro.as_ref().or(file.gyro.as_ref()) {
        Some(text) => match GyroSpec::parse(text) {
            Ok(spec) => Some(spec),
            Err(e) => {
                warnings.push(e);
                None
            }
        },
        None => None,
    };
    let sensors = SensorSpec {
        gyro,
        sonar: cli.sonar.clone().or_else(|| file.sonar.clone()),
    };
    let record = record_config(file, cli, data_dir_of(&data_dir), &mut warnings);
    let config = DaemonConfig {
        source,
        flow,
        links,
        data_dir,
        duration: cli.duration,
        sources,
        sensors,
        record,
    };
    (config, warnings)
}

/// The default recording directory inside the data directory.
fn data_dir_of(data_dir: &Option<PathBuf>) -> Option<PathBuf> {
    data_dir.as_ref().map(|d| d.join(RECORD_SUBDIR))
}

/// The recording directory (`--record`, the file's `record`, else
/// `default_dir`) and its bound; `None` when there is no directory. A
/// bound out of range is a warning and records nothing.
fn record_config(
    file: &ConfigFile,
    cli: &Overrides,
    default_dir: Option<PathBuf>,
    warnings: &mut Vec<String>,
) -> Option<RecordConfig> {
    let dir = cli
        .record
        .clone()
        .or_else(|| file.record.clone())
        .or(default_dir)?;
    let limit_mib = cli
        .record_limit_mib
        .or(file.record_limit_mib)
        .unwrap_or(DEFAULT_LIMIT_MIB);
    if limit_mib == 0 || limit_mib > MAX_LIMIT_MIB {
        warnings.push(format!(
            "record: limit {limit_mib} MiB out of 1..={MAX_LIMIT_MIB}: not recording"
        ));
        return None;
    }
    Some(RecordConfig {
        dir,
        limit_bytes: limit_mib << 20,
    })
}

/// The config file's `[params]`; each bad entry is a warning.
fn file_params(file: &ConfigFile, warnings: &mut Vec<String>) -> ParamLayer {
    let mut layer = ParamLayer::default();
    for (name, value) in file.params.iter().flatten() {
        let set = toml_number(name, value)
            .and_then(|text| layer.set_text(name, &text).map_err(|e| e.to_string()));
        if let Err(e) = set {
            warnings.push(format!("config file: {e}"));
        }
    }
    layer
}

/// The values set over MAVLink, from the store; a damaged store is moved
/// aside and none are used.
fn load_persisted(store: &Store, warnings: &mut Vec<String>) -> ParamLayer {
    match store.load() {
        Ok(Some((stored, notes))) => {
            warnings.extend(notes);
            return stored;
        }
        Ok(None) => {}
        Err(e @ (StoreError::Corrupt(_) | StoreError::UnknownVersion(_))) => {
            let path = store.path();
            let aside = path.with_extension("txt.bad");
            let moved = std::fs::rename(&path, &aside).is_ok();
            warnings.push(format!(
                "{e}; using defaults{}",
                if moved {
                    format!(" (damaged file kept as {})", aside.display())
                } else {
                    String::new()
                }
            ));
        }
        Err(e) => warnings.push(format!("{e}; using defaults")),
    }
    ParamLayer::default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_directory_starts_recording_and_the_data_dir_gives_one() {
        let rec_enable = |c: &DaemonConfig| c.params().int(ParamId::RecEnable);
        let data = Overrides {
            data_dir: Some("/data".into()),
            ..Overrides::default()
        };
        let (config, _) = resolve(None, &data);
        assert_eq!(
            rec_enable(&config),
            0,
            "a data directory alone records nothing"
        );
        assert_eq!(config.record.unwrap().dir, Path::new("/data/rec"));
        let (config, _) = resolve(None, &Overrides::default());
        assert!(config.record.is_none(), "nowhere to record");

        let file = ConfigFile::parse("record = \"/data/flights\"\n").unwrap();
        let (config, _) = resolve(Some(&file), &data);
        assert_eq!(rec_enable(&config), 1);
        assert_eq!(
            config.sources.file.get(ParamId::RecEnable as usize),
            Some(1.0)
        );
        assert_eq!(config.record.unwrap().dir, Path::new("/data/flights"));
        let off = ConfigFile::parse("record = \"/r\"\n[params]\nREC_ENABLE = 0\n").unwrap();
        assert_eq!(
            rec_enable(&resolve(Some(&off), &data).0),
            0,
            "[params] decides"
        );

        let cli = Overrides {
            record: Some("/tmp/r".into()),
            ..Overrides::default()
        };
        let (config, _) = resolve(Some(&off), &cli);
        assert_eq!(
            config.sources.cli.get(ParamId::RecEnable as usize),
            Some(1.0)
        );
        assert_eq!(config.record.unwrap().dir, Path::new("/tmp/r"));
        let cli_off = Overrides {
            params: vec!["REC_ENABLE=0".into()],
            ..cli
        };
        assert_eq!(rec_enable(&resolve(None, &cli_off).0), 0, "--set decides");
    }

    #[test]
    fn precedence_defaults_file_store_cli() {
        let dir = tempfile::tempdir().unwrap();
        let file = ConfigFile::parse(
            "links = [\"udpout:127.0.0.1:14550\"]\n[params]\nBFLOW_RATE = 10\nSYS_ID = 5\nCAM_FPS = 40\n",
        )
        .unwrap();
        // Set over MAVLink: SYS_ID and CAM_FPS; BFLOW_RATE never was.
        let mut stored = ParamLayer::default();
        stored.set_text("SYS_ID", "6").unwrap();
        stored.set_text("CAM_FPS", "50").unwrap();
        Store::new(dir.path()).save(&stored).unwrap();
        let cli = Overrides {
            data_dir: Some(dir.path().to_path_buf()),
            params: vec!["CAM_FPS=60".into()],
            ..Overrides::default()
        };
        let (config, warnings) = resolve(Some(&file), &cli);
        let params = config.params();
        assert_eq!(params.f32(ParamId::BflowRate), 10.0, "the file's value");
        assert_eq!(params.int(ParamId::SysId), 6, "set over MAVLink");
        assert_eq!(params.int(ParamId::CamFps), 60, "command line");
        assert_eq!(config.links.len(), 1);
        // Each file value the store overrides is reported.
        assert_eq!(
            warnings,
            [
                "config file: SYS_ID = 5 not used: 6 was set over MAVLink",
                "config file: CAM_FPS = 40 not used: 50 was set over MAVLink"
            ]
        );

        // An edit of the file takes effect for what was not set over MAVLink.
        let edited = ConfigFile::parse("[params]\nBFLOW_RATE = 15\n").unwrap();
        let (config, _) = resolve(Some(&edited), &cli);
        assert_eq!(config.params().f32(ParamId::BflowRate), 15.0);

        let (config, warnings) = resolve(Some(&file), &Overrides::default());
        assert!(warnings.is_empty(), "{warnings:?}");
        assert_eq!(config.params().f32(ParamId::BflowRate), 10.0);
        assert_eq!(config.params().int(ParamId::SysId), 5);
    }

    #[test]
    fn params_of_the_wrong_type_are_errors() {
        let file = ConfigFile::parse(
            "[params]\nBFLOW_RATE = true\nSYS_ID = \"5\"\nGYRO_ENABLE = false\nSONAR_ENABLE = 1\n",
        )
        .unwrap();
        let (config, warnings) = resolve(Some(&file), &Overrides::default());
        assert_eq!(
            config.params().f32(ParamId::BflowRate),
            20.0,
            "default kept"
        );
        assert_eq!(config.params().int(ParamId::SysId), 81, "default kept");
        assert_eq!(
            config.params().int(ParamId::GyroEnable),
            0,
            "a switch takes false"
        );
        assert_eq!(config.params().int(ParamId::SonarEnable), 1);
        assert_eq!(warnings.len(), 2, "{warnings:?}");
        assert!(
            warnings[0].contains("BFLOW_RATE: expected a number, got a boolean"),
            "{warnings:?}"
        );
        assert!(
            warnings[1].contains("SYS_ID: expected a number, got a string"),
            "{warnings:?}"
        );
    }

    #[test]
    fn bad_inputs_are_reported_not_fatal() {
        let err = ConfigFile::parse("links = [\n[params\n").unwrap_err();
        assert!(err.0.contains("line"), "{err}");
        assert!(ConfigFile::parse("colour = 3").is_err());
        let file = ConfigFile::parse(
            "source = \"cam\"\nlinks = [\"tcp:x\"]\n[params]\nNOPE = 1\nSYS_ID = 999\n",
        )
        .unwrap();
        let (config, warnings) = resolve(Some(&file), &Overrides::default());
        assert_eq!(warnings.len(), 4, "{warnings:?}");
        assert!(config.source.is_none() && config.links.is_empty());
        assert_eq!(config.params(), Params::default());
    }

    #[test]
    fn corrupt_store_is_replaced_by_defaults() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join(crate::params::STORE_FILE),
            "garbage\x00\x01",
        )
        .unwrap();
        let cli = Overrides {
            data_dir: Some(dir.path().to_path_buf()),
            ..Overrides::default()
        };
        let (config, warnings) = resolve(None, &cli);
        assert_eq!(config.params(), Params::default());
        assert_eq!(warnings.len(), 1);
        assert!(dir.path().join("params.txt.bad").exists());
    }

    #[test]
    fn flow_comes_from_the_command_line_then_the_file_and_a_bad_one_is_reported() {
        let file = ConfigFile::parse("flow = \"sad\"\n").unwrap();
        let (config, warnings) = resolve(Some(&file), &Overrides::default());
        assert_eq!((config.flow, warnings.len()), (FlowKind::Sad, 0));
        let cli = Overrides {
            flow: Some("lk".into()),
            ..Overrides::default()
        };
        assert_eq!(resolve(Some(&file), &cli).0.flow, FlowKind::Lk);
        assert_eq!(resolve(None, &Overrides::default()).0.flow, FlowKind::Cme);
        let bad = Overrides {
            flow: Some("optical".into()),
            ..Overrides::default()
        };
        let (config, warnings) = resolve(None, &bad);
        assert_eq!(config.flow, FlowKind::Cme);
        assert!(warnings[0].contains("optical"), "{warnings:?}");
    }
}
