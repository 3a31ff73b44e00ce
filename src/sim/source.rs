//! The simulated rig as a video backend.

use crate::camera::{camera_model, PayloadKind, SourceError, VideoBackend, VideoFrame};
use crate::estimation::flow::cme;
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
use crate::sim::{Rig, Scenario};

/// Runs a [`Rig`]: rendered frames → CME emulator → CME buffers, with the
/// simulated gyro and sonar.
pub struct SimBackend {
    rig: Rig,
}

impl SimBackend {
    /// Builds the rig for `scenario` (loads the texture, allocates buffers).
    pub fn new(scenario: &Scenario) -> Result<Self, SourceError> {
        let rig = Rig::new(scenario).map_err(|e| SourceError(format!("simulator: {e}")))?;
        Ok(Self { rig })
    }
}

impl VideoBackend for SimBackend {
    fn kind(&self) -> PayloadKind {
        PayloadKind::Cme
    }

    fn max_frame_bytes(&self) -> usize {
        let s = self.rig.scenario();
        cme::frame_bytes(s.width, s.height)
    }

    fn next(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<bool, SourceError> {
        let (w, h) = (self.rig.scenario().width, self.rig.scenario().height);
        let Some(step) = self.rig.step() else {
            return Ok(false);
        };
        video.fill(step.t_us, w, h, step.cme);
        samples.t_us = step.t_us;
        samples.gyro.clear();
        samples
            .gyro
            .extend(step.gyro.iter().copied().take(samples.gyro.capacity()));
        samples.gyro_present = true;
        samples.range.clear();
        samples
            .range
            .extend(step.range.iter().copied().take(samples.range.capacity()));
        samples.temperature_c = None;
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        let c = self.rig.intrinsics();
        Some(camera_model(c.fx, c.fy, c.cx, c.cy, c.distortion))
    }
}
