//! Frame sources for the daemon: a video backend (dataset replay, a
//! recorded H.264 stream, the simulated rig with the `sim` feature, a V4L2
//! camera, a V4L2 camera through a V4L2 H.264 encoder, the Raspberry Pi
//! camera with the `mmal` feature) combined with the flow estimator of
//! what it captures (CME buffers, H.264 access units or luma planes).
//!
//! A [`FrameSource`] delivers one [`SensorFrame`] per camera frame: the
//! motion field, and the gyro samples and range readings recorded with it
//! (simulated and recorded rigs), in the backend's own time base. The
//! daemon paces the source in real time and maps its times onto
//! CLOCK_MONOTONIC.

use std::path::PathBuf;
use std::time::Duration;

#[cfg(feature = "mmal")]
use crate::camera::mmal::MmalBackend;
use crate::camera::mmal::MmalOptions;
use crate::camera::v4l2::{V4l2Backend, V4l2Config};
use crate::camera::v4l2m2m::{M2mBackend, M2mConfig};
pub use crate::camera::SourceError;
use crate::camera::{
    CameraControls, CameraCounters, CameraNotice, CameraSpec, H264FileBackend, PayloadKind,
    ReplayBackend, StreamStats, VideoBackend, VideoFrame,
};
use crate::estimation::flow::h264::H264Flow;
use crate::estimation::flow::{ExpectedMotion, FlowEstimator, FlowKind};
pub use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
use crate::params::{ParamId, Params};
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

    /// A live camera: times are CLOCK_MONOTONIC already, and after an error
    /// the source may be asked again (it restarts the camera).
    fn live(&self) -> bool {
        false
    }

    /// A live camera's counters.
    fn counters(&self) -> Option<CameraCounters> {
        None
    }

    /// The next notice the camera has for the operator (the camera found,
    /// a setting it cannot do), if any.
    fn take_notice(&mut self) -> Option<CameraNotice> {
        None
    }

    /// What the camera found can do, once it was found.
    fn spec(&self) -> Option<&'static CameraSpec> {
        None
    }

    /// Sets exposure and white balance on a running camera (and for its
    /// later starts); other sources ignore them.
    fn set_controls(&mut self, _controls: &CameraControls) -> Result<(), SourceError> {
        Ok(())
    }

    /// What the bitstream estimator and a hardware encoder counted (any
    /// source, live or not).
    fn stream_stats(&self) -> StreamStats {
        StreamStats::default()
    }

    /// Passes the image motion the next frame is expected to show to the
    /// flow estimator ([`FlowEstimator::expect`]).
    fn expect(&mut self, _expected: Option<ExpectedMotion>) {}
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
        if !self.video.motion {
            frame.field.clear();
            self.flow.reset();
            return Ok(true);
        }
        self.flow
            .estimate(self.video.payload(), &mut frame.field)
            .map_err(|e| SourceError(format!("flow: {e}")))?;
        Ok(true)
    }

    fn camera(&self) -> Option<CameraModel> {
        self.backend.camera()
    }

    fn expect(&mut self, expected: Option<ExpectedMotion>) {
        self.flow.expect(expected);
    }

    fn video(&self) -> Option<&VideoFrame> {
        Some(&self.video)
    }

    fn live(&self) -> bool {
        self.backend.live()
    }

    fn counters(&self) -> Option<CameraCounters> {
        self.backend.counters()
    }

    fn take_notice(&mut self) -> Option<CameraNotice> {
        self.backend.take_notice()
    }

    fn spec(&self) -> Option<&'static CameraSpec> {
        self.backend.spec()
    }

    fn set_controls(&mut self, controls: &CameraControls) -> Result<(), SourceError> {
        self.backend.set_controls(controls)
    }

    fn stream_stats(&self) -> StreamStats {
        StreamStats {
            h264: self.flow.h264_stats(),
            m2m: self.backend.encoder_counters(),
        }
    }
}

/// The camera parameters a PARAM_SET of which is checked against the
/// camera found.
const CAMERA_CHECKED: [ParamId; 5] = [
    ParamId::CamFps,
    ParamId::CamMode,
    ParamId::ImageWidth,
    ParamId::ImageHeight,
    ParamId::CamShutter,
];

/// Checks a set of the parameter at `index`, giving `p`, against the
/// camera `spec` describes: the frame size and rate in CAM_MODE, an
/// exposure time within a frame. Other parameters pass (a value an
/// earlier source gave that the camera cannot do is clamped at the
/// camera's start, not held against unrelated sets).
pub fn camera_check(spec: &CameraSpec, index: usize, p: &Params) -> Result<(), String> {
    if !CAMERA_CHECKED.iter().any(|&id| id as usize == index) {
        return Ok(());
    }
    let (w, h) = (p.int(ParamId::ImageWidth), p.int(ParamId::ImageHeight));
    let fps = p.f32(ParamId::CamFps);
    spec.check(w as u32, h as u32, fps, p.int(ParamId::CamMode) as u32)?;
    let shutter = p.int(ParamId::CamShutter);
    let frame_us = (1e6 / f64::from(fps)) as i64;
    if shutter > frame_us {
        return Err(format!(
            "an exposure of {shutter} us is longer than a frame at {fps} fps ({frame_us} us)"
        ));
    }
    Ok(())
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
    /// `h264:FILE` — a recorded H.264 stream with its timestamps in
    /// `FILE.pts`, played once (see [`crate::camera::h264file`]).
    H264(PathBuf),
    /// `v4l2:/dev/videoN[,key=value...]` — a V4L2 capture device's luma
    /// planes, read by a CPU flow estimator (see [`V4l2Config::parse`]);
    /// unset size and rate come from the camera settings.
    V4l2(String),
    /// `v4l2m2m:/dev/videoN[,capture=/dev/videoM,key=value...]` — a V4L2
    /// capture device's frames through a V4L2 H.264 encoder, read by the
    /// bitstream-vector estimator (see [`M2mConfig::parse`]).
    V4l2m2m(String),
    /// `mmal[:width=W,height=H,fps=F]` — the Raspberry Pi camera; unset
    /// options come from the camera settings. Only in builds with the
    /// `mmal` feature.
    #[cfg(feature = "mmal")]
    Mmal(MmalOptions),
}

/// What `--source` accepts, for error messages.
const SOURCES: &str = if cfg!(feature = "sim") {
    "sim:TRAJECTORY[,key=value...], replay:DIR, h264:FILE, v4l2:/dev/videoN[,key=value...], \
     v4l2m2m:/dev/videoN[,key=value...] or mmal[:width=W,height=H,fps=F]"
} else {
    "replay:DIR, h264:FILE, v4l2:/dev/videoN[,key=value...], v4l2m2m:/dev/videoN[,key=value...] \
     or mmal[:width=W,height=H,fps=F]"
};

/// Parses the options of an `mmal` source (after `mmal:`).
fn parse_mmal(rest: &str) -> Result<SourceSpec, String> {
    let options = MmalOptions::parse(rest)?;
    #[cfg(feature = "mmal")]
    return Ok(SourceSpec::Mmal(options));
    #[cfg(not(feature = "mmal"))]
    {
        let _ = options;
        Err("mmal: this build has no camera support (built without the `mmal` feature)".into())
    }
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
        if let Some(spec) = s.strip_prefix("v4l2m2m:") {
            // The syntax now; size and rate against the settings at open.
            M2mConfig::parse(spec, 480, 480, 30.0)?;
            return Ok(Self::V4l2m2m(spec.to_string()));
        }
        if let Some(spec) = s.strip_prefix("v4l2:") {
            // The syntax now; size and rate against the settings at open.
            V4l2Config::parse(spec, 480, 480, 30.0)?;
            return Ok(Self::V4l2(spec.to_string()));
        }
        if let Some(file) = s.strip_prefix("h264:") {
            if file.is_empty() {
                return Err("h264: needs a stream file (FILE, with FILE.pts beside it)".into());
            }
            return Ok(Self::H264(PathBuf::from(file)));
        }
        if s == "mmal" {
            return parse_mmal("");
        }
        if let Some(rest) = s.strip_prefix("mmal:") {
            return parse_mmal(rest);
        }
        match s.strip_prefix("sim:") {
            #[cfg(feature = "sim")]
            Some(rest) => parse_sim(rest),
            #[cfg(not(feature = "sim"))]
            Some(_) => Err(format!("{s:?}: this build has no simulator; use {SOURCES}")),
            None => Err(format!("bad source {s:?}: expected {SOURCES}")),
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

/// Opens the source described by `spec`, its frames read by the `flow`
/// estimator: CME buffers for `cme`, luma planes for the CPU estimators
/// (the simulator renders them; a dataset needs its `luma.raw`; the MMAL
/// camera delivers CME buffers only). A recorded H.264 stream is read by
/// the bitstream-vector estimator whatever `flow` says.
pub fn open(
    spec: &SourceSpec,
    flow: FlowKind,
    camera: &CameraSettings,
) -> Result<CameraSource, SourceError> {
    let luma = flow.reads_luma();
    let (backend, (width, height)): (Box<dyn VideoBackend>, _) = match spec {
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
            let sim = SimBackend::new(&scenario)?;
            let sim = if luma { sim.with_luma() } else { sim };
            let size = sim.frame_size();
            (Box::new(sim), size)
        }
        SourceSpec::Replay(dir) => {
            let replay = ReplayBackend::open(dir)?;
            let replay = if luma { replay.with_luma()? } else { replay };
            let size = replay.frame_size();
            (Box::new(replay), size)
        }
        SourceSpec::H264(file) => {
            if luma {
                return Err(SourceError(format!(
                    "h264: a recorded stream is read by its own motion vectors, not by the \
                     {flow} estimator (use --flow cme)"
                )));
            }
            let size = (camera.width, camera.height);
            (Box::new(H264FileBackend::open(file)?), size)
        }
        SourceSpec::V4l2(spec) => {
            if !luma {
                return Err(SourceError(
                    "v4l2: the camera delivers luma planes: choose a CPU flow estimator \
                     (--flow sad or --flow lk)"
                        .into(),
                ));
            }
            let config = V4l2Config::parse(spec, camera.width, camera.height, camera.fps)
                .map_err(SourceError)?;
            let size = (config.width, config.height);
            (Box::new(V4l2Backend::new(config)), size)
        }
        SourceSpec::V4l2m2m(spec) => {
            if luma {
                return Err(SourceError(format!(
                    "v4l2m2m: the encoder's stream is read by its own motion vectors, not by \
                     the {flow} estimator (use --flow cme)"
                )));
            }
            let config = M2mConfig::parse(spec, camera.width, camera.height, camera.fps)
                .map_err(SourceError)?;
            let size = (config.capture.width, config.capture.height);
            (Box::new(M2mBackend::new(config)), size)
        }
        #[cfg(feature = "mmal")]
        SourceSpec::Mmal(options) => {
            if luma {
                return Err(SourceError(format!(
                    "mmal: the camera delivers CME vectors only, not the luma planes \
                     the {flow} estimator reads (use --flow cme)"
                )));
            }
            let mut config = options
                .resolve(camera.width, camera.height, camera.fps)
                .map_err(SourceError)?;
            config.mode = camera.mode;
            config.controls = camera.controls;
            config.orientation = camera.orientation;
            config.lens = camera.lens;
            config.focal_set = camera.focal_set;
            config.centre_set = camera.centre_set;
            let size = (config.width, config.height);
            (Box::new(MmalBackend::new(config)), size)
        }
    };
    let estimator: Box<dyn FlowEstimator> = match backend.kind() {
        PayloadKind::H264 => Box::new(H264Flow::new()),
        PayloadKind::Cme | PayloadKind::Luma => flow
            .create(width, height, camera.max_sad)
            .map_err(|e| SourceError(format!("flow {flow}: {e}")))?,
    };
    Ok(CameraSource::new(backend, estimator))
}

/// Delays between attempts to restart a live camera: doubling from `min`
/// to `max`, back to `min` after a frame came.
#[derive(Clone, Copy, Debug)]
pub struct Backoff {
    min: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    /// 0.5 s doubling up to 30 s.
    pub const CAMERA: Self = Self::new(Duration::from_millis(500), Duration::from_secs(30));

    /// Delays from `min` to `max`.
    pub const fn new(min: Duration, max: Duration) -> Self {
        Self {
            min,
            max,
            next: min,
        }
    }

    /// The delay before the next attempt after a failure.
    pub fn failed(&mut self) -> Duration {
        let d = self.next;
        self.next = (d * 2).min(self.max);
        d
    }

    /// A frame came: the next failure waits `min` again.
    pub fn succeeded(&mut self) {
        self.next = self.min;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::flow::cme::CmeFlow;

    #[test]
    fn parses_replay_sources() {
        assert_eq!(
            "replay:/data/set".parse::<SourceSpec>(),
            Ok(SourceSpec::Replay("/data/set".into()))
        );
        assert_eq!(
            "h264:/rec/flight.h264".parse::<SourceSpec>(),
            Ok(SourceSpec::H264("/rec/flight.h264".into()))
        );
        for bad in ["replay:", "h264:", "cam"] {
            assert!(bad.parse::<SourceSpec>().is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn v4l2_sources_are_read_by_a_cpu_estimator_and_opened_at_the_first_frame() {
        let spec: SourceSpec = "v4l2:/dev/no-such-video,fps=60".parse().unwrap();
        assert_eq!(spec, SourceSpec::V4l2("/dev/no-such-video,fps=60".into()));
        let e = "v4l2:/dev/video0,iso=100"
            .parse::<SourceSpec>()
            .unwrap_err();
        assert!(e.contains("unknown key"), "{e}");
        assert!("v4l2:"
            .parse::<SourceSpec>()
            .unwrap_err()
            .contains("no device"));
        let camera = crate::app::settings::Settings::from_params(&Default::default()).camera;
        let e = open(&spec, FlowKind::Cme, &camera).err().unwrap();
        assert!(e.0.contains("--flow sad"), "{e}");
        let mut source = open(&spec, FlowKind::Sad, &camera).expect("opened lazily");
        assert!(source.live());
        let mut frame = SensorFrame::boxed();
        let e = source.next_frame(&mut frame).unwrap_err();
        assert!(e.0.contains("/dev/no-such-video"), "{e}");
    }

    #[test]
    fn v4l2m2m_sources_are_read_by_their_vectors_and_opened_at_the_first_frame() {
        let spec: SourceSpec = "v4l2m2m:/dev/no-such-encoder,capture=/dev/no-such-video"
            .parse()
            .unwrap();
        let SourceSpec::V4l2m2m(text) = &spec else {
            panic!("{spec:?}");
        };
        assert_eq!(text, "/dev/no-such-encoder,capture=/dev/no-such-video");
        let e = "v4l2m2m:/dev/video11,gop=0"
            .parse::<SourceSpec>()
            .unwrap_err();
        assert!(e.contains("gop"), "{e}");
        let camera = crate::app::settings::Settings::from_params(&Default::default()).camera;
        let e = open(&spec, FlowKind::Sad, &camera).err().unwrap();
        assert!(e.0.contains("--flow cme"), "{e}");
        let mut source = open(&spec, FlowKind::Cme, &camera).expect("opened lazily");
        assert!(source.live());
        let mut frame = SensorFrame::boxed();
        let e = source.next_frame(&mut frame).unwrap_err();
        assert!(e.0.contains("/dev/no-such-encoder"), "{e}");
    }

    #[test]
    fn bad_mmal_options_are_named_in_every_build() {
        let e = "mmal:width=640,iso=100".parse::<SourceSpec>().unwrap_err();
        assert!(e.contains("iso"), "{e}");
        let e = "cam".parse::<SourceSpec>().unwrap_err();
        assert!(e.contains("mmal[:"), "{e}");
    }

    #[cfg(feature = "mmal")]
    #[test]
    fn parses_mmal_sources() {
        assert_eq!(
            "mmal".parse::<SourceSpec>(),
            Ok(SourceSpec::Mmal(MmalOptions::default()))
        );
        assert_eq!(
            "mmal:fps=60,width=640,height=480".parse::<SourceSpec>(),
            Ok(SourceSpec::Mmal(MmalOptions {
                width: Some(640),
                height: Some(480),
                fps: Some(60.0)
            }))
        );
    }

    #[cfg(not(feature = "mmal"))]
    #[test]
    fn mmal_sources_need_the_feature() {
        for spec in ["mmal", "mmal:fps=60"] {
            let e = spec.parse::<SourceSpec>().unwrap_err();
            assert!(e.contains("`mmal` feature"), "{e}");
        }
    }

    #[test]
    fn camera_sets_are_checked_against_the_camera_found() {
        use crate::camera::mmal::sensor::{IMX219, OV5647};
        let idx = |id: ParamId| id as usize;
        let mut p = Params::default();
        assert_eq!(camera_check(&OV5647, idx(ParamId::CamFps), &p), Ok(()));
        p.set(idx(ParamId::CamMode), 7.0).unwrap();
        let e = camera_check(&OV5647, idx(ParamId::CamMode), &p).unwrap_err();
        assert!(
            e.contains("OV5647") && e.contains("mode 7") && e.contains("30 fps"),
            "{e}"
        );
        assert!(
            camera_check(&OV5647, idx(ParamId::SysId), &p).is_ok(),
            "unrelated sets pass"
        );
        p.set(idx(ParamId::CamFps), 90.0).unwrap();
        assert_eq!(camera_check(&OV5647, idx(ParamId::CamFps), &p), Ok(()));
        assert_eq!(camera_check(&IMX219, idx(ParamId::CamFps), &p), Ok(()));
        p.set(idx(ParamId::CamShutter), 20_000.0).unwrap();
        let e = camera_check(&IMX219, idx(ParamId::CamShutter), &p).unwrap_err();
        assert!(
            e.contains("longer than a frame at 90 fps (11111 us)"),
            "{e}"
        );
    }

    #[test]
    fn backoff_doubles_to_its_limit_and_resets() {
        let ms = Duration::from_millis;
        let mut b = Backoff::new(ms(100), ms(350));
        let delays: Vec<_> = (0..4).map(|_| b.failed()).collect();
        assert_eq!(delays, [ms(100), ms(200), ms(350), ms(350)]);
        b.succeeded();
        assert_eq!(b.failed(), ms(100));
    }

    /// A backend that delivers one CME frame with motion and one without.
    struct TwoFrames(u32);

    impl VideoBackend for TwoFrames {
        fn kind(&self) -> crate::camera::PayloadKind {
            crate::camera::PayloadKind::Cme
        }
        fn max_frame_bytes(&self) -> usize {
            crate::estimation::flow::cme::frame_bytes(64, 32)
        }
        fn next(
            &mut self,
            video: &mut VideoFrame,
            _: &mut SensorFrame,
        ) -> Result<bool, SourceError> {
            self.0 += 1;
            let t = u64::from(self.0) * 1000;
            if self.0 == 2 {
                video.mark_no_motion(t, 64, 32);
            } else {
                video.fill(t, 64, 32, &vec![2; self.max_frame_bytes()]);
            }
            Ok(true)
        }
        fn camera(&self) -> Option<CameraModel> {
            None
        }
    }

    #[test]
    fn frames_without_motion_give_an_empty_field_and_skip_the_estimator() {
        let mut source =
            CameraSource::new(Box::new(TwoFrames(0)), Box::new(CmeFlow::new(u16::MAX)));
        let mut frame = SensorFrame::boxed();
        for _ in 0..3 {
            source.next_frame(&mut frame).unwrap();
        }
        // Frame 3 follows a frame without motion: the estimator saw only
        // frames 1 and 3, so 3 is not its first buffer and has vectors.
        assert_eq!(frame.t_us, 3000);
        assert!(!frame.field.vectors.is_empty());
        let mut source =
            CameraSource::new(Box::new(TwoFrames(0)), Box::new(CmeFlow::new(u16::MAX)));
        source.next_frame(&mut frame).unwrap();
        source.next_frame(&mut frame).unwrap();
        assert_eq!(frame.t_us, 2000);
        assert!(frame.field.vectors.is_empty());
        assert!(!source.live());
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
