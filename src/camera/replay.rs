//! A recorded dataset as a video backend, played in a loop.

use std::path::Path;

use super::{camera_model, fill_samples, PayloadKind, SourceError, VideoBackend, VideoFrame};
use crate::dataset::Dataset;
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
use crate::estimation::time::Micros;

/// Plays `vectors.imv`, `gyro.csv` and `range.csv` of a dataset frame by
/// frame. At the end it starts again, with times continuing (the first
/// frame of each pass carries no vectors, like a camera restart).
pub struct ReplayBackend {
    data: Dataset,
    index: usize,
    /// Added to the dataset's times in the current pass.
    pass_offset_us: Micros,
}

impl ReplayBackend {
    /// Loads the dataset in `dir`.
    pub fn open(dir: &Path) -> Result<Self, SourceError> {
        let data = Dataset::load(dir).map_err(|e| SourceError(format!("replay: {e}")))?;
        Self::new(data)
            .ok_or_else(|| SourceError(format!("replay: {} has no frames", dir.display())))
    }

    /// Plays a dataset already in memory; `None` if it has no frames.
    pub fn new(data: Dataset) -> Option<Self> {
        (!data.frame_times.is_empty()).then_some(Self {
            data,
            index: 0,
            pass_offset_us: 0,
        })
    }

    /// Length of one pass including one frame interval, µs.
    fn pass_length_us(&self) -> Micros {
        let t = &self.data.frame_times;
        let interval = (1e6 / self.data.meta.fps.max(1.0) as f64) as Micros;
        t[t.len() - 1] - t[0] + interval
    }
}

impl VideoBackend for ReplayBackend {
    fn kind(&self) -> PayloadKind {
        PayloadKind::Cme
    }

    fn max_frame_bytes(&self) -> usize {
        self.data.meta.cme_frame_bytes()
    }

    fn next(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<bool, SourceError> {
        if self.index >= self.data.frame_times.len() {
            self.index = 0;
            self.pass_offset_us += self.pass_length_us();
        }
        let i = self.index;
        self.index += 1;
        let t = self.data.frame_times[i];
        let t_prev = i.checked_sub(1).map(|p| self.data.frame_times[p]);
        let bytes = self
            .data
            .cme_frame(i)
            .ok_or_else(|| SourceError(format!("replay: frame {i} missing")))?;
        let (width, height) = (self.data.meta.width, self.data.meta.height);
        video.fill(t, width, height, bytes);
        fill_samples(samples, &self.data.gyro, &self.data.range, t_prev, t);
        samples.t_us = t;
        samples.temperature_c = None;
        let offset = self.pass_offset_us as i64;
        video.t_us = video.t_us.saturating_add_signed(offset);
        samples.shift_time(offset);
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        let m = &self.data.meta;
        let i = m.intrinsics;
        Some(camera_model(i.fx, i.fy, i.cx, i.cy, m.distortion))
    }
}
