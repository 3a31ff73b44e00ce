//! Frame sources for the daemon: simulated rig, dataset replay, MMAL, V4L2.
//!
//! A [`FrameSource`] delivers one [`SensorFrame`] per camera frame: the
//! motion field, the gyro samples and range readings since the previous
//! frame, in the source's own time base. The daemon paces the source in real
//! time and maps its times onto CLOCK_MONOTONIC.

mod replay;

pub use crate::sim::source::SimSource;
pub use replay::ReplaySource;

use std::fmt;
use std::path::PathBuf;

pub use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
use crate::sim::{NoiseLevel, Scenario, TextureSpec, Trajectory};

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
        intrinsics: crate::estimation::motion::camera::Intrinsics {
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
}
