//! Frame sources for the daemon: a video backend (dataset replay, the
//! simulated rig with the `sim` feature; cameras to come) combined with a
//! flow estimator.
//!
//! A [`FrameSource`] delivers one [`SensorFrame`] per camera frame: the
//! motion field, and the gyro samples and range readings recorded with it
//! (simulated and recorded rigs), in the backend's own time base. The
//! daemon paces the source in real time and maps its times onto
//! CLOCK_MONOTONIC.

use std::path::PathBuf;

pub use crate::camera::SourceError;
use crate::camera::{ReplayBackend, VideoBackend, VideoFrame};
use crate::estimation::flow::cme::CmeFlow;
use crate::estimation::flow::FlowEstimator;
pub use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
#[cfg(feature = "sim")]
use crate::sim::source::SimBackend;
#[cfg(feature = "sim")]
use crate::sim::{NoiseLevel, Scenario, TextureSpec, Trajectory};

use super::settings::CameraSettings;

/// A camera (with its gyro and rangefinder) delivering frames.
pub trait FrameSource: Send {
    /// Fills `frame` with the next frame. `Ok(false)` when the source has
    /// ended. Must not allocate.
    fn next_frame(&mut self, frame: &mut SensorFrame) -> Result<bool, SourceError>;

    /// The camera model of the frames, when the source knows it better than
    /// the CAM_* parameters (simulated and recorded data).
    fn camera(&self) -> Option<CameraModel>;

    /// What the camera captured for the last frame, if the source has it.
    fn video(&self) -> Option<&VideoFrame> {
        None
    }
}

/// A video backend and the flow estimator that reads its frames, with the
/// frame buffer between them (allocated once).
pub struct CameraSource {
    backend: Box<dyn VideoBackend>,
    flow: Box<dyn FlowEstimator>,
    video: VideoFrame,
}

impl CameraSource {
    /// Combines `backend` with `flow`.
    pub fn new(backend: Box<dyn VideoBackend>, flow: Box<dyn FlowEstimator>) -> Self {
        let video = VideoFrame::with_capacity(backend.kind(), backend.max_frame_bytes());
        Self {
            backend,
            flow,
            video,
        }
    }
}

impl FrameSource for CameraSource {
    fn next_frame(&mut self, frame: &mut SensorFrame) -> Result<bool, SourceError> {
        if !self.backend.next(&mut self.video, frame)? {
            return Ok(false);
        }
        frame.t_us = self.video.t_us;
        self.flow
            .estimate(self.video.payload(), &mut frame.field)
            .map_err(|e| SourceError(format!("flow: {e}")))?;
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        self.backend.camera()
    }

    fn video(&self) -> Option<&VideoFrame> {
        Some(&self.video)
    }
}

/// Which frame source the daemon runs, as given by `--source`.
#[derive(Clone, Debug, PartialEq)]
pub enum SourceSpec {
    /// `sim:TRAJECTORY[,texture=X,noise=L,seed=N,altitude=M,fps=F,size=WxH,rest=S]`;
    /// without `size` and `fps` the camera settings (IMAGE_WIDTH/HEIGHT,
    /// CAM_FPS) give them. Only in builds with the `sim` feature.
    #[cfg(feature = "sim")]
    Sim {
        /// The scenario.
        scenario: Scenario,
        /// `size=WxH`, if given.
        size: Option<(u32, u32)>,
        /// `fps=F`, if given.
        fps: Option<f32>,
    },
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
        match s.strip_prefix("sim:") {
            #[cfg(feature = "sim")]
            Some(rest) => parse_sim(rest),
            #[cfg(not(feature = "sim"))]
            Some(_) => Err(format!(
                "{s:?}: this build has no simulator; use replay:DIR"
            )),
            None if cfg!(feature = "sim") => Err(format!(
                "bad source {s:?}: expected sim:TRAJECTORY[,key=value...] or replay:DIR"
            )),
            None => Err(format!("bad source {s:?}: expected replay:DIR")),
        }
    }
}

/// The options of a `sim:` source (after the prefix).
#[cfg(feature = "sim")]
fn parse_sim(rest: &str) -> Result<SourceSpec, String> {
    let mut parts = rest.split(',');
    let trajectory: Trajectory = parts.next().unwrap_or("").parse()?;
    let mut scenario = Scenario {
        trajectory,
        duration_s: 3600.0,
        ..Scenario::default()
    };
    let (mut size, mut fps) = (None, None);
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
            "fps" => fps = Some(value.parse().map_err(|_| bad("not a number"))?),
            "duration" => scenario.duration_s = value.parse().map_err(|_| bad("not a number"))?,
            "rest" => scenario.rest_s = value.parse().map_err(|_| bad("not a number"))?,
            "size" => {
                let (w, h) = value.split_once('x').ok_or_else(|| bad("expected WxH"))?;
                let w = w.parse().map_err(|_| bad("bad width"))?;
                let h = h.parse().map_err(|_| bad("bad height"))?;
                size = Some((w, h));
            }
            _ => {
                return Err(bad(
                    "unknown key (texture, noise, seed, altitude, fps, duration, size, rest)",
                ))
            }
        }
    }
    Ok(SourceSpec::Sim {
        scenario,
        size,
        fps,
    })
}

/// Opens the source described by `spec`, its frames read by the CME flow
/// estimator (the video backends deliver CME buffers).
pub fn open(spec: &SourceSpec, camera: &CameraSettings) -> Result<CameraSource, SourceError> {
    let backend: Box<dyn VideoBackend> = match spec {
        #[cfg(feature = "sim")]
        SourceSpec::Sim {
            scenario,
            size,
            fps,
        } => {
            let (width, height) = size.unwrap_or((camera.width, camera.height));
            let scenario = Scenario {
                width,
                height,
                fps: fps.unwrap_or(camera.fps),
                ..scenario.clone()
            };
            Box::new(SimBackend::new(&scenario)?)
        }
        SourceSpec::Replay(dir) => Box::new(ReplayBackend::open(dir)?),
    };
    Ok(CameraSource::new(
        backend,
        Box::new(CmeFlow::new(camera.max_sad)),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_replay_sources() {
        assert_eq!(
            "replay:/data/set".parse::<SourceSpec>(),
            Ok(SourceSpec::Replay("/data/set".into()))
        );
        for bad in ["replay:", "cam"] {
            assert!(bad.parse::<SourceSpec>().is_err(), "{bad} accepted");
        }
    }

    #[cfg(feature = "sim")]
    #[test]
    fn parses_sim_sources() {
        let SourceSpec::Sim {
            scenario: s,
            size,
            fps,
        } = "sim:hover-yaw,noise=none,seed=7,size=240x240,fps=20,rest=0.5"
            .parse()
            .unwrap()
        else {
            panic!("not sim");
        };
        assert_eq!(s.trajectory, Trajectory::HoverYaw);
        assert_eq!(s.noise, NoiseLevel::None);
        assert_eq!((s.seed, size, fps), (7, Some((240, 240)), Some(20.0)));
        assert_eq!(s.rest_s, 0.5);
        for bad in ["sim:nope", "sim:squares,seed=x", "sim:squares,foo=1"] {
            assert!(bad.parse::<SourceSpec>().is_err(), "{bad} accepted");
        }
    }

    #[cfg(not(feature = "sim"))]
    #[test]
    fn sim_sources_need_the_simulator() {
        let e = "sim:squares".parse::<SourceSpec>().unwrap_err();
        assert!(
            e.contains("no simulator") && e.contains("replay:DIR"),
            "{e}"
        );
    }
}
