//! The parameter table, validation and persistence.
//!
//! Every setting of the sensor is a parameter with a fixed name, type, range,
//! default and index: the MAVLink parameter service serves
//! exactly this table in this order, `piflow param describe` prints it and
//! `docs/parameters.md` is generated from it. PX4Flow's names are kept where
//! the meaning is the same.
//!
//! A value comes from one of four sources, each above the one before: the
//! built-in default, the config file, the store (values set over MAVLink)
//! and the command line ([`ParamSources`]). The store keeps only what was
//! set over MAVLink ([`ParamLayer`]), so a value the config file gives
//! applies unless that parameter was set over MAVLink.
//!
//! The store is a small versioned text file (magic line, one `NAME VALUE`
//! line per stored parameter, CRC-32 trailer) written atomically:
//! temporary file, fsync, rename, fsync of the directory.

use std::fmt;
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use crate::platform::files::read_bounded;

/// Largest store read: one line per parameter is about 2 KiB.
const MAX_STORE_BYTES: u64 = 64 * 1024;

/// Numeric type of a parameter (MAV_PARAM_TYPE_INT32 or _REAL32 on the wire).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    /// Signed 32-bit integer (also used for booleans and enumerations).
    Int,
    /// 32-bit IEEE float.
    Real,
}

/// When a change takes effect.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Apply {
    /// Immediately, while running.
    Live,
    /// At the next start of the daemon.
    Restart,
}

/// The static description of one parameter.
#[derive(Clone, Copy, Debug)]
pub struct ParamDef {
    /// MAVLink name (at most 16 characters).
    pub name: &'static str,
    /// Integer or float.
    pub kind: ParamKind,
    /// Smallest accepted value.
    pub min: f64,
    /// Largest accepted value.
    pub max: f64,
    /// If not empty, the only accepted values.
    pub allowed: &'static [f64],
    /// Value when nothing else is configured.
    pub default: f64,
    /// Unit shown in the documentation ("" if none).
    pub unit: &'static str,
    /// Read-only parameters report a fact and reject every set.
    pub read_only: bool,
    /// When a change takes effect.
    pub apply: Apply,
    /// One-line description.
    pub description: &'static str,
}

macro_rules! param_table {
    ($( $id:ident = $name:literal, $kind:ident, [$min:expr, $max:expr], [$($allowed:expr),*],
        $default:expr, $unit:literal, $access:ident, $apply:ident, $desc:literal; )*) => {
        /// Identifies a parameter; the discriminant is its MAVLink index.
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        #[repr(usize)]
        pub enum ParamId { $( #[doc = $desc] $id, )* }

        /// The parameter table in MAVLink index order.
        pub const TABLE: &[ParamDef] = &[ $( ParamDef {
            name: $name,
            kind: ParamKind::$kind,
            min: $min as f64,
            max: $max as f64,
            allowed: &[$($allowed as f64),*],
            default: $default as f64,
            unit: $unit,
            read_only: param_table!(@ro $access),
            apply: Apply::$apply,
            description: $desc,
        }, )* ];
    };
    (@ro RO) => { true };
    (@ro RW) => { false };
}

param_table! {
    SysId = "SYS_ID", Int, [1, 255], [], 81, "", RW, Live, "MAVLink system id of this sensor";
    SysCompId = "SYS_COMP_ID", Int, [1, 255], [], 50, "", RW, Live, "MAVLink component id of this sensor";
    SysSensorId = "SYS_SENSOR_ID", Int, [0, 255], [], 77, "", RW, Live, "sensor_id field of the flow and distance messages";
    SysSwVer = "SYS_SW_VER", Int, [0, 999_999], [], SW_VERSION, "", RO, Live, "software version (major*10000 + minor*100 + patch)";
    BflowRate = "BFLOW_RATE", Real, [1, 100], [], 20, "Hz", RW, Live, "rate of OPTICAL_FLOW_RAD / OPTICAL_FLOW / DISTANCE_SENSOR";
    BflowMaxPix = "BFLOW_MAX_PIX", Int, [0, 1000], [], 64, "px", RO, Live, "largest displacement the flow source can measure per frame";
    BflowVThld = "BFLOW_V_THLD", Int, [0, 65535], [], 6000, "", RW, Restart, "block SAD above which a motion vector is discarded";
    BflowGyroCom = "BFLOW_GYRO_COM", Int, [0, 1], [], 1, "", RW, Restart, "derotate the flow with the gyro before the similarity fit (0 off, 1 on)";
    FlowSource = "FLOW_SOURCE", Int, [0, 3], [], 0, "", RO, Restart, "flow source in use: 0 VideoCore CME (the only one this build has)";
    FlowMinQual = "FLOW_MIN_QUAL", Int, [0, 255], [], 1, "", RW, Live, "frames below this quality are left out of the integrated flow";
    ImageWidth = "IMAGE_WIDTH", Int, [64, 1920], [], 480, "px", RW, Restart, "camera frame width (recorded datasets keep their own)";
    ImageHeight = "IMAGE_HEIGHT", Int, [64, 1088], [], 480, "px", RW, Restart, "camera frame height (recorded datasets keep their own)";
    CamFps = "CAM_FPS", Int, [1, 120], [], 30, "Hz", RW, Restart, "camera frame rate (recorded datasets keep their own)";
    CamFx = "CAM_FX", Real, [1, 10000], [], 531.97, "px", RW, Restart, "focal length along x";
    CamFy = "CAM_FY", Real, [1, 10000], [], 531.90, "px", RW, Restart, "focal length along y";
    CamCx = "CAM_CX", Real, [0, 2000], [], 239.5, "px", RW, Restart, "principal point x";
    CamCy = "CAM_CY", Real, [0, 2000], [], 239.5, "px", RW, Restart, "principal point y";
    CamK1 = "CAM_K1", Real, [-10, 10], [], 0, "", RW, Restart, "radial distortion k1 (OpenCV model)";
    CamK2 = "CAM_K2", Real, [-10, 10], [], 0, "", RW, Restart, "radial distortion k2";
    CamP1 = "CAM_P1", Real, [-1, 1], [], 0, "", RW, Restart, "tangential distortion p1";
    CamP2 = "CAM_P2", Real, [-1, 1], [], 0, "", RW, Restart, "tangential distortion p2";
    CamK3 = "CAM_K3", Real, [-10, 10], [], 0, "", RW, Restart, "radial distortion k3";
    RansacConf = "RANSAC_CONF", Real, [0.5, 0.99999], [], 0.99, "", RW, Restart, "RANSAC confidence P for the adaptive iteration count";
    RansacMaxIt = "RANSAC_MAX_IT", Int, [1, 10000], [], 200, "", RW, Restart, "cap on RANSAC iterations per frame";
    RansacThr = "RANSAC_THR", Real, [0.1, 50], [], 2.0, "px", RW, Restart, "inlier distance threshold of the similarity fit";
    RansacSeed = "RANSAC_SEED", Int, [0, 16_777_215], [], 1, "", RW, Restart, "seed of the RANSAC sampler (deterministic runs)";
    GyroEnable = "GYRO_ENABLE", Int, [0, 1], [], 1, "", RW, Restart, "use the gyroscope (0: flow only, gyro integrals sent as NaN)";
    GyroSensDps = "GYRO_SENS_DPS", Int, [245, 2000], [245, 500, 2000], 500, "deg/s", RW, Restart, "L3GD20H full scale";
    GyroOdr = "GYRO_ODR", Int, [100, 800], [100, 200, 400, 800], 800, "Hz", RW, Restart, "L3GD20H output data rate";
    GyroI2cAddr = "GYRO_I2C_ADDR", Int, [106, 107], [106, 107], 107, "", RW, Restart, "L3GD20H I2C address (107 = 0x6B, 106 = 0x6A with SA0 low)";
    GyroBiasX = "GYRO_BIAS_X", Real, [-1, 1], [], 0, "rad/s", RW, Restart, "calibrated gyro bias about x, subtracted from every sample";
    GyroBiasY = "GYRO_BIAS_Y", Real, [-1, 1], [], 0, "rad/s", RW, Restart, "calibrated gyro bias about y";
    GyroBiasZ = "GYRO_BIAS_Z", Real, [-1, 1], [], 0, "rad/s", RW, Restart, "calibrated gyro bias about z";
    SonarEnable = "SONAR_ENABLE", Int, [0, 1], [], 1, "", RW, Restart, "use the HRLV-EZ4 rangefinder";
    SonarFiltered = "SONAR_FILTERED", Int, [0, 1], [], 1, "", RW, Restart, "send the filtered range (median of 3 + alpha-beta) instead of the raw one";
    SonarKalL1 = "SONAR_KAL_L1", Real, [0, 1], [], 0.8461, "", RW, Restart, "alpha-beta filter position gain";
    SonarKalL2 = "SONAR_KAL_L2", Real, [0, 100], [], 6.2034, "", RW, Restart, "alpha-beta filter velocity gain";
    SonarTimeout = "SONAR_TIMEOUT", Int, [50, 10000], [], 500, "ms", RW, Restart, "age after which the distance is reported unknown (-1)";
    SonarMin = "SONAR_MIN", Real, [0, 2], [], 0.3, "m", RW, Restart, "shortest valid range reading (the HRLV-EZ4 reads 0.3 m for anything closer)";
    SonarMax = "SONAR_MAX", Real, [0.5, 10], [], 5.0, "m", RW, Restart, "readings at or beyond this are no target (the HRLV-EZ4 reads 5 m)";
    SonarBaud = "SONAR_BAUD", Int, [1200, 115200], [1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200], 9600, "Bd", RW, Restart, "sonar serial speed";
    ThrCamPrio = "THR_CAM_PRIO", Int, [0, 99], [], 50, "", RW, Restart, "SCHED_FIFO priority of the camera/pipeline thread (0: normal)";
    ThrCamCore = "THR_CAM_CORE", Int, [-1, 63], [], 2, "", RW, Restart, "CPU core of the camera/pipeline thread (-1: any)";
    ThrGyroPrio = "THR_GYRO_PRIO", Int, [0, 99], [], 60, "", RW, Restart, "SCHED_FIFO priority of the gyro thread";
    ThrGyroCore = "THR_GYRO_CORE", Int, [-1, 63], [], 3, "", RW, Restart, "CPU core of the gyro thread";
    ThrSonarPrio = "THR_SONAR_PRIO", Int, [0, 99], [], 40, "", RW, Restart, "SCHED_FIFO priority of the sonar thread";
    ThrLinkPrio = "THR_LINK_PRIO", Int, [0, 99], [], 30, "", RW, Restart, "SCHED_FIFO priority of the MAVLink threads";
    ThrLinkCore = "THR_LINK_CORE", Int, [-1, 63], [], 1, "", RW, Restart, "CPU core of the MAVLink threads";
    LinkMsgMask = "LINK_MSG_MASK", Int, [-1, 7], [], -1, "", RW, Live, "messages sent: 1 OPTICAL_FLOW_RAD, 2 OPTICAL_FLOW, 4 DISTANCE_SENSOR; -1 what the autopilot reads (PX4 1+4, ArduPilot 2+4, unknown all)";
    LinkAutopilot = "LINK_AUTOPILOT", Int, [0, 3], [], 0, "", RW, Live, "the autopilot: 0 detect from its HEARTBEAT, 1 PX4, 2 ArduPilot, 3 other (OPTICAL_FLOW flow_x/y in deci-pixels as the spec says)";
    LinkStatPer = "LINK_STAT_PER", Int, [0, 3600], [], 5, "s", RW, Live, "period of the link statistics (NAMED_VALUE_INT), 0 off";
    LinkBaud = "LINK_BAUD", Int, [9600, 3_000_000], [], 115200, "Bd", RW, Restart, "speed of serial links given without a speed";
    RecEnable = "REC_ENABLE", Int, [0, 1], [], 0, "", RW, Live, "record the sensors (the --record directory, else DATA_DIR/rec): 1 starts a new recording, 0 closes it";
}

/// SYS_SW_VER encoding of this build's crate version.
const SW_VERSION: u32 = parse_version(env!("CARGO_PKG_VERSION"));

/// `major*10000 + minor*100 + patch` of a `X.Y.Z` version string.
const fn parse_version(v: &str) -> u32 {
    let bytes = v.as_bytes();
    let mut parts = [0u32; 3];
    let mut part = 0;
    let mut i = 0;
    while i < bytes.len() && part < 3 {
        let b = bytes[i];
        if b == b'.' {
            part += 1;
        } else if b.is_ascii_digit() {
            parts[part] = parts[part] * 10 + (b - b'0') as u32;
        } else {
            break;
        }
        i += 1;
    }
    parts[0] * 10000 + parts[1] * 100 + parts[2]
}

/// Number of parameters.
pub const COUNT: usize = TABLE.len();

impl ParamId {
    /// The table entry of this parameter.
    pub fn def(self) -> &'static ParamDef {
        &TABLE[self as usize]
    }
}

/// Why a value was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum ParamError {
    /// No parameter has this name.
    Unknown(String),
    /// The index is outside the table.
    BadIndex(i64),
    /// The parameter is read-only.
    ReadOnly(&'static str),
    /// The value is NaN or infinite.
    NotFinite(&'static str),
    /// An integer parameter was given a fractional value.
    NotInteger(&'static str, f64),
    /// The value lies outside `[min, max]` or is not one of the allowed values.
    OutOfRange {
        /// Parameter name.
        name: &'static str,
        /// Refused value.
        value: f64,
    },
    /// The MAVLink type of the request does not match the parameter.
    WrongType {
        /// Parameter name.
        name: &'static str,
        /// The parameter's own type.
        expected: ParamKind,
    },
    /// A value given as text could not be parsed.
    Parse(String),
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Unknown(n) => write!(f, "unknown parameter {n}"),
            Self::BadIndex(i) => write!(f, "no parameter with index {i}"),
            Self::ReadOnly(n) => write!(f, "{n} is read-only"),
            Self::NotFinite(n) => write!(f, "{n}: value not finite"),
            Self::NotInteger(n, v) => write!(f, "{n}: {v} is not an integer"),
            Self::OutOfRange { name, value } => {
                let def = lookup(name).map(|i| &TABLE[i]);
                match def {
                    Some(d) if !d.allowed.is_empty() => {
                        write!(f, "{name}: {value} not one of {:?}", d.allowed)
                    }
                    Some(d) => write!(f, "{name}: {value} outside {}..{}", d.min, d.max),
                    None => write!(f, "{name}: {value} out of range"),
                }
            }
            Self::WrongType { name, expected } => {
                let t = match expected {
                    ParamKind::Int => "INT32",
                    ParamKind::Real => "REAL32",
                };
                write!(f, "{name}: wrong type, expects {t}")
            }
            Self::Parse(s) => write!(f, "{s}"),
        }
    }
}

impl std::error::Error for ParamError {}

/// Index of the parameter called `name`.
pub fn lookup(name: &str) -> Option<usize> {
    TABLE.iter().position(|d| d.name == name)
}

/// Checks `value` against the definition without changing anything.
pub fn validate(def: &'static ParamDef, value: f64) -> Result<f64, ParamError> {
    if !value.is_finite() {
        return Err(ParamError::NotFinite(def.name));
    }
    if def.kind == ParamKind::Int && value.fract() != 0.0 {
        return Err(ParamError::NotInteger(def.name, value));
    }
    let in_range = value >= def.min && value <= def.max;
    let allowed = def.allowed.is_empty() || def.allowed.contains(&value);
    if !in_range || !allowed {
        return Err(ParamError::OutOfRange {
            name: def.name,
            value,
        });
    }
    Ok(match def.kind {
        ParamKind::Int => value,
        ParamKind::Real => value as f32 as f64,
    })
}

/// The current value of every parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    values: [f64; COUNT],
}

impl Default for Params {
    fn default() -> Self {
        let mut values = [0.0; COUNT];
        for (v, d) in values.iter_mut().zip(TABLE) {
            *v = match d.kind {
                ParamKind::Int => d.default,
                ParamKind::Real => d.default as f32 as f64,
            };
        }
        Self { values }
    }
}

impl Params {
    /// Value by index (panics never: `idx` is checked).
    pub fn value(&self, idx: usize) -> Option<f64> {
        self.values.get(idx).copied()
    }

    /// Value of a parameter.
    pub fn get(&self, id: ParamId) -> f64 {
        self.values[id as usize]
    }

    /// Value of a parameter as `f32`.
    pub fn f32(&self, id: ParamId) -> f32 {
        self.get(id) as f32
    }

    /// Value of an integer parameter.
    pub fn int(&self, id: ParamId) -> i64 {
        self.get(id) as i64
    }

    /// Sets a value from outside (MAVLink, config file, command line):
    /// refuses read-only parameters and invalid values.
    pub fn set(&mut self, idx: usize, value: f64) -> Result<(), ParamError> {
        let def = TABLE.get(idx).ok_or(ParamError::BadIndex(idx as i64))?;
        if def.read_only {
            return Err(ParamError::ReadOnly(def.name));
        }
        self.values[idx] = validate(def, value)?;
        Ok(())
    }

    /// Sets a parameter by name from text (`"81"`, `"0.5"`).
    pub fn set_text(&mut self, name: &str, text: &str) -> Result<(), ParamError> {
        let (idx, value) = parse_named(name, text)?;
        self.set(idx, value)
    }
}

/// The index and value `NAME` and its text (`"81"`, `"0.5"`) stand for.
fn parse_named(name: &str, text: &str) -> Result<(usize, f64), ParamError> {
    let idx = lookup(name).ok_or_else(|| ParamError::Unknown(name.to_string()))?;
    let value: f64 = text
        .trim()
        .parse()
        .map_err(|_| ParamError::Parse(format!("{name}: cannot parse {text:?} as a number")))?;
    Ok((idx, value))
}

/// Values for some of the writable parameters, each valid: what one source
/// (the config file, the store, the command line) says.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamLayer {
    values: [Option<f64>; COUNT],
}

impl Default for ParamLayer {
    fn default() -> Self {
        Self {
            values: [None; COUNT],
        }
    }
}

impl ParamLayer {
    /// Every writable value of `params`.
    pub fn every_value_of(params: &Params) -> Self {
        let mut layer = Self::default();
        for (i, def) in TABLE.iter().enumerate() {
            if !def.read_only {
                layer.values[i] = params.value(i);
            }
        }
        layer
    }

    /// The value this layer gives the parameter at `idx`, if any.
    pub fn get(&self, idx: usize) -> Option<f64> {
        self.values.get(idx).copied().flatten()
    }

    /// Gives the parameter at `idx` the value `value`: refuses read-only
    /// parameters and invalid values, like [`Params::set`].
    pub fn set(&mut self, idx: usize, value: f64) -> Result<(), ParamError> {
        let def = TABLE.get(idx).ok_or(ParamError::BadIndex(idx as i64))?;
        if def.read_only {
            return Err(ParamError::ReadOnly(def.name));
        }
        self.values[idx] = Some(validate(def, value)?);
        Ok(())
    }

    /// Sets a parameter by name from text (`"81"`, `"0.5"`).
    pub fn set_text(&mut self, name: &str, text: &str) -> Result<(), ParamError> {
        let (idx, value) = parse_named(name, text)?;
        self.set(idx, value)
    }

    /// Applies `NAME=VALUE` pairs (command line) in order.
    pub fn apply_overrides(&mut self, pairs: &[String]) -> Result<(), ParamError> {
        for pair in pairs {
            let (name, value) = pair
                .split_once('=')
                .ok_or_else(|| ParamError::Parse(format!("expected NAME=VALUE, got {pair:?}")))?;
            self.set_text(name.trim(), value)?;
        }
        Ok(())
    }

    /// The (index, value) pairs of the layer, in index order.
    pub fn entries(&self) -> impl Iterator<Item = (usize, f64)> + '_ {
        self.values
            .iter()
            .enumerate()
            .filter_map(|(i, v)| v.map(|v| (i, v)))
    }

    /// True when the layer gives no value.
    pub fn is_empty(&self) -> bool {
        self.values.iter().all(Option::is_none)
    }

    /// Writes the layer's values into `params`.
    pub fn apply_to(&self, params: &mut Params) {
        for (i, v) in self.entries() {
            // Valid and writable by construction.
            params.values[i] = v;
        }
    }

    /// The persisted text form (see the module documentation).
    pub fn to_store_text(&self) -> String {
        let mut body = format!("{STORE_MAGIC} {STORE_VERSION}\n");
        for (i, v) in self.entries() {
            let d = &TABLE[i];
            body.push_str(&format!("{} {}\n", d.name, format_value(d, v)));
        }
        let crc = crc32(body.as_bytes());
        body.push_str(&format!("crc32 {crc:08x}\n"));
        body
    }

    /// Parses the persisted text form. Unknown names and invalid values are
    /// skipped and listed in the returned warnings; a bad magic, version or
    /// checksum rejects the whole store. A store of version 1 held every
    /// writable value, whoever had set it: its values equal to the
    /// built-in default are taken as never set.
    pub fn from_store_text(text: &str) -> Result<(Self, Vec<String>), StoreError> {
        let (version, lines) = checked_body(text)?;
        let mut layer = Self::default();
        let mut warnings = Vec::new();
        for line in lines {
            let Some((name, value)) = line.split_once(' ') else {
                warnings.push(format!("skipped malformed line {line:?}"));
                continue;
            };
            match parse_named(name, value).and_then(|(i, v)| layer.set(i, v).map(|()| i)) {
                Ok(i) if version == LEGACY_STORE_VERSION && layer.get(i) == default_of(i) => {
                    layer.values[i] = None;
                }
                Ok(_) => {}
                Err(e) => warnings.push(format!("skipped stored value: {e}")),
            }
        }
        Ok((layer, warnings))
    }
}

/// The built-in default of the parameter at `idx`.
fn default_of(idx: usize) -> Option<f64> {
    Params::default().value(idx)
}

/// The version and the value lines of a store whose header and checksum
/// are right.
fn checked_body(text: &str) -> Result<(u32, std::str::Lines<'_>), StoreError> {
    let body_end = text
        .trim_end_matches('\n')
        .rfind('\n')
        .map(|i| i + 1)
        .ok_or(StoreError::Corrupt("no checksum line".into()))?;
    let (body, trailer) = text.split_at(body_end);
    let mut lines = body.lines();
    let header = lines.next().unwrap_or("");
    let (magic, version) = header
        .split_once(' ')
        .ok_or_else(|| StoreError::Corrupt(format!("bad header {header:?}")))?;
    if magic != STORE_MAGIC {
        return Err(StoreError::Corrupt(format!("bad magic {magic:?}")));
    }
    let version: u32 = version
        .trim()
        .parse()
        .map_err(|_| StoreError::Corrupt(format!("bad version {version:?}")))?;
    if version != STORE_VERSION && version != LEGACY_STORE_VERSION {
        return Err(StoreError::UnknownVersion(version));
    }
    // Exactly as written: a checksum line that reads the same after a
    // change (letter case, trailing white space) is a change all the same.
    let crc = crc32(body.as_bytes());
    if trailer != format!("crc32 {crc:08x}\n") {
        return Err(StoreError::Corrupt(format!(
            "checksum {crc:08x} does not match the checksum line {:?}",
            trailer.trim_end()
        )));
    }
    Ok((version, lines))
}

/// Where the values come from, lowest precedence first: the built-in
/// defaults, then each layer.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ParamSources {
    /// The config file's `[params]`.
    pub file: ParamLayer,
    /// The values set over MAVLink (the store).
    pub stored: ParamLayer,
    /// The command line's `--set` (never stored).
    pub cli: ParamLayer,
}

impl ParamSources {
    /// Sources in which `params` are the configured values (nothing stored).
    pub fn configured(params: &Params) -> Self {
        Self {
            file: ParamLayer::every_value_of(params),
            ..Self::default()
        }
    }

    /// The value of every parameter.
    pub fn resolve(&self) -> Params {
        let mut params = Params::default();
        for layer in [&self.file, &self.stored, &self.cli] {
            layer.apply_to(&mut params);
        }
        params
    }

    /// The config file's values that a different stored value overrides:
    /// (parameter, file value, stored value).
    pub fn shadowed(&self) -> impl Iterator<Item = (&'static ParamDef, f64, f64)> + '_ {
        self.file.entries().filter_map(|(i, file)| {
            let stored = self.stored.get(i)?;
            (stored != file).then_some((&TABLE[i], file, stored))
        })
    }
}

/// Text of a value as stored and displayed.
pub fn format_value(def: &ParamDef, value: f64) -> String {
    match def.kind {
        ParamKind::Int => format!("{}", value as i64),
        ParamKind::Real => format!("{}", value as f32),
    }
}

const STORE_MAGIC: &str = "piflow-params";
/// Version 2: only the values set over MAVLink.
const STORE_VERSION: u32 = 2;
/// Version 1: every writable value.
const LEGACY_STORE_VERSION: u32 = 1;
/// File name of the parameter store inside the data directory.
pub const STORE_FILE: &str = "params.txt";

/// Why the persisted parameters could not be used.
#[derive(Debug)]
pub enum StoreError {
    /// Reading or writing failed.
    Io(PathBuf, io::Error),
    /// The file is damaged.
    Corrupt(String),
    /// The file was written by an incompatible version.
    UnknownVersion(u32),
}

impl fmt::Display for StoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io(p, e) => write!(f, "{}: {e}", p.display()),
            Self::Corrupt(why) => write!(f, "parameter store corrupt: {why}"),
            Self::UnknownVersion(v) => write!(f, "parameter store has unknown version {v}"),
        }
    }
}

impl std::error::Error for StoreError {}

/// The parameter file in a data directory.
#[derive(Clone, Debug)]
pub struct Store {
    dir: PathBuf,
}

impl Store {
    /// The store in `dir` (created on first save).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    /// Path of the parameter file.
    pub fn path(&self) -> PathBuf {
        self.dir.join(STORE_FILE)
    }

    /// Loads the stored values: `Ok(None)` if nothing is stored yet.
    pub fn load(&self) -> Result<Option<(ParamLayer, Vec<String>)>, StoreError> {
        let path = self.path();
        match read_bounded(&path, MAX_STORE_BYTES) {
            Ok(bytes) => {
                let text = String::from_utf8(bytes)
                    .map_err(|_| StoreError::Corrupt("not UTF-8 text".into()))?;
                ParamLayer::from_store_text(&text).map(Some)
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(StoreError::Io(path, e)),
        }
    }

    /// Saves atomically: after a power cut at any instant the file holds
    /// either the previous or the new set.
    pub fn save(&self, stored: &ParamLayer) -> Result<(), StoreError> {
        let io_err = |p: &Path| {
            let p = p.to_path_buf();
            move |e| StoreError::Io(p, e)
        };
        fs::create_dir_all(&self.dir).map_err(io_err(&self.dir))?;
        let tmp = self.dir.join(format!("{STORE_FILE}.tmp"));
        let mut file = fs::File::create(&tmp).map_err(io_err(&tmp))?;
        file.write_all(stored.to_store_text().as_bytes())
            .map_err(io_err(&tmp))?;
        file.sync_all().map_err(io_err(&tmp))?;
        drop(file);
        let path = self.path();
        fs::rename(&tmp, &path).map_err(io_err(&path))?;
        fs::File::open(&self.dir)
            .and_then(|d| d.sync_all())
            .map_err(io_err(&self.dir))
    }

    /// Removes the stored set (reset to defaults), durably.
    pub fn clear(&self) -> Result<(), StoreError> {
        let path = self.path();
        match fs::remove_file(&path) {
            Ok(()) => fs::File::open(&self.dir)
                .and_then(|d| d.sync_all())
                .map_err(|e| StoreError::Io(self.dir.clone(), e)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(StoreError::Io(path, e)),
        }
    }
}

/// CRC-32 (IEEE 802.3, reflected, as in zlib).
pub fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            let mask = (crc & 1).wrapping_neg();
            crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
        }
    }
    !crc
}

/// The parameter table as Markdown (the text of `docs/parameters.md`).
pub fn describe_markdown() -> String {
    let mut s = String::from(
        "# Parameters\n\n\
         Generated from `src/params.rs` by `piflow param describe --markdown`; \
         do not edit by hand.\n\n\
         Index is the MAVLink parameter index. Values travel C-cast encoded \
         (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST): INT32 parameters are \
         sent as the float of the same numeric value. An accepted PARAM_SET is \
         stored on the data partition and echoed once written and fsync'd; \
         the store keeps only values set over MAVLink, the config file's \
         values apply to the others. \"restart\" parameters take effect at \
         the next start of the daemon.\n\n\
         | # | Name | Type | Range | Default | Unit | Access | Applies | Description |\n\
         |---|---|---|---|---|---|---|---|---|\n",
    );
    for (i, d) in TABLE.iter().enumerate() {
        let kind = match d.kind {
            ParamKind::Int => "INT32",
            ParamKind::Real => "REAL32",
        };
        let range = if d.allowed.is_empty() {
            format!("{} … {}", format_value(d, d.min), format_value(d, d.max))
        } else {
            let v: Vec<String> = d.allowed.iter().map(|a| format_value(d, *a)).collect();
            v.join(", ")
        };
        let access = if d.read_only {
            "read-only"
        } else {
            "read-write"
        };
        let apply = match d.apply {
            Apply::Live => "live",
            Apply::Restart => "restart",
        };
        s.push_str(&format!(
            "| {i} | `{}` | {kind} | {range} | {} | {} | {access} | {apply} | {} |\n",
            d.name,
            format_value(d, d.default),
            d.unit,
            d.description
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_well_formed() {
        for (i, d) in TABLE.iter().enumerate() {
            assert!(d.name.len() <= 16, "{} longer than 16", d.name);
            assert_eq!(lookup(d.name), Some(i), "duplicate name {}", d.name);
            assert!(
                validate(d, d.default).is_ok(),
                "default of {} invalid",
                d.name
            );
            // C-cast encoding carries integers exactly only up to 2^24.
            if d.kind == ParamKind::Int {
                assert!(d.max.abs() <= 16_777_216.0 && d.min.abs() <= 16_777_216.0);
            }
        }
        assert_eq!(TABLE[ParamId::SysId as usize].name, "SYS_ID");
        assert_eq!(ParamId::RecEnable as usize, COUNT - 1);
    }

    #[test]
    fn pxflow_defaults() {
        let p = Params::default();
        assert_eq!(p.int(ParamId::SysId), 81);
        assert_eq!(p.int(ParamId::SysCompId), 50);
        assert_eq!(p.int(ParamId::SysSensorId), 77);
        assert_eq!(p.f32(ParamId::BflowRate), 20.0);
        assert_eq!(p.int(ParamId::SysSwVer), 100);
    }

    #[test]
    fn set_validates() {
        let mut p = Params::default();
        let rate = ParamId::BflowRate as usize;
        assert!(p.set(rate, 50.0).is_ok());
        assert_eq!(p.get(ParamId::BflowRate), 50.0);
        assert!(matches!(
            p.set(rate, 500.0),
            Err(ParamError::OutOfRange { .. })
        ));
        assert!(matches!(
            p.set(rate, f64::NAN),
            Err(ParamError::NotFinite(_))
        ));
        assert_eq!(
            p.get(ParamId::BflowRate),
            50.0,
            "rejected set changed value"
        );
        let id = ParamId::SysId as usize;
        assert!(matches!(p.set(id, 3.5), Err(ParamError::NotInteger(..))));
        let ver = ParamId::SysSwVer as usize;
        assert!(matches!(p.set(ver, 1.0), Err(ParamError::ReadOnly(_))));
        let sens = ParamId::GyroSensDps as usize;
        assert!(p.set(sens, 2000.0).is_ok());
        assert!(matches!(
            p.set(sens, 1000.0),
            Err(ParamError::OutOfRange { .. })
        ));
        assert!(matches!(p.set(COUNT, 1.0), Err(ParamError::BadIndex(_))));
        assert!(matches!(
            p.set_text("NOPE", "1"),
            Err(ParamError::Unknown(_))
        ));
        assert!(matches!(
            p.set_text("SYS_ID", "abc"),
            Err(ParamError::Parse(_))
        ));
    }

    #[test]
    fn store_text_round_trip() {
        let mut stored = ParamLayer::default();
        stored.set_text("SYS_ID", "12").unwrap();
        stored.set_text("CAM_FX", "600.25").unwrap();
        let text = stored.to_store_text();
        assert_eq!(text.lines().count(), 4, "only the stored values: {text}");
        let (again, warnings) = ParamLayer::from_store_text(&text).unwrap();
        assert_eq!(again, stored);
        assert!(warnings.is_empty());
        let (empty, _) =
            ParamLayer::from_store_text(&ParamLayer::default().to_store_text()).unwrap();
        assert!(empty.is_empty());
    }

    #[test]
    fn store_text_rejects_damage() {
        let mut stored = ParamLayer::default();
        stored.set_text("SYS_ID", "81").unwrap();
        let text = stored.to_store_text();
        let flipped = text.replacen("SYS_ID 81", "SYS_ID 82", 1);
        assert!(matches!(
            ParamLayer::from_store_text(&flipped),
            Err(StoreError::Corrupt(_))
        ));
        let truncated = &text[..text.len() / 2];
        assert!(ParamLayer::from_store_text(truncated).is_err());
        let other_version = text.replacen("piflow-params 2", "piflow-params 9", 1);
        assert!(matches!(
            ParamLayer::from_store_text(&other_version),
            Err(StoreError::UnknownVersion(9))
        ));
        assert!(ParamLayer::from_store_text("").is_err());
    }

    /// A store written before only values set over MAVLink were kept.
    fn legacy_store(lines: &str) -> String {
        let body = format!("piflow-params 1\n{lines}");
        format!("{body}crc32 {:08x}\n", crc32(body.as_bytes()))
    }

    #[test]
    fn legacy_store_keeps_only_values_other_than_the_defaults() {
        let text = legacy_store("SYS_ID 81\nBFLOW_RATE 15\nCAM_FPS 30\nCAM_K1 0.25\n");
        let (stored, warnings) = ParamLayer::from_store_text(&text).unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        let kept: Vec<(&str, f64)> = stored.entries().map(|(i, v)| (TABLE[i].name, v)).collect();
        assert_eq!(kept, vec![("BFLOW_RATE", 15.0), ("CAM_K1", 0.25)]);
    }

    #[test]
    fn sources_stack_and_report_what_the_store_shadows() {
        let mut sources = ParamSources::default();
        sources.file.set_text("BFLOW_RATE", "10").unwrap();
        sources.file.set_text("SYS_ID", "5").unwrap();
        sources.file.set_text("CAM_FPS", "40").unwrap();
        sources.stored.set_text("SYS_ID", "6").unwrap();
        sources.stored.set_text("CAM_FPS", "40").unwrap();
        sources.stored.set_text("CAM_FX", "600").unwrap();
        sources.cli.set_text("CAM_FX", "610").unwrap();
        let p = sources.resolve();
        assert_eq!(p.f32(ParamId::BflowRate), 10.0, "file");
        assert_eq!(p.int(ParamId::SysId), 6, "store over file");
        assert_eq!(p.f32(ParamId::CamFx), 610.0, "command line over store");
        assert_eq!(p.int(ParamId::SysSensorId), 77, "default");
        let shadowed: Vec<(&str, f64, f64)> =
            sources.shadowed().map(|(d, f, s)| (d.name, f, s)).collect();
        assert_eq!(
            shadowed,
            vec![("SYS_ID", 5.0, 6.0)],
            "equal values shadow nothing"
        );
        let configured = ParamSources::configured(&p);
        assert_eq!(configured.resolve(), p);
        assert!(configured.stored.is_empty());
    }

    #[test]
    fn crc32_matches_reference() {
        // The standard check value of CRC-32/ISO-HDLC.
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn docs_table_is_current() {
        let doc = include_str!("../docs/parameters.md");
        assert_eq!(
            doc,
            describe_markdown(),
            "docs/parameters.md is stale: run `piflow param describe --markdown > docs/parameters.md`"
        );
    }
}
