//! A recorded dataset as a video backend, played in a loop.

use std::path::Path;

use super::{camera_model, fill_samples, PayloadKind, SourceError, VideoBackend, VideoFrame};
use crate::dataset::Dataset;
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
use crate::estimation::time::Micros;

/// Latest time a replay delivers, µs: the daemon maps source times onto
/// the monotonic clock in signed microseconds.
pub const MAX_T_US: Micros = i64::MAX as Micros;

/// Plays `vectors.imv` (or `luma.raw`), `gyro.csv` and `range.csv` of a
/// dataset frame by frame. At the end it starts again, with times continuing (the first
/// frame of each pass carries no vectors, like a camera restart). Times
/// stay at or below [`MAX_T_US`]: a frame that would be later ends the
/// source.
pub struct ReplayBackend {
    data: Dataset,
    index: usize,
    /// Added to the dataset's times in the current pass.
    pass_offset_us: Micros,
    /// What it delivers: CME buffers or luma planes.
    kind: PayloadKind,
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
            kind: PayloadKind::Cme,
        })
    }

    /// Delivers the dataset's luma planes (`luma.raw`) instead of its CME
    /// buffers; an error if it has none.
    pub fn with_luma(mut self) -> Result<Self, SourceError> {
        if self.data.luma.is_empty() {
            return Err(SourceError(format!(
                "replay: the dataset has no {} (luma planes; `piflow sim --luma` writes them)",
                crate::dataset::LUMA_FILE
            )));
        }
        self.kind = PayloadKind::Luma;
        Ok(self)
    }

    /// Frame width and height.
    pub fn frame_size(&self) -> (u32, u32) {
        (self.data.meta.width, self.data.meta.height)
    }

    /// Length of one pass including one frame interval, µs; `None` past
    /// the clock's range.
    fn pass_length_us(&self) -> Option<Micros> {
        let t = &self.data.frame_times;
        let interval = (1e6 / self.data.meta.fps.max(1.0) as f64) as Micros;
        (t[t.len() - 1] - t[0]).checked_add(interval)
    }
}

impl VideoBackend for ReplayBackend {
    fn kind(&self) -> PayloadKind {
        self.kind
    }

    fn max_frame_bytes(&self) -> usize {
        match self.kind {
            PayloadKind::Luma => self.data.meta.luma_frame_bytes(),
            _ => self.data.meta.cme_frame_bytes(),
        }
    }

    fn next(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<bool, SourceError> {
        if self.index >= self.data.frame_times.len() {
            let next_pass = self.pass_length_us();
            let Some(offset) = next_pass.and_then(|l| self.pass_offset_us.checked_add(l)) else {
                return Ok(false);
            };
            self.index = 0;
            self.pass_offset_us = offset;
        }
        let i = self.index;
        let t = self.data.frame_times[i];
        let Some(t_out) = t
            .checked_add(self.pass_offset_us)
            .filter(|&t| t <= MAX_T_US)
        else {
            return Ok(false);
        };
        self.index += 1;
        let t_prev = i.checked_sub(1).map(|p| self.data.frame_times[p]);
        let bytes = match self.kind {
            PayloadKind::Luma => self.data.luma_frame(i),
            _ => self.data.cme_frame(i),
        }
        .ok_or_else(|| SourceError(format!("replay: frame {i} missing")))?;
        let (width, height) = (self.data.meta.width, self.data.meta.height);
        video.fill(t, width, height, bytes);
        // A new pass's first plane does not follow the last one (CME
        // buffers carry that themselves: the first is all zero).
        let new_pass = i == 0 && self.pass_offset_us > 0 && self.kind == PayloadKind::Luma;
        if new_pass || !self.data.motion.get(i).copied().unwrap_or(true) {
            video.mark_no_motion(t, width, height);
        }
        fill_samples(samples, &self.data.gyro, &self.data.range, t_prev, t);
        samples.t_us = t;
        samples.temperature_c = None;
        video.t_us = t_out;
        // Exact: the offset is at most t_out, itself at most i64::MAX.
        samples.shift_time(self.pass_offset_us as i64);
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        let m = &self.data.meta;
        let i = m.intrinsics;
        Some(camera_model(i.fx, i.fy, i.cx, i.cy, m.distortion))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::PayloadKind;
    use crate::dataset::{Intrinsics, Meta};

    /// A dataset of 16×16 frames (8-byte CME buffers) at `times`.
    fn dataset(times: &[Micros]) -> Dataset {
        let meta = Meta {
            format_version: crate::dataset::FORMAT_VERSION,
            width: 16,
            height: 16,
            fps: 30.0,
            frames: times.len() as u32,
            intrinsics: Intrinsics {
                fx: 20.0,
                fy: 20.0,
                cx: 7.5,
                cy: 7.5,
            },
            distortion: [0.0; 5],
            scenario: None,
            live: false,
        };
        Dataset {
            imv: vec![0; times.len() * meta.cme_frame_bytes()],
            meta,
            frame_times: times.to_vec(),
            motion: vec![true; times.len()],
            gyro: Vec::new(),
            range: Vec::new(),
            truth: Vec::new(),
            luma: Vec::new(),
        }
    }

    /// The times of the first `n` frames played, until the source ends.
    fn played(data: Dataset, n: usize) -> Vec<Micros> {
        let mut backend = ReplayBackend::new(data).expect("frames");
        let mut video = VideoFrame::with_capacity(PayloadKind::Cme, backend.max_frame_bytes());
        let mut samples = SensorFrame::boxed();
        let mut times = Vec::new();
        while times.len() < n && backend.next(&mut video, &mut samples).expect("replay") {
            times.push(video.t_us);
        }
        times
    }

    #[test]
    fn a_frame_recorded_without_motion_is_delivered_without_motion() {
        let mut data = dataset(&[1_000, 2_000, 3_000]);
        data.motion[1] = false;
        let mut backend = ReplayBackend::new(data).expect("frames");
        let mut video = VideoFrame::with_capacity(PayloadKind::Cme, backend.max_frame_bytes());
        let mut samples = SensorFrame::boxed();
        let mut seen = Vec::new();
        for _ in 0..3 {
            assert!(backend.next(&mut video, &mut samples).expect("replay"));
            seen.push((video.t_us, video.motion));
        }
        assert_eq!(seen, [(1_000, true), (2_000, false), (3_000, true)]);
    }

    #[test]
    fn passes_follow_each_other() {
        assert_eq!(
            played(dataset(&[1_000, 2_000]), 5),
            [1_000, 2_000, 35_333, 36_333, 69_666]
        );
    }

    #[test]
    fn time_never_runs_backwards_and_ends_before_it_would_overflow() {
        // Times this far out are no recording, but a dataset from outside
        // can hold them: the replay ends rather than wrap its clock.
        let late = i64::MAX as Micros / 2;
        let times = played(dataset(&[0, late]), 10);
        assert!(times.windows(2).all(|w| w[0] < w[1]), "{times:?}");
        assert!(times.iter().all(|&t| t <= i64::MAX as Micros), "{times:?}");
        assert_eq!(
            times,
            [0, late, late + 33_333],
            "the next frame is past i64::MAX"
        );
        assert!(played(dataset(&[u64::MAX - 1, u64::MAX]), 10).is_empty());
    }
}
