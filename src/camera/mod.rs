//! Video backends: where camera frames come from.
//!
//! A [`VideoBackend`] yields, per camera frame, a timestamp and what the
//! camera captured ([`VideoFrame`]: a CME vector buffer, an H.264 access
//! unit or a luma plane); a flow estimator
//! ([`crate::estimation::flow::FlowEstimator`]) turns that into a motion
//! field. The application combines the two. Backends that replay or
//! simulate a whole rig (dataset replay, the simulator) also deliver the
//! gyro samples and range readings recorded with each frame.

pub mod h264file;
pub mod mmal;
pub mod replay;
pub mod v4l2;
pub mod v4l2m2m;

use std::fmt;

use crate::estimation::flow::h264::H264Stats;
use crate::estimation::flow::Payload;
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::{CameraModel, Intrinsics};
use crate::estimation::time::Micros;
use crate::estimation::{GyroSample, RangeSample};

pub use h264file::H264FileBackend;
pub use mmal::sensor::CameraSpec;
pub use mmal::CameraControls;
pub use replay::ReplayBackend;

/// The kind of data a backend captures.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PayloadKind {
    /// VideoCore CME vector buffers.
    Cme,
    /// H.264 access units.
    H264,
    /// 8-bit luma planes.
    Luma,
}

/// One captured frame. The buffer is allocated once, for the largest
/// frame the backend delivers, and refilled in place.
#[derive(Clone, Debug)]
pub struct VideoFrame {
    /// Capture time, µs (CLOCK_MONOTONIC for cameras; the recording's or
    /// the simulation's own time base for replay and simulation).
    pub t_us: Micros,
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// What `data` holds.
    pub kind: PayloadKind,
    /// The captured bytes.
    pub data: Vec<u8>,
    /// `false` when the frame carries no motion information (an intra
    /// frame, lost vectors): no estimate is made from it, and the next
    /// frame's interval starts at its time.
    pub motion: bool,
}

impl VideoFrame {
    /// An empty frame whose buffer holds `capacity` bytes.
    pub fn with_capacity(kind: PayloadKind, capacity: usize) -> Self {
        Self {
            t_us: 0,
            width: 0,
            height: 0,
            kind,
            data: Vec::with_capacity(capacity),
            motion: true,
        }
    }

    /// A frame at `t_us` without motion information.
    pub fn mark_no_motion(&mut self, t_us: Micros, width: u32, height: u32) {
        self.t_us = t_us;
        self.width = width;
        self.height = height;
        self.data.clear();
        self.motion = false;
    }

    /// Replaces the contents with `bytes` (no allocation while they fit the
    /// capacity).
    pub fn fill(&mut self, t_us: Micros, width: u32, height: u32, bytes: &[u8]) {
        self.t_us = t_us;
        self.width = width;
        self.height = height;
        self.data.clear();
        self.data.extend_from_slice(bytes);
        self.motion = true;
    }

    /// The contents as a flow estimator reads them.
    pub fn payload(&self) -> Payload<'_> {
        let (width, height) = (self.width, self.height);
        match self.kind {
            PayloadKind::Cme => Payload::Cme {
                bytes: &self.data,
                width,
                height,
            },
            PayloadKind::H264 => Payload::H264(&self.data),
            PayloadKind::Luma => Payload::Luma {
                pixels: &self.data,
                width,
                height,
            },
        }
    }
}

/// A video backend failed.
#[derive(Debug)]
pub struct SourceError(pub String);

impl fmt::Display for SourceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SourceError {}

/// What a live camera counted since the daemon started (sent as
/// NAMED_VALUE_INT with the link statistics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CameraCounters {
    /// Non-intra frames whose vector buffer never came.
    pub missing_vectors: u32,
    /// Vector buffers with no coded frame before them.
    pub unpaired_vectors: u32,
    /// Intra frames (no vectors).
    pub intra: u32,
    /// Frames (or their vectors) dropped for an unknown PTS.
    pub unknown_pts: u32,
    /// Buffers the callback dropped because its ring was full.
    pub overflows: u32,
    /// Times the camera was started again after a failure.
    pub restarts: u32,
    /// Stalls: no buffer for the stall timeout.
    pub stalls: u32,
    /// MMAL error events; frames a V4L2 driver marked as damaged.
    pub errors: u32,
    /// Frames the camera dropped (gaps in a V4L2 driver's sequence numbers).
    pub dropped: u32,
}

/// Something a camera tells the operator once (logged and sent as
/// STATUSTEXT by the daemon): the camera found, a setting it cannot do.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CameraNotice {
    /// A warning (a setting not used as given) rather than information.
    pub warning: bool,
    /// The text.
    pub text: String,
}

/// A camera, or a recording or simulation of one.
pub trait VideoBackend: Send {
    /// What the backend captures.
    fn kind(&self) -> PayloadKind;

    /// Bytes of the largest frame it delivers (to size the buffer).
    fn max_frame_bytes(&self) -> usize;

    /// Fills `video` with the next frame. Backends that carry a whole rig
    /// put the gyro samples and range readings recorded since the previous
    /// frame into `samples` (its `gyro`, `gyro_present`, `range`); cameras
    /// leave them empty. `Ok(false)` when the source has ended. Must not
    /// allocate.
    fn next(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<bool, SourceError>;

    /// The camera model of the frames, when the backend knows it better
    /// than the CAM_* parameters (simulated and recorded data).
    fn camera(&self) -> Option<CameraModel>;

    /// A live camera: its times are CLOCK_MONOTONIC already, and after an
    /// error `next` may be called again to restart it.
    fn live(&self) -> bool {
        false
    }

    /// A live camera's counters.
    fn counters(&self) -> Option<CameraCounters> {
        None
    }

    /// The next notice the camera has for the operator, if any.
    fn take_notice(&mut self) -> Option<CameraNotice> {
        None
    }

    /// What the camera found can do, once it was found.
    fn spec(&self) -> Option<&'static CameraSpec> {
        None
    }

    /// Sets exposure and white balance on the running camera (and for
    /// its later starts); backends without a camera ignore them.
    fn set_controls(&mut self, _controls: &CameraControls) -> Result<(), SourceError> {
        Ok(())
    }

    /// A hardware encoder's counters, for backends that feed one.
    fn encoder_counters(&self) -> Option<v4l2m2m::M2mCounters> {
        None
    }
}

/// What the bitstream estimator and a hardware encoder counted, for the
/// sources that have them (sent as NAMED_VALUE_INT with the link
/// statistics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StreamStats {
    /// The H.264 decoder's counts (`h264:` and `v4l2m2m:` sources).
    pub h264: Option<H264Stats>,
    /// The encoder's counts (`v4l2m2m:` sources).
    pub m2m: Option<v4l2m2m::M2mCounters>,
}

/// Puts the samples of `gyro` and `range` taken in (`t_prev`, `t`] into
/// `frame` (both slices sorted by time; at most the frame's capacity).
pub fn fill_samples(
    frame: &mut SensorFrame,
    gyro: &[GyroSample],
    range: &[RangeSample],
    t_prev: Option<Micros>,
    t: Micros,
) {
    let after = |ts: Micros| t_prev.is_none_or(|p| ts > p);
    let start = gyro.partition_point(|g| !after(g.t_us));
    frame.gyro.clear();
    frame.gyro_present = !gyro.is_empty();
    for g in gyro[start..].iter().take_while(|g| g.t_us <= t) {
        if frame.gyro.push(*g).is_err() {
            break;
        }
    }
    let start = range.partition_point(|r| !after(r.t_us));
    frame.range.clear();
    for r in range[start..].iter().take_while(|r| r.t_us <= t) {
        if frame.range.push(*r).is_err() {
            break;
        }
    }
}

/// The estimation core's camera model from the simulator's / dataset's one.
pub fn camera_model(fx: f64, fy: f64, cx: f64, cy: f64, d: [f64; 5]) -> CameraModel {
    CameraModel {
        intrinsics: Intrinsics {
            fx: fx as f32,
            fy: fy as f32,
            cx: cx as f32,
            cy: cy as f32,
        },
        distortion: d.map(|k| k as f32),
    }
}
