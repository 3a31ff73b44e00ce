//! Typed settings: the parameter table read once into what each part of
//! the daemon needs, in units and enums instead of raw parameter values.
//! The daemon reads these, never parameter ids.

use std::time::Duration;

use crate::camera::mmal::{CameraControls, Exposure, Orientation};
use crate::drivers::hrlv::{AlphaBetaGains, FilterMode};
use crate::drivers::l3gd20h::{self, FullScale, Odr};
use crate::estimation::frame::ProcessorConfig;
use crate::estimation::motion::camera::{CameraModel, Intrinsics};
use crate::estimation::motion::ransac::RansacConfig;
use crate::estimation::odometry::PipelineConfig;
use crate::estimation::time::Micros;
use crate::estimation::RangeLimits;
use crate::link::autopilot::{Autopilot, AutopilotDetector, AutopilotMode};
use crate::params::{ParamId, Params};
use crate::platform::rt::ThreadRt;
use crate::sensors::gyro_source::{BiasSource, GyroSourceConfig};
use crate::sensors::sonar_source::SonarSourceConfig;

/// FIFO watermark used by the daemon: 8 samples (10 ms at 800 Hz), so
/// frames wait less for their gyro data.
const DAEMON_WATERMARK: u8 = 8;

/// The MAVLink identity at start (SYS_ID, SYS_COMP_ID; the parameter
/// service applies later changes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct IdentitySettings {
    /// System id.
    pub system: u8,
    /// Component id.
    pub component: u8,
}

/// Which flow and distance messages are sent (LINK_MSG_MASK).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Messages {
    /// OPTICAL_FLOW_RAD (PX4).
    pub optical_flow_rad: bool,
    /// OPTICAL_FLOW (ArduPilot).
    pub optical_flow: bool,
    /// DISTANCE_SENSOR.
    pub distance_sensor: bool,
}

impl Messages {
    /// The messages of LINK_MSG_MASK's bits.
    pub fn from_mask(mask: i64) -> Self {
        Self {
            optical_flow_rad: mask & 1 != 0,
            optical_flow: mask & 2 != 0,
            distance_sensor: mask & 4 != 0,
        }
    }

    /// What `autopilot` reads: PX4 OPTICAL_FLOW_RAD, ArduPilot
    /// OPTICAL_FLOW, both DISTANCE_SENSOR; everything when not known.
    pub fn read_by(autopilot: Autopilot) -> Self {
        match autopilot {
            Autopilot::Px4 => Self::from_mask(1 | 4),
            Autopilot::ArduPilot => Self::from_mask(2 | 4),
            Autopilot::Unknown | Autopilot::Other => Self::from_mask(7),
        }
    }
}

/// What goes out for the autopilot being served.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OutputPlan {
    /// The autopilot served (configured or detected).
    pub autopilot: Autopilot,
    /// The messages sent.
    pub messages: Messages,
    /// OPTICAL_FLOW's `flow_x/y` for ArduPilot's driver (else deci-pixels).
    pub ardupilot_flow_xy: bool,
}

/// What goes out on the link and how often (all live: re-read while
/// running).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OutputSettings {
    /// `sensor_id` of the flow and distance messages (SYS_SENSOR_ID).
    pub sensor_id: u8,
    /// Period of the flow and distance messages (BFLOW_RATE).
    pub flow_period: Duration,
    /// The messages LINK_MSG_MASK asks for; `None`: what the autopilot reads.
    pub messages: Option<Messages>,
    /// LINK_AUTOPILOT.
    pub autopilot: AutopilotMode,
    /// Frames below this quality stay out of the integrated flow.
    pub min_quality: u8,
    /// Period of the link statistics; `None`: off.
    pub stats_period: Option<Duration>,
    /// Age after which the distance is reported unknown.
    pub range_timeout: Duration,
    /// Focal lengths (px) that turn flow angles into OPTICAL_FLOW's pixels.
    pub focal_px: [f32; 2],
    /// Valid range readings (SONAR_MIN/MAX).
    pub range_limits: RangeLimits,
    /// Record the sensors (REC_ENABLE).
    pub record: bool,
}

/// The camera: frame size and rate of sources that take them (the
/// simulated rig; recordings have their own), the CME vector selection and
/// the lens.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraSettings {
    /// Frame width (IMAGE_WIDTH), px.
    pub width: u32,
    /// Frame height (IMAGE_HEIGHT), px.
    pub height: u32,
    /// Frame rate (CAM_FPS), Hz.
    pub fps: f32,
    /// CME vectors with a larger SAD are dropped (BFLOW_V_THLD).
    pub max_sad: u16,
    /// Sensor mode of a live camera (CAM_MODE).
    pub mode: u32,
    /// Exposure and white balance of a live camera.
    pub controls: CameraControls,
    /// Flips and rotation of a live camera.
    pub orientation: Orientation,
    /// The lens as the CAM_* parameters give it.
    pub lens: CameraModel,
    /// CAM_FX/CAM_FY were set somewhere (else a live camera's own focal
    /// length is used); the daemon fills this in from the sources.
    pub focal_set: bool,
    /// CAM_CX/CAM_CY were set somewhere (else the frame's centre).
    pub centre_set: bool,
}

/// Real-time set-up of the daemon's own threads (the sensor threads' is
/// in their configurations).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ThreadSettings {
    /// The frame thread: camera, flow, estimation (THR_CAM_*).
    pub frame: ThreadRt,
    /// The MAVLink reader and writer threads (THR_LINK_*).
    pub link: ThreadRt,
}

/// Everything the daemon runs with, from the parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    /// MAVLink identity.
    pub identity: IdentitySettings,
    /// Speed of serial links given without one (LINK_BAUD).
    pub link_baud: u32,
    /// The link's messages.
    pub output: OutputSettings,
    /// Camera and flow.
    pub camera: CameraSettings,
    /// The per-frame estimation, with the camera model of the CAM_* parameters.
    pub processor: ProcessorConfig,
    /// The gyro thread; `None` when GYRO_ENABLE is 0.
    pub gyro: Option<GyroSourceConfig>,
    /// The sonar thread (device filled in when one is configured); `None`
    /// when SONAR_ENABLE is 0.
    pub sonar: Option<SonarSourceConfig>,
    /// The daemon's threads.
    pub threads: ThreadSettings,
}

impl Settings {
    /// Reads every parameter once.
    pub fn from_params(p: &Params) -> Settings {
        let processor = processor(p);
        Settings {
            identity: IdentitySettings {
                system: int_u8(p, ParamId::SysId),
                component: int_u8(p, ParamId::SysCompId),
            },
            link_baud: p.int(ParamId::LinkBaud) as u32,
            output: OutputSettings::from_params(p),
            camera: CameraSettings {
                width: p.int(ParamId::ImageWidth) as u32,
                height: p.int(ParamId::ImageHeight) as u32,
                fps: p.f32(ParamId::CamFps),
                max_sad: processor.pipeline.max_sad,
                mode: p.int(ParamId::CamMode) as u32,
                controls: camera_controls(p),
                orientation: Orientation {
                    hflip: p.int(ParamId::CamHflip) != 0,
                    vflip: p.int(ParamId::CamVflip) != 0,
                    rotation: p.int(ParamId::CamRot) as u32,
                },
                lens: processor.pipeline.camera,
                focal_set: true,
                centre_set: true,
            },
            processor,
            gyro: (p.int(ParamId::GyroEnable) != 0).then(|| gyro(p)),
            sonar: (p.int(ParamId::SonarEnable) != 0).then(|| sonar(p)),
            threads: ThreadSettings {
                frame: thread_rt(p.int(ParamId::ThrCamCore), p.int(ParamId::ThrCamPrio)),
                link: thread_rt(p.int(ParamId::ThrLinkCore), p.int(ParamId::ThrLinkPrio)),
            },
        }
    }

    /// The per-frame estimation for frames of `camera` (from a simulated or
    /// recorded source) instead of the CAM_* parameters.
    pub fn processor_for(&self, camera: Option<CameraModel>) -> ProcessorConfig {
        let mut config = self.processor;
        if let Some(camera) = camera {
            config.pipeline.camera = camera;
        }
        config
    }
}

/// The evaluated defaults: what `piflow replay/eval` and the accuracy tests
/// run, equal to the daemon's with default parameters (checked by a test).
pub fn default_processor(camera: CameraModel) -> ProcessorConfig {
    Settings::from_params(&Params::default()).processor_for(Some(camera))
}

/// The camera controls that may change while the camera runs
/// (CAM_SHUTTER, CAM_EXPOSURE, CAM_AWB).
pub fn camera_controls(p: &Params) -> CameraControls {
    CameraControls {
        shutter_us: p.int(ParamId::CamShutter) as u32,
        exposure: Exposure::from_param(p.int(ParamId::CamExposure)),
        awb: p.int(ParamId::CamAwb) as u32,
    }
}

fn int_u8(p: &Params, id: ParamId) -> u8 {
    p.int(id).clamp(0, u8::MAX as i64) as u8
}

fn millis(p: &Params, id: ParamId) -> Duration {
    Duration::from_millis(p.int(id).max(0) as u64)
}

impl OutputSettings {
    /// Reads the output parameters.
    pub fn from_params(p: &Params) -> OutputSettings {
        let mask = p.int(ParamId::LinkMsgMask);
        let stats = p.int(ParamId::LinkStatPer).max(0) as u64;
        OutputSettings {
            sensor_id: int_u8(p, ParamId::SysSensorId),
            flow_period: Duration::from_secs_f64(1.0 / p.get(ParamId::BflowRate)),
            messages: (mask >= 0).then(|| Messages::from_mask(mask)),
            autopilot: AutopilotMode::from_param(p.int(ParamId::LinkAutopilot)),
            min_quality: int_u8(p, ParamId::FlowMinQual),
            stats_period: (stats > 0).then(|| Duration::from_secs(stats)),
            range_timeout: millis(p, ParamId::SonarTimeout),
            focal_px: [p.f32(ParamId::CamFx), p.f32(ParamId::CamFy)],
            range_limits: range_limits(p),
            record: p.int(ParamId::RecEnable) != 0,
        }
    }

    /// What to send, given the autopilots heard.
    pub fn plan(&self, heard: &AutopilotDetector) -> OutputPlan {
        let autopilot = heard.resolve(self.autopilot);
        OutputPlan {
            autopilot,
            messages: self
                .messages
                .unwrap_or_else(|| Messages::read_by(autopilot)),
            ardupilot_flow_xy: autopilot.may_be_ardupilot(),
        }
    }
}

fn range_limits(p: &Params) -> RangeLimits {
    RangeLimits {
        min_m: p.f32(ParamId::SonarMin),
        max_m: p.f32(ParamId::SonarMax),
    }
}

fn camera_model(p: &Params) -> CameraModel {
    CameraModel {
        intrinsics: Intrinsics {
            fx: p.f32(ParamId::CamFx),
            fy: p.f32(ParamId::CamFy),
            cx: p.f32(ParamId::CamCx),
            cy: p.f32(ParamId::CamCy),
        },
        distortion: [
            ParamId::CamK1,
            ParamId::CamK2,
            ParamId::CamP1,
            ParamId::CamP2,
            ParamId::CamK3,
        ]
        .map(|id| p.f32(id)),
    }
}

/// GYRO_BIAS_X/Y/Z, rad/s.
fn calibrated_gyro_bias(p: &Params) -> [f32; 3] {
    [ParamId::GyroBiasX, ParamId::GyroBiasY, ParamId::GyroBiasZ].map(|id| p.f32(id))
}

/// The per-frame estimation with the lens of the CAM_* parameters.
fn processor(p: &Params) -> ProcessorConfig {
    let defaults = PipelineConfig::default();
    ProcessorConfig {
        pipeline: PipelineConfig {
            camera: camera_model(p),
            ransac: RansacConfig {
                threshold: p.f32(ParamId::RansacThr),
                confidence: p.f32(ParamId::RansacConf),
                max_iterations: p.int(ParamId::RansacMaxIt) as u32,
                seed: p.int(ParamId::RansacSeed) as u64,
                ..defaults.ransac
            },
            max_sad: p.int(ParamId::BflowVThld).clamp(0, u16::MAX as i64) as u16,
            range_timeout_us: millis(p, ParamId::SonarTimeout).as_micros() as Micros,
            range_floor_m: Some(p.f32(ParamId::SonarMin)),
            ..defaults
        },
        use_gyro: p.int(ParamId::GyroEnable) != 0 && p.int(ParamId::BflowGyroCom) != 0,
        use_range: p.int(ParamId::SonarEnable) != 0,
        range_limits: range_limits(p),
        gyro_offset: calibrated_gyro_bias(p),
    }
}

/// Gyro thread settings. A calibrated bias in GYRO_BIAS_* is subtracted by
/// the frame processor; without one the bias is estimated at rest at
/// start-up.
fn gyro(p: &Params) -> GyroSourceConfig {
    let defaults = GyroSourceConfig::default();
    let bias = if calibrated_gyro_bias(p).iter().any(|&b| b != 0.0) {
        BiasSource::Stored([0.0; 3])
    } else {
        defaults.bias
    };
    let address = if p.int(ParamId::GyroI2cAddr) == l3gd20h::ADDRESS_SA0_LOW as i64 {
        l3gd20h::ADDRESS_SA0_LOW
    } else {
        l3gd20h::ADDRESS_SA0_HIGH
    };
    GyroSourceConfig {
        chip: l3gd20h::Config {
            address,
            odr: Odr::nearest(p.f32(ParamId::GyroOdr)),
            full_scale: FullScale::covering(p.f32(ParamId::GyroSensDps)),
            watermark: DAEMON_WATERMARK,
            ..l3gd20h::Config::default()
        },
        bias,
        rt: thread_rt(p.int(ParamId::ThrGyroCore), p.int(ParamId::ThrGyroPrio)),
        ..defaults
    }
}

/// Sonar thread settings (the device is the caller's).
fn sonar(p: &Params) -> SonarSourceConfig {
    let mut config = SonarSourceConfig::new("");
    config.baud = p.int(ParamId::SonarBaud) as u32;
    config.filter = if p.int(ParamId::SonarFiltered) != 0 {
        FilterMode::Median3AlphaBeta
    } else {
        FilterMode::Raw
    };
    config.gains = AlphaBetaGains {
        l1: p.f32(ParamId::SonarKalL1),
        l2: p.f32(ParamId::SonarKalL2),
    };
    config.timeout = millis(p, ParamId::SonarTimeout);
    config.rt = thread_rt(-1, p.int(ParamId::ThrSonarPrio));
    config
}

/// THR_*_CORE (−1: any) and THR_*_PRIO (0: not real-time) as a [`ThreadRt`].
fn thread_rt(core: i64, priority: i64) -> ThreadRt {
    ThreadRt {
        core: usize::try_from(core).ok(),
        fifo_priority: u8::try_from(priority).ok().filter(|&p| p > 0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::TABLE;

    #[test]
    fn parameters_map_onto_the_sensor_settings() {
        let mut params = Params::default();
        params.set_text("GYRO_SENS_DPS", "2000").unwrap();
        params.set_text("GYRO_ODR", "400").unwrap();
        params.set_text("GYRO_I2C_ADDR", "106").unwrap();
        params.set_text("THR_GYRO_CORE", "-1").unwrap();
        params.set_text("THR_GYRO_PRIO", "70").unwrap();
        let g = Settings::from_params(&params).gyro.unwrap();
        assert_eq!(g.chip.full_scale, FullScale::Dps2000);
        assert_eq!(g.chip.odr, Odr::Hz400);
        assert_eq!(g.chip.address, 0x6A);
        assert_eq!(
            g.rt,
            ThreadRt {
                core: None,
                fifo_priority: Some(70)
            }
        );
        assert!(matches!(g.bias, BiasSource::AtRest { .. }));
        params.set_text("GYRO_BIAS_Y", "0.01").unwrap();
        let settings = Settings::from_params(&params);
        assert_eq!(settings.gyro.unwrap().bias, BiasSource::Stored([0.0; 3]));
        assert_eq!(settings.processor.gyro_offset, [0.0, 0.01, 0.0]);

        params.set_text("SONAR_FILTERED", "0").unwrap();
        params.set_text("SONAR_TIMEOUT", "250").unwrap();
        params.set_text("SONAR_BAUD", "19200").unwrap();
        let settings = Settings::from_params(&params);
        let s = settings.sonar.unwrap();
        assert_eq!(s.filter, FilterMode::Raw);
        assert_eq!(s.timeout, Duration::from_millis(250));
        assert_eq!(s.baud, 19200);
        assert_eq!(settings.processor.pipeline.range_timeout_us, 250_000);
        assert_eq!(settings.output.range_timeout, Duration::from_millis(250));
    }

    #[test]
    fn thread_parameters_reach_the_frame_and_link_threads() {
        let mut params = Params::default();
        params.set_text("THR_CAM_CORE", "0").unwrap();
        params.set_text("THR_CAM_PRIO", "0").unwrap();
        params.set_text("THR_LINK_CORE", "-1").unwrap();
        params.set_text("THR_LINK_PRIO", "12").unwrap();
        let t = Settings::from_params(&params).threads;
        assert_eq!(
            t.frame,
            ThreadRt {
                core: Some(0),
                fifo_priority: None
            }
        );
        assert_eq!(
            t.link,
            ThreadRt {
                core: None,
                fifo_priority: Some(12)
            }
        );
    }

    /// A value of `def`'s range other than its default.
    fn another_value(def: &crate::params::ParamDef) -> f64 {
        if let Some(&v) = def.allowed.iter().find(|&&v| v != def.default) {
            return v;
        }
        if def.default < def.max {
            let step = if def.kind == crate::params::ParamKind::Int {
                1.0
            } else {
                (def.max - def.default).min(0.5)
            };
            def.default + step
        } else {
            def.default - 1.0
        }
    }

    #[test]
    fn every_read_write_parameter_changes_the_settings() {
        let defaults = Settings::from_params(&Params::default());
        for (index, def) in TABLE.iter().enumerate() {
            if def.read_only {
                continue;
            }
            let mut params = Params::default();
            let value = another_value(def);
            params
                .set(index, value)
                .unwrap_or_else(|e| panic!("{}: {e}", def.name));
            assert_ne!(
                Settings::from_params(&params),
                defaults,
                "{} = {value} changes nothing the daemon runs with",
                def.name
            );
        }
    }

    #[test]
    fn the_daemon_defaults_are_the_evaluated_defaults() {
        let camera = CameraModel::camera_v2(480, 480);
        let daemon = Settings::from_params(&Params::default()).processor_for(Some(camera));
        let evaluated = ProcessorConfig {
            pipeline: PipelineConfig {
                camera,
                ..PipelineConfig::default()
            },
            ..ProcessorConfig::default()
        };
        assert_eq!(daemon, evaluated);
        assert_eq!(default_processor(camera), evaluated);
    }
}
