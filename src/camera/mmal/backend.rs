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
use super::ring::{ring, Producer};
use super::stream::{CmeStream, Stall};
use super::{MmalConfig, CLOCK_REFRESH, START_TIMEOUT};
use crate::camera::{PayloadKind, SourceError, VideoBackend, VideoFrame};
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
}

impl MmalBackend {
    /// A backend for `config`; touches no hardware yet.
    pub fn new(config: MmalConfig) -> Self {
        Self {
            config,
            pipeline: None,
            starts: 0,
        }
    }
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
        samples.gyro.clear();
        samples.range.clear();
        samples.gyro_present = false;
        samples.temperature_c = None;
        let pipeline = match &mut self.pipeline {
            Some(p) => p,
            None => {
                self.starts += 1;
                self.pipeline.insert(Pipeline::open(&self.config)?)
            }
        };
        pipeline.refresh_clock();
        let timeout = if pipeline.delivered == 0 {
            START_TIMEOUT
        } else {
            self.config.stall_timeout()
        };
        match pipeline.stream.next(video, timeout) {
            Ok(()) => {
                pipeline.delivered += 1;
                Ok(true)
            }
            Err(Stall(d)) => {
                let counts = pipeline.stream.counts();
                self.pipeline = None;
                Err(SourceError(format!(
                    "mmal: no buffer from the encoder for {} ms; camera stopped \
                     for a restart ({counts:?})",
                    d.as_millis()
                )))
            }
        }
    }

    fn camera(&self) -> Option<CameraModel> {
        None
    }

    fn live(&self) -> bool {
        true
    }
}

/// What the encoder's buffer callback works with (reached through the
/// port's `userdata`; only the callback touches it while the port is
/// enabled).
struct Callback {
    tx: Producer,
    pool: *mut MMAL_POOL_T,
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
    capturing: bool,
    callback: Box<Callback>,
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

impl Pipeline {
    /// Builds and starts the graph.
    fn open(config: &MmalConfig) -> Result<Box<Self>, SourceError> {
        let (tx, rx) = ring(RING_SLOTS, config.frame_bytes());
        let mut p = Box::new(Self {
            vc: false,
            camera: ptr::null_mut(),
            sink: ptr::null_mut(),
            encoder: ptr::null_mut(),
            preview: ptr::null_mut(),
            video: ptr::null_mut(),
            pool: ptr::null_mut(),
            output_enabled: false,
            capturing: false,
            callback: Box::new(Callback {
                tx,
                pool: ptr::null_mut(),
            }),
            stream: CmeStream::new(rx, config.width, config.height),
            delivered: 0,
        });
        // SAFETY: every pointer used below was returned by MMAL for the
        // component or port it belongs to and is checked before use;
        // `Drop` releases what was created if a step fails.
        unsafe {
            p.start_videocore()?;
            p.create_camera(config)?;
            p.create_sink()?;
            p.create_encoder()?;
            p.connect_encoder()?;
            p.start_output()?;
        }
        p.refresh_clock();
        // SAFETY: the camera exists (created above).
        unsafe { p.start_capture()? };
        Ok(p)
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

    unsafe fn create_camera(&mut self, config: &MmalConfig) -> Result<(), SourceError> {
        check(
            mmal_component_create(CAMERA.as_ptr(), &mut self.camera),
            "vc.ril.camera (no camera found, the camera not enabled (start_x=1) \
             or too little GPU memory)",
        )?;
        let cam = self.camera;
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
        check(mmal_component_enable(cam), "enabling the camera")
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
