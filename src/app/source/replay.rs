//! A recorded dataset as a frame source, played in a loop.

use std::path::Path;

use super::{camera_model, FrameSource, SensorFrame, SourceError};
use crate::dataset::Dataset;
use crate::estimation::flow::cme::{self, CmeFrame};
use crate::estimation::motion::camera::CameraModel;
use crate::estimation::time::Micros;

/// Plays `vectors.imv`, `gyro.csv` and `range.csv` of a dataset frame by
/// frame. At the end it starts again, with times continuing (the first
/// frame of each pass carries no vectors, like a camera restart).
pub struct ReplaySource {
    data: Dataset,
    max_sad: u16,
    index: usize,
    /// Added to the dataset's times in the current pass.
    pass_offset_us: Micros,
}

impl ReplaySource {
    /// Loads the dataset in `dir`.
    pub fn open(dir: &Path, max_sad: u16) -> Result<Self, SourceError> {
        let data = Dataset::load(dir).map_err(|e| SourceError(format!("replay: {e}")))?;
        if data.frame_times.is_empty() {
            return Err(SourceError(format!(
                "replay: {} has no frames",
                dir.display()
            )));
        }
        Ok(Self {
            data,
            max_sad,
            index: 0,
            pass_offset_us: 0,
        })
    }

    /// Length of one pass including one frame interval, µs.
    fn pass_length_us(&self) -> Micros {
        let t = &self.data.frame_times;
        let first = t[0];
        let last = t[t.len() - 1];
        let interval = (1e6 / self.data.meta.fps.max(1.0) as f64) as Micros;
        last - first + interval
    }
}

impl FrameSource for ReplaySource {
    fn next_frame(&mut self, frame: &mut SensorFrame) -> Result<bool, SourceError> {
        if self.index >= self.data.frame_times.len() {
            self.index = 0;
            self.pass_offset_us += self.pass_length_us();
        }
        let i = self.index;
        self.index += 1;
        let meta = &self.data.meta;
        let t = self.data.frame_times[i];
        let t_prev = if i == 0 {
            0
        } else {
            self.data.frame_times[i - 1]
        };
        let bytes = self
            .data
            .cme_frame(i)
            .ok_or_else(|| SourceError(format!("replay: frame {i} missing")))?;
        let buffer = CmeFrame::parse(bytes, meta.width, meta.height)
            .map_err(|e| SourceError(format!("replay frame {i}: {e}")))?;
        cme::select(&buffer, self.max_sad, &mut frame.field);
        let within = |ts: Micros| ts > t_prev && ts <= t;
        let gyro = &self.data.gyro;
        let start = gyro.partition_point(|g| g.t_us <= t_prev);
        frame.gyro.clear();
        frame.gyro_present = !gyro.is_empty();
        for g in gyro[start..].iter().take_while(|g| within(g.t_us)) {
            if frame.gyro.push(*g).is_err() {
                break;
            }
        }
        let range = &self.data.range;
        let start = range.partition_point(|r| r.t_us <= t_prev);
        frame.range.clear();
        for r in range[start..].iter().take_while(|r| within(r.t_us)) {
            if frame.range.push(*r).is_err() {
                break;
            }
        }
        frame.t_us = t;
        frame.temperature_c = None;
        frame.shift_time(self.pass_offset_us as i64);
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        let m = &self.data.meta;
        let i = m.intrinsics;
        Some(camera_model(i.fx, i.fy, i.cx, i.cy, m.distortion))
    }
}
