//! Frame sources for the daemon: simulated rig, dataset replay, MMAL, V4L2.
//!
//! A [`FrameSource`] delivers one [`SensorFrame`] per camera frame: the
//! motion field, the gyro samples and range readings since the previous
//! frame, in the source's own time base. The daemon paces the source in real
//! time and maps its times onto CLOCK_MONOTONIC.

mod replay;
mod sim;

pub use replay::ReplaySource;
pub use sim::SimSource;

use std::fmt;
use std::path::PathBuf;

use crate::flow::MotionField;
use crate::motion::camera::CameraModel;
use crate::sensors::{GyroSample, RangeSample};
use crate::sim::{NoiseLevel, Scenario, TextureSpec, Trajectory};
use crate::time::Micros;

/// Most gyro samples a frame can carry (800 Hz at 2 fps).
pub const MAX_GYRO_PER_FRAME: usize = 512;
/// Most range readings a frame can carry.
pub const MAX_RANGE_PER_FRAME: usize = 16;

/// Everything the sensors produced for one camera frame.
#[derive(Clone, Debug)]
pub struct SensorFrame {
    /// Frame timestamp, µs.
    pub t_us: Micros,
    /// The correspondences between the previous and this frame.
    pub field: MotionField,
    /// Gyro samples with t in (previous frame, this frame]; empty and
    /// `gyro_present == false` without a gyro.
    pub gyro: heapless::Vec<GyroSample, MAX_GYRO_PER_FRAME>,
    /// Whether a gyro is present at all (an empty `gyro` then means a gap).
    pub gyro_present: bool,
    /// Range readings since the previous frame.
    pub range: heapless::Vec<RangeSample, MAX_RANGE_PER_FRAME>,
    /// Sensor temperature, if known.
    pub temperature_c: Option<f32>,
}

impl SensorFrame {
    /// An empty frame, heap-allocated once (the field is large).
    pub fn boxed() -> Box<Self> {
        Box::new(Self {
            t_us: 0,
            field: MotionField::new(0, 0),
            gyro: heapless::Vec::new(),
            gyro_present: false,
            range: heapless::Vec::new(),
            temperature_c: None,
        })
    }

    /// Shifts every timestamp by `offset_us` (source time → monotonic).
    pub fn shift_time(&mut self, offset_us: i64) {
        let shift = |t: Micros| t.saturating_add_signed(offset_us);
        self.t_us = shift(self.t_us);
        for g in &mut self.gyro {
            g.t_us = shift(g.t_us);
        }
        for r in &mut self.range {
            r.t_us = shift(r.t_us);
        }
    }
}

/// A frame source failed.
#[derive(Debug)]
pub struct SourceError(pub String);

impl fmt::Display for SourceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SourceError {}

/// A camera (with its gyro and rangefinder) delivering frames.
pub trait FrameSource: Send {
    /// Fills `frame` with the next frame. `Ok(false)` when the source has
    /// ended. Must not allocate.
    fn next_frame(&mut self, frame: &mut SensorFrame) -> Result<bool, SourceError>;

    /// The camera model of the frames, when the source knows it better than
    /// the CAM_* parameters (simulated and recorded data).
    fn camera(&self) -> Option<CameraModel>;
}

/// Which frame source the daemon runs, as given by `--source`.
#[derive(Clone, Debug, PartialEq)]
pub enum SourceSpec {
    /// `sim:TRAJECTORY[,texture=X,noise=L,seed=N,altitude=M,fps=F,size=WxH,rest=S]`
    Sim(Scenario),
    /// `replay:DIR` — a dataset played in a loop.
    Replay(PathBuf),
}

impl std::str::FromStr for SourceSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(dir) = s.strip_prefix("replay:") {
            if dir.is_empty() {
                return Err("replay: needs a dataset directory".into());
            }
            return Ok(Self::Replay(PathBuf::from(dir)));
        }
        let Some(rest) = s.strip_prefix("sim:") else {
            return Err(format!(
                "bad source {s:?}: expected sim:TRAJECTORY[,key=value...] or replay:DIR"
            ));
        };
        let mut parts = rest.split(',');
        let trajectory: Trajectory = parts.next().unwrap_or("").parse()?;
        let mut scenario = Scenario {
            trajectory,
            duration_s: 3600.0,
            ..Scenario::default()
        };
        for part in parts {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| format!("bad sim option {part:?}: expected key=value"))?;
            let bad = |what: &str| format!("bad sim option {key}={value:?}: {what}");
            match key {
                "texture" => scenario.texture = value.parse::<TextureSpec>()?,
                "noise" => scenario.noise = value.parse::<NoiseLevel>()?,
                "seed" => scenario.seed = value.parse().map_err(|_| bad("not an integer"))?,
                "altitude" => {
                    scenario.altitude_m = Some(value.parse().map_err(|_| bad("not a number"))?)
                }
                "fps" => scenario.fps = value.parse().map_err(|_| bad("not a number"))?,
                "duration" => {
                    scenario.duration_s = value.parse().map_err(|_| bad("not a number"))?
                }
                "rest" => scenario.rest_s = value.parse().map_err(|_| bad("not a number"))?,
                "size" => {
                    let (w, h) = value.split_once('x').ok_or_else(|| bad("expected WxH"))?;
                    scenario.width = w.parse().map_err(|_| bad("bad width"))?;
                    scenario.height = h.parse().map_err(|_| bad("bad height"))?;
                }
                _ => {
                    return Err(bad(
                        "unknown key (texture, noise, seed, altitude, fps, duration, size, rest)",
                    ))
                }
            }
        }
        Ok(Self::Sim(scenario))
    }
}

/// Opens the source described by `spec`; `max_sad` is the CME vector
/// selection threshold (BFLOW_V_THLD).
pub fn open(spec: &SourceSpec, max_sad: u16) -> Result<Box<dyn FrameSource>, SourceError> {
    Ok(match spec {
        SourceSpec::Sim(scenario) => Box::new(SimSource::new(scenario, max_sad)?),
        SourceSpec::Replay(dir) => Box::new(ReplaySource::open(dir, max_sad)?),
    })
}

/// The estimation core's camera model from the simulator's / dataset's one.
pub(crate) fn camera_model(fx: f64, fy: f64, cx: f64, cy: f64, d: [f64; 5]) -> CameraModel {
    CameraModel {
        intrinsics: crate::motion::camera::Intrinsics {
            fx: fx as f32,
            fy: fy as f32,
            cx: cx as f32,
            cy: cy as f32,
        },
        distortion: d.map(|k| k as f32),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_sources() {
        let SourceSpec::Sim(s) = "sim:hover-yaw,noise=none,seed=7,size=240x240,fps=20,rest=0.5"
            .parse()
            .unwrap()
        else {
            panic!("not sim");
        };
        assert_eq!(s.trajectory, Trajectory::HoverYaw);
        assert_eq!(s.noise, NoiseLevel::None);
        assert_eq!((s.seed, s.width, s.height, s.fps), (7, 240, 240, 20.0));
        assert_eq!(s.rest_s, 0.5);
        assert_eq!(
            "replay:/data/set".parse::<SourceSpec>(),
            Ok(SourceSpec::Replay("/data/set".into()))
        );
        for bad in [
            "sim:nope",
            "sim:squares,seed=x",
            "sim:squares,foo=1",
            "replay:",
            "cam",
        ] {
            assert!(bad.parse::<SourceSpec>().is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn shift_time_moves_every_timestamp() {
        let mut f = SensorFrame::boxed();
        f.t_us = 1_000;
        f.gyro
            .push(GyroSample {
                t_us: 900,
                rate: [0.0; 3],
            })
            .unwrap();
        f.range
            .push(RangeSample {
                t_us: 800,
                distance_m: 1.0,
            })
            .unwrap();
        f.shift_time(5_000);
        assert_eq!(
            (f.t_us, f.gyro[0].t_us, f.range[0].t_us),
            (6_000, 5_900, 5_800)
        );
        f.shift_time(-5_000);
        assert_eq!(f.t_us, 1_000);
    }
}
