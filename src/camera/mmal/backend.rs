//! The MMAL camera as a video backend (feature `mmal`).
//!
//! Graph: camera output[1] (video) → encoder input (tunnelled), camera
//! output[0] (preview) → null sink (the camera's exposure control runs
//! only with the preview port connected), encoder output[0] → our buffer
//! callback. The callback runs on a VideoCore thread: it copies coded
//! frame ends and vector buffers into the ring and returns the buffer.

use std::ffi::{c_void, CStr};
use std::ptr;

use super::ffi::*;
use super::pairing::{classify, BufferKind, FLAG_FRAME_END};
use super::ring::{ring, Alarm, Producer};
use super::sensor::{spec_for, CameraSpec, SensorMode};
use super::stream::{CmeStream, StreamCounts, StreamError};
use super::{CameraControls, Exposure, MmalConfig, CLOCK_REFRESH, START_TIMEOUT};
use crate::camera::{
    CameraCounters, CameraNotice, PayloadKind, SourceError, VideoBackend, VideoFrame,
};
use crate::estimation::frame::SensorFrame;
use crate::estimation::motion::camera::CameraModel;
use crate::platform::clock::monotonic_us;

/// Slots of the ring between the callback and the frame thread.
const RING_SLOTS: usize = 16;
/// Encoder bit rate (only the vectors are used; the bitstream is dropped).
const BITRATE: u32 = 2_000_000;
/// Frames between intra frames: long enough never to come in a flight
/// (the special values 0 and −1 are avoided: their meaning has varied
/// between firmware versions).
const INTRA_PERIOD: u32 = 1 << 30;
/// Frames the camera keeps for preview and video.
const CAMERA_FRAMES: u32 = 3;

/// The Raspberry Pi camera's H.264 encoder vectors as CME buffers, timed
/// on CLOCK_MONOTONIC. Opens the camera on the first frame asked for and
/// again after a failure, so the application's retry reopens it.
pub struct MmalBackend {
    config: MmalConfig,
    pipeline: Option<Box<Pipeline>>,
    /// Times the camera was started.
    pub starts: u32,
    /// The camera found at the last start, as it runs.
    running: Option<Running>,
    /// Counts of the pipelines torn down.
    past: CameraCounters,
    /// Notices not yet taken by the daemon.
    notices: Vec<CameraNotice>,
    /// The camera found at the last start that was reported.
    reported: Option<String>,
}

/// The camera found and how it runs.
#[derive(Clone, Debug)]
struct Running {
    spec: &'static CameraSpec,
    /// The configuration the camera runs (a value it cannot do clamped).
    config: MmalConfig,
    mode: Option<SensorMode>,
}

impl MmalBackend {
    /// A backend for `config`; touches no hardware yet.
    pub fn new(config: MmalConfig) -> Self {
        Self {
            config,
            pipeline: None,
            starts: 0,
            running: None,
            past: CameraCounters::default(),
            notices: Vec::new(),
            reported: None,
        }
    }

    /// Opens the graph, reporting the camera found (once, unless it
    /// changes) and any setting it cannot do.
    fn start(&mut self) -> Result<(), SourceError> {
        self.starts += 1;
        if self.starts > 1 {
            self.past.restarts += 1;
        }
        let (pipeline, found) = Pipeline::open(&self.config)?;
        let (running, warnings) = resolve(&self.config, found.spec);
        let text = describe(&found, &running);
        if self.reported.as_deref() != Some(text.as_str()) {
            log::info!("{text}");
            self.notices.push(CameraNotice {
                warning: false,
                text: text.clone(),
            });
            self.reported = Some(text);
        }
        for w in warnings {
            self.notices.push(CameraNotice {
                warning: true,
                text: w,
            });
        }
        let mut pipeline = pipeline;
        // SAFETY: the graph was just built; the camera exists.
        unsafe { pipeline.configure_and_start(&running)? };
        self.running = Some(running);
        self.pipeline = Some(pipeline);
        Ok(())
    }

    /// Tears the graph down, keeping its counts.
    fn stop(&mut self) -> StreamCounts {
        let counts = self
            .pipeline
            .as_ref()
            .map(|p| p.stream.counts())
            .unwrap_or_default();
        add(&mut self.past, &counts);
        self.pipeline = None;
        counts
    }
}

/// Adds a pipeline's counts to `total`.
fn add(total: &mut CameraCounters, c: &StreamCounts) {
    total.missing_vectors += c.pairing.missing_vectors;
    total.unpaired_vectors += c.pairing.unpaired_vectors;
    total.intra += c.pairing.intra;
    total.unknown_pts += c.pairing.unknown_pts;
    total.overflows += c.overflows;
}

/// The configuration the camera found runs: the rate and mode checked
/// against its table and, where it cannot do them, clamped to the
/// nearest it can (each clamp a warning); the exposure time at most one
/// frame interval.
fn resolve(config: &MmalConfig, spec: &'static CameraSpec) -> (Running, Vec<String>) {
    let mut warnings = Vec::new();
    let mut run = *config;
    let choice = match spec.check(run.width, run.height, run.fps, run.mode) {
        Ok(c) => c,
        Err(e) => {
            let (fps, mode) = spec.nearest(run.width, run.height, run.fps, run.mode);
            warnings.push(format!(
                "camera: {e}: running CAM_MODE {mode} at {fps} fps instead"
            ));
            run.fps = fps;
            run.mode = mode;
            // `nearest` returns what `check` accepts.
            spec.check(run.width, run.height, fps, mode)
                .unwrap_or(super::sensor::ModeChoice { mode: None, fps })
        }
    };
    warnings.extend(clamp_shutter(&mut run));
    let running = Running {
        spec,
        config: run,
        mode: choice.mode,
    };
    (running, warnings)
}

/// Cuts an exposure time longer than a frame to one frame; the warning
/// saying so.
fn clamp_shutter(run: &mut MmalConfig) -> Option<String> {
    let frame_us = (1e6 / run.fps) as u32;
    if run.controls.shutter_us <= frame_us {
        return None;
    }
    let text = format!(
        "camera: CAM_SHUTTER {} us is longer than a frame at {} fps: {frame_us} us",
        run.controls.shutter_us, run.fps
    );
    run.controls.shutter_us = frame_us;
    Some(text)
}

/// "camera: IMX219 (v2), 3280x2464, mode 4 (…), 480x480 at 30 fps".
fn describe(found: &Found, run: &Running) -> String {
    let c = &run.config;
    let mode = match &run.mode {
        Some(m) => m.to_string(),
        None => "mode chosen by the firmware".into(),
    };
    let name = match run.spec.sensor {
        super::sensor::Sensor::Unknown => format!(
            "unknown sensor {:?} (at most {} fps, no mode table, focal length from CAM_FX/CAM_FY)",
            found.name, run.spec.max_fps
        ),
        _ => run.spec.label.to_string(),
    };
    format!(
        "camera: {name}, {}x{}, {mode}, {}x{} at {} fps",
        found.max_width, found.max_height, c.width, c.height, c.fps
    )
}

impl VideoBackend for MmalBackend {
    fn kind(&self) -> PayloadKind {
        PayloadKind::Cme
    }

    fn max_frame_bytes(&self) -> usize {
        self.config.frame_bytes()
    }

    fn next(
        &mut self,
        video: &mut VideoFrame,
        samples: &mut SensorFrame,
    ) -> Result<bool, SourceError> {
        samples.clear_samples();
        if self.pipeline.is_none() {
            self.start()?;
        }
        let stall = match &self.running {
            Some(r) => r.config.stall_timeout(),
            None => self.config.stall_timeout(),
        };
        let Some(pipeline) = self.pipeline.as_mut() else {
            return Err(SourceError("mmal: camera not started".into()));
        };
        pipeline.refresh_clock();
        let timeout = if pipeline.delivered == 0 {
            START_TIMEOUT
        } else {
            stall
        };
        let error = match pipeline.stream.next(video, timeout) {
            Ok(()) => {
                pipeline.delivered += 1;
                return Ok(true);
            }
            Err(e) => e,
        };
        let counts = self.stop();
        Err(SourceError(match error {
            StreamError::Stall(d) => {
                self.past.stalls += 1;
                format!(
                    "mmal: no buffer from the encoder for {} ms; camera stopped \
                     for a restart ({counts:?})",
                    d.as_millis()
                )
            }
            StreamError::Event(status) => {
                self.past.errors += 1;
                format!(
                    "mmal: camera error event: {} ({status}); camera stopped for a restart",
                    status_text(status)
                )
            }
        }))
    }

    fn camera(&self) -> Option<CameraModel> {
        let run = self.running.as_ref()?;
        let c = &run.config;
        let mut model = c.lens;
        if !c.centre_set {
            model.intrinsics.cx = (c.width as f32 - 1.0) * 0.5;
            model.intrinsics.cy = (c.height as f32 - 1.0) * 0.5;
        }
        if !c.focal_set {
            let f = run.spec.focal_px(run.mode.as_ref()?, c.width, c.height)?;
            model.intrinsics.fx = f;
            model.intrinsics.fy = f;
        }
        Some(model)
    }

    fn live(&self) -> bool {
        true
    }

    fn counters(&self) -> Option<CameraCounters> {
        let mut total = self.past;
        if let Some(p) = &self.pipeline {
            add(&mut total, &p.stream.counts());
        }
        Some(total)
    }

    fn spec(&self) -> Option<&'static CameraSpec> {
        self.running.as_ref().map(|r| r.spec)
    }

    fn set_controls(&mut self, controls: &CameraControls) -> Result<(), SourceError> {
        self.config.controls = *controls;
        let Some(running) = &self.running else {
            return Ok(());
        };
        let mut run = running.clone();
        run.config.controls = *controls;
        if let Some(text) = clamp_shutter(&mut run.config) {
            self.notices.push(CameraNotice {
                warning: true,
                text,
            });
        }
        let Some(pipeline) = self.pipeline.as_mut() else {
            return Ok(());
        };
        // SAFETY: the pipeline's camera is live while the pipeline exists.
        unsafe { pipeline.set_controls(&run) }?;
        self.running = Some(run);
        Ok(())
    }

    fn take_notice(&mut self) -> Option<CameraNotice> {
        if self.notices.is_empty() {
            None
        } else {
            Some(self.notices.remove(0))
        }
    }
}

/// The camera `vc.camera_info` reports.
#[derive(Clone, Debug)]
struct Found {
    name: String,
    max_width: u32,
    max_height: u32,
    spec: &'static CameraSpec,
}

/// What the encoder's buffer callback works with (reached through the
/// port's `userdata`; only the callback touches it while the port is
/// enabled).
struct Callback {
    tx: Producer,
    pool: *mut MMAL_POOL_T,
    alarm: Alarm,
}

/// The running component graph. Fields are null until created; `Drop`
/// tears down what exists, in order.
struct Pipeline {
    vc: bool,
    camera: *mut MMAL_COMPONENT_T,
    sink: *mut MMAL_COMPONENT_T,
    encoder: *mut MMAL_COMPONENT_T,
    preview: *mut MMAL_CONNECTION_T,
    video: *mut MMAL_CONNECTION_T,
    pool: *mut MMAL_POOL_T,
    output_enabled: bool,
    control_enabled: bool,
    capturing: bool,
    callback: Box<Callback>,
    /// The camera control port's callback state (its `userdata`).
    control_alarm: Box<Alarm>,
    stream: CmeStream,
    /// Frames delivered since the start.
    delivered: u64,
}

// SAFETY: MMAL handles may be used from any thread; the pipeline is owned
// by one thread at a time (the frame thread), and the callback's state is
// reached only through the port while it is enabled.
unsafe impl Send for Pipeline {}

/// `Err` naming `what` unless `status` is MMAL_SUCCESS.
fn check(status: MMAL_STATUS_T, what: &str) -> Result<(), SourceError> {
    if status == MMAL_SUCCESS {
        return Ok(());
    }
    // SAFETY: mmal_status_to_string returns a static string.
    let text = unsafe {
        let s = mmal_status_to_string(status);
        if s.is_null() {
            "unknown status".into()
        } else {
            CStr::from_ptr(s).to_string_lossy()
        }
    };
    Err(SourceError(format!("mmal: {what}: {text} ({status})")))
}

/// MMAL's text for `status`.
fn status_text(status: MMAL_STATUS_T) -> String {
    // SAFETY: mmal_status_to_string returns a static string or null.
    unsafe {
        let s = mmal_status_to_string(status);
        if s.is_null() {
            "unknown status".into()
        } else {
            CStr::from_ptr(s).to_string_lossy().into_owned()
        }
    }
}

/// Output port `i` of `c`, if it has one.
///
/// # Safety
/// `c` is a live component.
unsafe fn output(c: *mut MMAL_COMPONENT_T, i: usize) -> Option<*mut MMAL_PORT_T> {
    ((*c).output_num as usize > i).then(|| *(*c).output.add(i))
}

/// Input port 0 of `c`, if it has one.
///
/// # Safety
/// `c` is a live component.
unsafe fn input(c: *mut MMAL_COMPONENT_T) -> Option<*mut MMAL_PORT_T> {
    ((*c).input_num > 0).then(|| *(*c).input)
}

/// Sets a parameter held in `param` (whose header is filled in).
///
/// # Safety
/// `port` is a live port.
unsafe fn set<T>(port: *mut MMAL_PORT_T, param: &T, what: &str) -> Result<(), SourceError> {
    check(
        mmal_port_parameter_set(port, (param as *const T).cast()),
        what,
    )
}

/// Sets a boolean parameter.
///
/// # Safety
/// `port` is a live port.
unsafe fn set_bool(
    port: *mut MMAL_PORT_T,
    id: u32,
    on: bool,
    what: &str,
) -> Result<(), SourceError> {
    let p = MMAL_PARAMETER_BOOLEAN_T {
        hdr: MMAL_PARAMETER_HEADER_T::of::<MMAL_PARAMETER_BOOLEAN_T>(id),
        enable: on as MMAL_BOOL_T,
    };
    set(port, &p, what)
}

/// Sets a `MMAL_PARAMETER_UINT32_T` parameter.
///
/// # Safety
/// `port` is a live port.
unsafe fn set_u32(
    port: *mut MMAL_PORT_T,
    id: u32,
    value: u32,
    what: &str,
) -> Result<(), SourceError> {
    let p = MMAL_PARAMETER_UINT32_T {
        hdr: MMAL_PARAMETER_HEADER_T::of::<MMAL_PARAMETER_UINT32_T>(id),
        value,
    };
    set(port, &p, what)
}

/// Sets a parameter of the `MMAL_PARAMETER_INT32_T` layout (also the
/// one-enum parameters: exposure mode, AWB mode, mirror).
///
/// # Safety
/// `port` is a live port.
unsafe fn set_u32_as_i32(
    port: *mut MMAL_PORT_T,
    id: u32,
    value: u32,
    what: &str,
) -> Result<(), SourceError> {
    let p = MMAL_PARAMETER_INT32_T {
        hdr: MMAL_PARAMETER_HEADER_T::of::<MMAL_PARAMETER_INT32_T>(id),
        value: value as i32,
    };
    set(port, &p, what)
}

/// Asks `vc.camera_info` which camera is connected.
///
/// # Safety
/// The VideoCore service is up.
unsafe fn detect() -> Result<Found, SourceError> {
    let mut info_c: *mut MMAL_COMPONENT_T = ptr::null_mut();
    check(
        mmal_component_create(CAMERA_INFO.as_ptr(), &mut info_c),
        "vc.camera_info (a firmware without the camera stack: start_x.elf)",
    )?;
    let mut info: MMAL_PARAMETER_CAMERA_INFO_T = std::mem::zeroed();
    info.hdr =
        MMAL_PARAMETER_HEADER_T::of::<MMAL_PARAMETER_CAMERA_INFO_T>(MMAL_PARAMETER_CAMERA_INFO);
    let status = mmal_port_parameter_get((*info_c).control, &mut info.hdr);
    mmal_component_destroy(info_c);
    check(status, "reading the camera information")?;
    if info.num_cameras == 0 {
        return Err(SourceError(
            "mmal: no camera found (vc.camera_info reports none: check the ribbon cable \
             and start_x=1)"
                .into(),
        ));
    }
    let cam = &info.cameras[0];
    let bytes: Vec<u8> = cam
        .camera_name
        .iter()
        .take_while(|&&c| c != 0)
        .map(|&c| c as u8)
        .collect();
    let name = String::from_utf8_lossy(&bytes).into_owned();
    Ok(Found {
        spec: spec_for(&name),
        name,
        max_width: cam.max_width,
        max_height: cam.max_height,
    })
}

/// The camera control port's callback (a VideoCore thread): an error
/// event raises the ring's alarm with its status. Every event buffer
/// goes back to MMAL.
unsafe extern "C" fn control_event(port: *mut MMAL_PORT_T, buffer: *mut MMAL_BUFFER_HEADER_T) {
    let alarm = (*port).userdata.cast::<Alarm>();
    if !alarm.is_null() {
        raise_if_error(&*alarm, buffer);
    }
    mmal_buffer_header_release(buffer);
}

/// Raises `alarm` when `buffer` is an MMAL_EVENT_ERROR (its data the
/// status).
///
/// # Safety
/// `buffer` is a live buffer header.
unsafe fn raise_if_error(alarm: &Alarm, buffer: *mut MMAL_BUFFER_HEADER_T) {
    let b = &*buffer;
    if b.cmd != MMAL_EVENT_ERROR {
        return;
    }
    let status = if !b.data.is_null() && b.length as usize >= 4 {
        ptr::read_unaligned(b.data.add(b.offset as usize).cast::<u32>())
    } else {
        0
    };
    alarm.raise(status);
}

impl Pipeline {
    /// Starts the VideoCore service and finds the camera; the graph is
    /// built by [`Pipeline::configure_and_start`].
    fn open(config: &MmalConfig) -> Result<(Box<Self>, Found), SourceError> {
        let (tx, rx) = ring(RING_SLOTS, config.frame_bytes());
        let alarm = rx.alarm();
        let mut p = Box::new(Self {
            vc: false,
            camera: ptr::null_mut(),
            sink: ptr::null_mut(),
            encoder: ptr::null_mut(),
            preview: ptr::null_mut(),
            video: ptr::null_mut(),
            pool: ptr::null_mut(),
            output_enabled: false,
            control_enabled: false,
            capturing: false,
            callback: Box::new(Callback {
                tx,
                pool: ptr::null_mut(),
                alarm: alarm.clone(),
            }),
            control_alarm: Box::new(alarm),
            stream: CmeStream::new(rx, config.width, config.height),
            delivered: 0,
        });
        // SAFETY: MMAL's own initialisation and a short-lived component.
        let found = unsafe {
            p.start_videocore()?;
            detect()?
        };
        Ok((p, found))
    }

    /// Builds the graph for `run` and starts the capture.
    ///
    /// # Safety
    /// The VideoCore service is up ([`Pipeline::open`]).
    unsafe fn configure_and_start(&mut self, run: &Running) -> Result<(), SourceError> {
        // Every pointer used below was returned by MMAL for the component
        // or port it belongs to and is checked before use; `Drop` releases
        // what was created if a step fails.
        self.create_camera(run)?;
        self.create_sink()?;
        self.create_encoder()?;
        self.connect_encoder()?;
        self.start_output()?;
        self.refresh_clock();
        self.start_capture()
    }

    unsafe fn start_videocore(&mut self) -> Result<(), SourceError> {
        bcm_host_init();
        check(
            mmal_vc_init(),
            "no VideoCore service (mmal_vc_init; /dev/vchiq missing or \
               not accessible, or a firmware without the MMAL services)",
        )?;
        self.vc = true;
        Ok(())
    }

    unsafe fn create_camera(&mut self, run: &Running) -> Result<(), SourceError> {
        let config = &run.config;
        check(
            mmal_component_create(CAMERA.as_ptr(), &mut self.camera),
            "vc.ril.camera (no camera found, the camera not enabled (start_x=1) \
             or too little GPU memory)",
        )?;
        let cam = self.camera;
        let mode = run.mode.map_or(0, |m| m.number);
        set_u32(
            (*cam).control,
            MMAL_PARAMETER_CAMERA_CUSTOM_SENSOR_CONFIG,
            mode,
            "sensor mode",
        )?;
        (*(*cam).control).userdata = (&*self.control_alarm as *const Alarm).cast_mut().cast();
        check(
            mmal_port_enable((*cam).control, Some(control_event)),
            "enabling the camera control port",
        )?;
        self.control_enabled = true;
        let preview = output(cam, CAMERA_PREVIEW_PORT);
        let video = output(cam, CAMERA_VIDEO_PORT);
        let (Some(preview), Some(video)) = (preview, video) else {
            return Err(SourceError("mmal: vc.ril.camera has no video port".into()));
        };
        let (w, h) = (config.width, config.height);
        let cfg = MMAL_PARAMETER_CAMERA_CONFIG_T {
            hdr: MMAL_PARAMETER_HEADER_T::of::<MMAL_PARAMETER_CAMERA_CONFIG_T>(
                MMAL_PARAMETER_CAMERA_CONFIG,
            ),
            max_stills_w: w,
            max_stills_h: h,
            stills_yuv422: 0,
            one_shot_stills: 0,
            max_preview_video_w: w,
            max_preview_video_h: h,
            num_preview_video_frames: CAMERA_FRAMES,
            stills_capture_circular_buffer_height: 0,
            fast_preview_resume: 0,
            use_stc_timestamp: MMAL_PARAM_TIMESTAMP_MODE_RAW_STC,
        };
        set((*cam).control, &cfg, "camera configuration")?;
        for (port, what) in [
            (preview, "camera preview format"),
            (video, "camera video format"),
        ] {
            set_video_format(port, config);
            check(mmal_port_format_commit(port), what)?;
        }
        (*video).buffer_num = (*video).buffer_num.max(CAMERA_FRAMES);
        check(mmal_component_enable(cam), "enabling the camera")?;
        self.set_orientation(run)?;
        self.set_controls(run)
    }

    /// Flips and rotation, on every camera output (as raspicam does).
    unsafe fn set_orientation(&mut self, run: &Running) -> Result<(), SourceError> {
        let o = run.config.orientation;
        let mirror = u32::from(o.hflip) * MMAL_PARAM_MIRROR_HORIZONTAL
            + u32::from(o.vflip) * MMAL_PARAM_MIRROR_VERTICAL;
        for i in 0..(*self.camera).output_num as usize {
            let Some(port) = output(self.camera, i) else {
                continue;
            };
            set_u32_as_i32(port, MMAL_PARAMETER_ROTATION, o.rotation, "rotation")?;
            set_u32_as_i32(port, MMAL_PARAMETER_MIRROR, mirror, "flip")?;
        }
        Ok(())
    }

    /// Exposure and white balance on the camera's control port.
    unsafe fn set_controls(&mut self, run: &Running) -> Result<(), SourceError> {
        let c = run.config.controls;
        let control = (*self.camera).control;
        let exposure = match c.exposure {
            Exposure::Auto => MMAL_PARAM_EXPOSUREMODE_AUTO,
            Exposure::Sports => MMAL_PARAM_EXPOSUREMODE_SPORTS,
            Exposure::Off => MMAL_PARAM_EXPOSUREMODE_OFF,
        };
        set_u32_as_i32(
            control,
            MMAL_PARAMETER_EXPOSURE_MODE,
            exposure,
            "exposure mode",
        )?;
        set_u32_as_i32(control, MMAL_PARAMETER_AWB_MODE, c.awb, "white balance")?;
        set_u32(
            control,
            MMAL_PARAMETER_SHUTTER_SPEED,
            c.shutter_us,
            "shutter speed",
        )
    }

    unsafe fn create_sink(&mut self) -> Result<(), SourceError> {
        check(
            mmal_component_create(NULL_SINK.as_ptr(), &mut self.sink),
            "vc.null_sink",
        )?;
        check(mmal_component_enable(self.sink), "enabling the null sink")?;
        let (Some(out), Some(inp)) = (output(self.camera, CAMERA_PREVIEW_PORT), input(self.sink))
        else {
            return Err(SourceError("mmal: vc.null_sink has no input".into()));
        };
        connect(&mut self.preview, out, inp, "preview → null sink")
    }

    unsafe fn create_encoder(&mut self) -> Result<(), SourceError> {
        check(
            mmal_component_create(VIDEO_ENCODER.as_ptr(), &mut self.encoder),
            "vc.ril.video_encode",
        )?;
        let (Some(inp), Some(out)) = (input(self.encoder), output(self.encoder, 0)) else {
            return Err(SourceError("mmal: vc.ril.video_encode has no ports".into()));
        };
        mmal_format_copy((*out).format, (*inp).format);
        let f = &mut *(*out).format;
        f.encoding = MMAL_ENCODING_H264;
        f.bitrate = BITRATE;
        (*f.es).frame_rate = MMAL_RATIONAL_T { num: 0, den: 1 };
        (*out).buffer_size = (*out).buffer_size_recommended.max((*out).buffer_size_min);
        (*out).buffer_num = (*out).buffer_num_recommended.max((*out).buffer_num_min);
        check(mmal_port_format_commit(out), "encoder output format")?;
        let profile = MMAL_PARAMETER_VIDEO_PROFILE_T {
            hdr: MMAL_PARAMETER_HEADER_T::of::<MMAL_PARAMETER_VIDEO_PROFILE_T>(
                MMAL_PARAMETER_PROFILE,
            ),
            profile: MMAL_VIDEO_PROFILE_H264_BASELINE,
            level: MMAL_VIDEO_LEVEL_H264_4,
        };
        set(out, &profile, "H.264 profile")?;
        let intra = MMAL_PARAMETER_UINT32_T {
            hdr: MMAL_PARAMETER_HEADER_T::of::<MMAL_PARAMETER_UINT32_T>(MMAL_PARAMETER_INTRAPERIOD),
            value: INTRA_PERIOD,
        };
        set(out, &intra, "intra period")?;
        set_bool(
            out,
            MMAL_PARAMETER_VIDEO_ENCODE_INLINE_VECTORS,
            true,
            "inline vectors",
        )?;
        check(mmal_component_enable(self.encoder), "enabling the encoder")
    }

    unsafe fn connect_encoder(&mut self) -> Result<(), SourceError> {
        let (Some(out), Some(inp)) = (output(self.camera, CAMERA_VIDEO_PORT), input(self.encoder))
        else {
            return Err(SourceError("mmal: missing camera or encoder port".into()));
        };
        connect(&mut self.video, out, inp, "camera video → encoder")
    }

    unsafe fn start_output(&mut self) -> Result<(), SourceError> {
        let Some(out) = output(self.encoder, 0) else {
            return Err(SourceError(
                "mmal: vc.ril.video_encode has no output".into(),
            ));
        };
        self.pool = mmal_port_pool_create(out, (*out).buffer_num, (*out).buffer_size);
        if self.pool.is_null() {
            return Err(SourceError(
                "mmal: no buffer pool for the encoder output".into(),
            ));
        }
        self.callback.pool = self.pool;
        (*out).userdata = (&mut *self.callback as *mut Callback).cast::<c_void>();
        check(
            mmal_port_enable(out, Some(encoder_output)),
            "enabling the encoder output",
        )?;
        self.output_enabled = true;
        loop {
            let b = mmal_queue_get((*self.pool).queue);
            if b.is_null() {
                return Ok(());
            }
            check(
                mmal_port_send_buffer(out, b),
                "sending a buffer to the encoder",
            )?;
        }
    }

    unsafe fn start_capture(&mut self) -> Result<(), SourceError> {
        let Some(video) = output(self.camera, CAMERA_VIDEO_PORT) else {
            return Err(SourceError("mmal: vc.ril.camera has no video port".into()));
        };
        set_bool(video, MMAL_PARAMETER_CAPTURE, true, "starting the capture")?;
        self.capturing = true;
        Ok(())
    }

    /// Reads the STC beside CLOCK_MONOTONIC when a reading is due.
    fn refresh_clock(&mut self) {
        if self.camera.is_null() || !self.stream.clock.due(monotonic_us(), CLOCK_REFRESH) {
            return;
        }
        let mut p = MMAL_PARAMETER_UINT64_T {
            hdr: MMAL_PARAMETER_HEADER_T::of::<MMAL_PARAMETER_UINT64_T>(MMAL_PARAMETER_SYSTEM_TIME),
            value: 0,
        };
        let before = monotonic_us();
        // SAFETY: the camera is live; `p` is a whole UINT64 parameter.
        let status = unsafe {
            mmal_port_parameter_get(
                (*self.camera).control,
                (&mut p as *mut MMAL_PARAMETER_UINT64_T).cast(),
            )
        };
        let after = monotonic_us();
        if status == MMAL_SUCCESS {
            self.stream.clock.update(p.value, before, after);
        } else {
            self.stream.clock.rejected += 1;
        }
    }
}

/// Sets an opaque video format of the configured size and rate.
///
/// # Safety
/// `port` is a live camera output port.
unsafe fn set_video_format(port: *mut MMAL_PORT_T, config: &MmalConfig) {
    let f = &mut *(*port).format;
    f.encoding = MMAL_ENCODING_OPAQUE;
    f.encoding_variant = MMAL_ENCODING_I420;
    let v = &mut *f.es;
    v.width = config.width.next_multiple_of(32);
    v.height = config.height.next_multiple_of(16);
    v.crop = MMAL_RECT_T {
        x: 0,
        y: 0,
        width: config.width as i32,
        height: config.height as i32,
    };
    v.frame_rate = MMAL_RATIONAL_T {
        num: (config.fps * 1000.0).round() as i32,
        den: 1000,
    };
}

/// Connects `out` to `inp` (tunnelled) and enables the connection.
///
/// # Safety
/// Both ports are live.
unsafe fn connect(
    conn: &mut *mut MMAL_CONNECTION_T,
    out: *mut MMAL_PORT_T,
    inp: *mut MMAL_PORT_T,
    what: &str,
) -> Result<(), SourceError> {
    let flags = MMAL_CONNECTION_FLAG_TUNNELLING | MMAL_CONNECTION_FLAG_ALLOCATION_ON_INPUT;
    check(mmal_connection_create(conn, out, inp, flags), what)?;
    check(mmal_connection_enable(*conn), what)
}

/// The encoder output's buffer callback (a VideoCore thread): copies
/// what the pairing needs into the ring, returns the buffer to the pool
/// and hands a free one back to the port. Never blocks or allocates.
unsafe extern "C" fn encoder_output(port: *mut MMAL_PORT_T, buffer: *mut MMAL_BUFFER_HEADER_T) {
    let ctx = (*port).userdata.cast::<Callback>();
    if ctx.is_null() {
        mmal_buffer_header_release(buffer);
        return;
    }
    let ctx = &mut *ctx;
    let b = &*buffer;
    if b.cmd != 0 {
        // An event, not data: an error ends the stream; others are
        // returned unread.
        raise_if_error(&ctx.alarm, buffer);
        mmal_buffer_header_release(buffer);
        return;
    }
    let vectors = classify(b.flags) == BufferKind::Vectors;
    if vectors && !b.data.is_null() && mmal_buffer_header_mem_lock(buffer) == MMAL_SUCCESS {
        let data = std::slice::from_raw_parts(b.data.add(b.offset as usize), b.length as usize);
        ctx.tx.push(b.flags, b.pts, data);
        mmal_buffer_header_mem_unlock(buffer);
    } else if vectors || b.flags & FLAG_FRAME_END != 0 {
        ctx.tx.push(b.flags, b.pts, &[]);
    }
    mmal_buffer_header_release(buffer);
    if (*port).is_enabled != 0 && !ctx.pool.is_null() {
        let free = mmal_queue_get((*ctx.pool).queue);
        if !free.is_null() {
            // A failure leaves one buffer fewer in flight; a port with none
            // left stalls, which the frame thread detects and restarts.
            let _ = mmal_port_send_buffer(port, free);
        }
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        // SAFETY: each handle is torn down once, only if it was created,
        // in the reverse order of set-up; after the encoder output is
        // disabled no callback runs, so `callback` may go with `self`.
        unsafe {
            if self.capturing {
                if let Some(video) = output(self.camera, CAMERA_VIDEO_PORT) {
                    let _ = set_bool(video, MMAL_PARAMETER_CAPTURE, false, "stop");
                }
            }
            let out = if self.encoder.is_null() {
                None
            } else {
                output(self.encoder, 0)
            };
            if let (true, Some(out)) = (self.output_enabled, out) {
                mmal_port_disable(out);
            }
            if self.control_enabled {
                let control = (*self.camera).control;
                mmal_port_disable(control);
                (*control).userdata = ptr::null_mut();
            }
            for conn in [self.video, self.preview] {
                if !conn.is_null() {
                    mmal_connection_disable(conn);
                    mmal_connection_destroy(conn);
                }
            }
            for c in [self.encoder, self.sink, self.camera] {
                if !c.is_null() {
                    mmal_component_disable(c);
                }
            }
            if let (false, Some(out)) = (self.pool.is_null(), out) {
                (*out).userdata = ptr::null_mut();
                mmal_port_pool_destroy(out, self.pool);
            }
            for c in [self.encoder, self.sink, self.camera] {
                if !c.is_null() {
                    mmal_component_destroy(c);
                }
            }
            if self.vc {
                mmal_vc_deinit();
            }
        }
    }
}
