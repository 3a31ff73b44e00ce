//! The simulated rig as a frame source.

use crate::app::source::{camera_model, FrameSource, SensorFrame, SourceError};
use crate::estimation::flow::cme::{self, CmeFrame};
use crate::estimation::motion::camera::CameraModel;
use crate::sim::{Rig, Scenario};

/// Runs a [`Rig`]: rendered frames → CME emulator → motion field, with the
/// simulated gyro and sonar.
pub struct SimSource {
    rig: Rig,
    max_sad: u16,
}

impl SimSource {
    /// Builds the rig for `scenario` (loads the texture, allocates buffers).
    pub fn new(scenario: &Scenario, max_sad: u16) -> Result<Self, SourceError> {
        let rig = Rig::new(scenario).map_err(|e| SourceError(format!("simulator: {e}")))?;
        Ok(Self { rig, max_sad })
    }
}

impl FrameSource for SimSource {
    fn next_frame(&mut self, frame: &mut SensorFrame) -> Result<bool, SourceError> {
        let (w, h) = (self.rig.scenario().width, self.rig.scenario().height);
        let Some(step) = self.rig.step() else {
            return Ok(false);
        };
        frame.t_us = step.t_us;
        let buffer = CmeFrame::parse(step.cme, w, h)
            .map_err(|e| SourceError(format!("simulator CME buffer: {e}")))?;
        cme::select(&buffer, self.max_sad, &mut frame.field);
        frame.gyro.clear();
        frame
            .gyro
            .extend(step.gyro.iter().copied().take(frame.gyro.capacity()));
        frame.gyro_present = true;
        frame.range.clear();
        frame
            .range
            .extend(step.range.iter().copied().take(frame.range.capacity()));
        frame.temperature_c = None;
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        let c = self.rig.intrinsics();
        Some(camera_model(c.fx, c.fy, c.cx, c.cy, c.distortion))
    }
}
