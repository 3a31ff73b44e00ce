//! The simulated rig as a video backend (CME buffers or luma planes).

use crate::camera::{camera_model, PayloadKind, SourceError, VideoBackend, VideoFrame};
use crate::estimation::flow::cme;
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
use crate::sim::{Rig, Scenario};

/// Runs a [`Rig`]: rendered frames → CME emulator → CME buffers, with the
/// simulated gyro and sonar.
pub struct SimBackend {
    rig: Rig,
    kind: PayloadKind,
}

impl SimBackend {
    /// Builds the rig for `scenario` (loads the texture, allocates buffers).
    pub fn new(scenario: &Scenario) -> Result<Self, SourceError> {
        let rig = Rig::new(scenario).map_err(|e| SourceError(format!("simulator: {e}")))?;
        Ok(Self {
            rig,
            kind: PayloadKind::Cme,
        })
    }

    /// Delivers the rendered luma planes instead of CME buffers.
    pub fn with_luma(mut self) -> Self {
        self.kind = PayloadKind::Luma;
        self
    }

    /// Frame width and height.
    pub fn frame_size(&self) -> (u32, u32) {
        (self.rig.scenario().width, self.rig.scenario().height)
    }
}

impl VideoBackend for SimBackend {
    fn kind(&self) -> PayloadKind {
        self.kind
    }

    fn max_frame_bytes(&self) -> usize {
        let s = self.rig.scenario();
        match self.kind {
            PayloadKind::Luma => s.width as usize * s.height as usize,
            _ => cme::frame_bytes(s.width, s.height),
        }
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
        let bytes = match self.kind {
            PayloadKind::Luma => step.frame,
            _ => step.cme,
        };
        video.fill(step.t_us, w, h, bytes);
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
