//! A stand-in for libmmal_core, libmmal_util, libmmal_vc_client and
//! libbcm_host with MMAL's semantics for the subset piflow's camera
//! backend uses: components with ports and formats, pools and queues,
//! tunnelled connections, parameters, and buffer callbacks from the
//! component's own thread. The "encoder" serves the CME buffers of a
//! dataset (`vectors.imv`, directory in `FAKE_MMAL_DATASET`) with the
//! encoder's flag sequence: headers (0x24), an intra frame (0x0c) without
//! vectors, then per frame coded data in two pieces (0x00, 0x04) and the
//! vectors (0x84, with a meaningless PTS). `FAKE_MMAL_FAULT` selects a
//! fault: `no-vchiq`, `no-camera`, `missing:K` (frame K's vectors never
//! come), `intra:K` (frame K is an intra frame), `unknown-pts:K`,
//! `stall:K` (nothing after frame K), `event-error:K` (after frame K an
//! MMAL_EVENT_ERROR on the camera's control port, then nothing),
//! `output-error:K` (the same event on the encoder's output port).
//!
//! `vc.camera_info` reports the camera `FAKE_MMAL_CAMERA` names: `imx219`
//! (the default), `ov5647`, `none` (no camera), or any other sensor name.
//! Every parameter set is checked as the camera checks it (known id, the
//! parameter's size, its range; a frame rate the sensor mode cannot do
//! fails the video port's format commit) and, when `FAKE_MMAL_LOG` names
//! a file, written to it as one line `name value`.
//!
//! What it cannot show: the real firmware's timing, buffer sizes and
//! error paths, the vectors' content, and the struct layout (it shares
//! piflow's definitions; the armv7 layout is checked at compile time in
//! piflow against the userland headers).

#![allow(clippy::missing_safety_doc)]

#[path = "../../../src/camera/mmal/ffi.rs"]
#[allow(dead_code, clippy::all)]
mod ffi;

use std::collections::VecDeque;
use std::ffi::{c_char, CStr};
use std::ptr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use ffi::*;

const ENOSYS: MMAL_STATUS_T = 4;
const ENOENT: MMAL_STATUS_T = 5;
const EINVAL: MMAL_STATUS_T = 3;
const EIO: MMAL_STATUS_T = 7;
const TIME_UNKNOWN: i64 = i64::MIN;

/// A selected fault and the frame it hits.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    None,
    NoVchiq,
    NoCamera,
    Missing(u64),
    Intra(u64),
    UnknownPts(u64),
    Stall(u64),
    EventError(u64),
    OutputError(u64),
}

fn fault() -> Fault {
    let v = std::env::var("FAKE_MMAL_FAULT").unwrap_or_default();
    let (kind, k) = v.split_once(':').unwrap_or((&v, "0"));
    let k = k.parse().unwrap_or(0);
    match kind {
        "no-vchiq" => Fault::NoVchiq,
        "no-camera" => Fault::NoCamera,
        "missing" => Fault::Missing(k),
        "intra" => Fault::Intra(k),
        "unknown-pts" => Fault::UnknownPts(k),
        "stall" => Fault::Stall(k),
        "event-error" => Fault::EventError(k),
        "output-error" => Fault::OutputError(k),
        _ => Fault::None,
    }
}

/// The fake STC: µs since the library was first used.
fn stc_us() -> u64 {
    stc_at(Instant::now())
}

/// The fake STC at instant `t`: µs since the library was first used, plus 1 s.
fn stc_at(t: Instant) -> u64 {
    static START: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    let start = *START.get_or_init(Instant::now);
    t.saturating_duration_since(start).as_micros() as u64 + 1_000_000
}

/// A port with its format, the buffers sent to it and its callback.
struct Port {
    port: MMAL_PORT_T,
    format: MMAL_ES_FORMAT_T,
    video: MMAL_VIDEO_FORMAT_T,
    sent: Mutex<VecDeque<usize>>,
    cb: MMAL_PORT_BH_CB_T,
    capture: bool,
    vectors: bool,
}

/// A component: the C struct first, then its ports (boxed: they point
/// into themselves, so they must not move).
#[repr(C)]
#[allow(clippy::vec_box)]
struct Component {
    c: MMAL_COMPONENT_T,
    kind: Kind,
    control: Box<Port>,
    inputs: Vec<Box<Port>>,
    outputs: Vec<Box<Port>>,
    input_ptrs: Vec<*mut MMAL_PORT_T>,
    output_ptrs: Vec<*mut MMAL_PORT_T>,
    feeder: Option<(Arc<AtomicBool>, JoinHandle<()>)>,
    /// The camera component feeding this encoder (set by the connection).
    source: *mut Component,
    /// The camera's sensor mode (MMAL_PARAMETER_CAMERA_CUSTOM_SENSOR_CONFIG).
    mode: u32,
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Camera,
    CameraInfo,
    Encoder,
    Sink,
}

/// The camera `FAKE_MMAL_CAMERA` names: its name, size and the frame
/// rates of its modes 1-7 (lowest, exclusive?, highest), from the
/// camera modules' documented mode tables.
struct FakeCamera {
    name: String,
    size: (u32, u32),
    modes: &'static [(f64, bool, f64)],
}

const OV5647_MODES: &[(f64, bool, f64)] = &[
    (1.0, false, 30.0),
    (1.0, false, 15.0),
    (1.0 / 6.0, false, 1.0),
    (1.0, false, 42.0),
    (1.0, false, 49.0),
    (42.0, true, 60.0),
    (60.0, true, 90.0),
];
const IMX219_MODES: &[(f64, bool, f64)] = &[
    (0.1, false, 30.0),
    (0.1, false, 15.0),
    (0.1, false, 15.0),
    (0.1, false, 40.0),
    (0.1, false, 40.0),
    (40.0, true, 90.0),
    (40.0, true, 90.0),
];

fn camera() -> Option<FakeCamera> {
    let name = std::env::var("FAKE_MMAL_CAMERA").unwrap_or_else(|_| "imx219".into());
    let (size, modes) = match name.as_str() {
        "none" => return None,
        "imx219" => ((3280, 2464), IMX219_MODES),
        "ov5647" => ((2592, 1944), OV5647_MODES),
        _ => ((4056, 3040), &[][..]),
    };
    Some(FakeCamera { name, size, modes })
}

/// Appends `line` to `FAKE_MMAL_LOG`, if set.
fn log(line: &str) {
    use std::io::Write;
    let Ok(path) = std::env::var("FAKE_MMAL_LOG") else {
        return;
    };
    if let Ok(mut f) = std::fs::OpenOptions::new().create(true).append(true).open(path) {
        let _ = writeln!(f, "{line}");
    }
}

fn new_port(component: *mut MMAL_COMPONENT_T, buffer_size: u32) -> Box<Port> {
    let zero_rect = MMAL_RECT_T {
        x: 0,
        y: 0,
        width: 0,
        height: 0,
    };
    let r = || MMAL_RATIONAL_T { num: 0, den: 1 };
    let mut p = Box::new(Port {
        port: MMAL_PORT_T {
            priv_: ptr::null_mut(),
            name: c"fake".as_ptr(),
            type_: 0,
            index: 0,
            index_all: 0,
            is_enabled: 0,
            format: ptr::null_mut(),
            buffer_num_min: 1,
            buffer_size_min: buffer_size,
            buffer_alignment_min: 0,
            buffer_num_recommended: 3,
            buffer_size_recommended: buffer_size,
            buffer_num: 3,
            buffer_size,
            component,
            userdata: ptr::null_mut(),
            capabilities: 0,
        },
        format: MMAL_ES_FORMAT_T {
            type_: 3,
            encoding: 0,
            encoding_variant: 0,
            es: ptr::null_mut(),
            bitrate: 0,
            flags: 0,
            extradata_size: 0,
            extradata: ptr::null_mut(),
        },
        video: MMAL_VIDEO_FORMAT_T {
            width: 0,
            height: 0,
            crop: zero_rect,
            frame_rate: r(),
            par: r(),
            color_space: 0,
        },
        sent: Mutex::new(VecDeque::new()),
        cb: None,
        capture: false,
        vectors: false,
    });
    p.format.es = &mut p.video;
    p.port.format = &mut p.format;
    p.port.priv_ = (&mut *p as *mut Port).cast();
    p
}

unsafe fn port_of<'a>(p: *mut MMAL_PORT_T) -> &'a mut Port {
    &mut *(*p).priv_.cast::<Port>()
}

unsafe fn component_of<'a>(p: *mut MMAL_PORT_T) -> &'a mut Component {
    &mut *(*p).component.cast::<Component>()
}

#[no_mangle]
pub unsafe extern "C" fn mmal_component_create(
    name: *const c_char,
    out: *mut *mut MMAL_COMPONENT_T,
) -> MMAL_STATUS_T {
    let name = CStr::from_ptr(name);
    let (kind, inputs, outputs) = if name == CAMERA {
        if fault() == Fault::NoCamera {
            return ENOENT;
        }
        (Kind::Camera, 0, 3)
    } else if name == VIDEO_ENCODER {
        (Kind::Encoder, 1, 1)
    } else if name == NULL_SINK {
        (Kind::Sink, 1, 0)
    } else if name == CAMERA_INFO {
        (Kind::CameraInfo, 0, 0)
    } else {
        return ENOENT;
    };
    let mut c: Box<Component> = Box::new(Component {
        c: std::mem::zeroed(),
        kind,
        control: new_port(ptr::null_mut(), 0),
        inputs: Vec::new(),
        outputs: Vec::new(),
        input_ptrs: Vec::new(),
        output_ptrs: Vec::new(),
        feeder: None,
        source: ptr::null_mut(),
        mode: 0,
    });
    let cp: *mut MMAL_COMPONENT_T = &mut c.c;
    c.control.port.component = cp;
    c.inputs = (0..inputs).map(|_| new_port(cp, 0)).collect();
    c.outputs = (0..outputs).map(|_| new_port(cp, 65536)).collect();
    for (i, p) in c.outputs.iter_mut().enumerate() {
        p.port.index = i as u16;
    }
    c.input_ptrs = c.inputs.iter_mut().map(|p| &mut p.port as *mut _).collect();
    c.output_ptrs = c
        .outputs
        .iter_mut()
        .map(|p| &mut p.port as *mut _)
        .collect();
    c.c.name = name.as_ptr();
    c.c.control = &mut c.control.port;
    c.c.input_num = inputs;
    c.c.input = c.input_ptrs.as_mut_ptr();
    c.c.output_num = outputs;
    c.c.output = c.output_ptrs.as_mut_ptr();
    *out = Box::into_raw(c).cast();
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_component_destroy(c: *mut MMAL_COMPONENT_T) -> MMAL_STATUS_T {
    let mut c = Box::from_raw(c.cast::<Component>());
    stop_feeder(&mut c);
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_component_enable(c: *mut MMAL_COMPONENT_T) -> MMAL_STATUS_T {
    (*c).is_enabled = 1;
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_component_disable(c: *mut MMAL_COMPONENT_T) -> MMAL_STATUS_T {
    (*c).is_enabled = 0;
    MMAL_SUCCESS
}

/// The camera's video port refuses a rate its sensor mode cannot do.
#[no_mangle]
pub unsafe extern "C" fn mmal_port_format_commit(port: *mut MMAL_PORT_T) -> MMAL_STATUS_T {
    let c = component_of(port);
    if c.kind != Kind::Camera || (*port).index != 1 {
        return MMAL_SUCCESS;
    }
    let v = &*(*(*port).format).es;
    let fps = f64::from(v.frame_rate.num) / f64::from(v.frame_rate.den.max(1));
    log(&format!(
        "video {}x{} {fps}",
        v.crop.width, v.crop.height
    ));
    let Some(cam) = camera() else { return ENOENT };
    let range = match (c.mode, cam.modes) {
        (0, []) => (0.1, false, 30.0),
        (0, _) => (0.1, false, 90.0),
        (m, modes) => match modes.get(m as usize - 1) {
            Some(r) => *r,
            None => return EINVAL,
        },
    };
    let (lo, open, hi) = range;
    let ok = fps <= hi && if open { fps > lo } else { fps >= lo };
    if ok {
        MMAL_SUCCESS
    } else {
        EINVAL
    }
}

#[no_mangle]
pub unsafe extern "C" fn mmal_port_enable(
    port: *mut MMAL_PORT_T,
    cb: MMAL_PORT_BH_CB_T,
) -> MMAL_STATUS_T {
    port_of(port).cb = cb;
    (*port).is_enabled = 1;
    maybe_start(component_of(port));
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_port_disable(port: *mut MMAL_PORT_T) -> MMAL_STATUS_T {
    (*port).is_enabled = 0;
    // No callback runs once this returns.
    stop_feeder(component_of(port));
    port_of(port).cb = None;
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_port_parameter_set(
    port: *mut MMAL_PORT_T,
    param: *const MMAL_PARAMETER_HEADER_T,
) -> MMAL_STATUS_T {
    let (id, size) = ((*param).id, (*param).size as usize);
    let boolean = || (*param.cast::<MMAL_PARAMETER_BOOLEAN_T>()).enable != 0;
    let value = || (*param.cast::<MMAL_PARAMETER_UINT32_T>()).value;
    let c = component_of(port);
    let on_control = ptr::eq(port, &c.control.port);
    let camera_output = c.kind == Kind::Camera && !on_control;
    let checked = |name: &str, ok: bool| {
        if size != 12 || !ok {
            return EINVAL;
        }
        log(&format!("{name} {}", value()));
        MMAL_SUCCESS
    };
    match id {
        MMAL_PARAMETER_CAMERA_CUSTOM_SENSOR_CONFIG if c.kind == Kind::Camera && on_control => {
            let known = camera().is_some_and(|cam| value() as usize <= cam.modes.len());
            let status = checked("sensor_mode", known);
            if status == MMAL_SUCCESS {
                c.mode = value();
            }
            return status;
        }
        MMAL_PARAMETER_ROTATION if camera_output => {
            return checked("rotation", [0, 90, 180, 270].contains(&value()))
        }
        MMAL_PARAMETER_MIRROR if camera_output => return checked("mirror", value() <= 3),
        MMAL_PARAMETER_EXPOSURE_MODE if on_control && c.kind == Kind::Camera => {
            return checked("exposure", value() <= 12)
        }
        MMAL_PARAMETER_AWB_MODE if on_control && c.kind == Kind::Camera => {
            return checked("awb", value() <= 10)
        }
        MMAL_PARAMETER_SHUTTER_SPEED if on_control && c.kind == Kind::Camera => {
            return checked("shutter", true)
        }
        MMAL_PARAMETER_CAPTURE if size == 12 => {
            port_of(port).capture = boolean();
            let cam = component_of(port);
            for enc in ENCODERS.lock().unwrap().iter() {
                let enc = &mut *(*enc as *mut Component);
                if ptr::eq(enc.source, cam) {
                    maybe_start(enc);
                }
            }
        }
        MMAL_PARAMETER_VIDEO_ENCODE_INLINE_VECTORS if size == 12 => {
            port_of(port).vectors = boolean()
        }
        MMAL_PARAMETER_CAMERA_CONFIG if size == size_of::<MMAL_PARAMETER_CAMERA_CONFIG_T>() => {}
        MMAL_PARAMETER_PROFILE if size == size_of::<MMAL_PARAMETER_VIDEO_PROFILE_T>() => {}
        MMAL_PARAMETER_INTRAPERIOD if size == 12 => {}
        _ => return EINVAL,
    }
    MMAL_SUCCESS
}

use std::mem::size_of;

#[no_mangle]
pub unsafe extern "C" fn mmal_port_parameter_get(
    port: *mut MMAL_PORT_T,
    param: *mut MMAL_PARAMETER_HEADER_T,
) -> MMAL_STATUS_T {
    if (*param).id == MMAL_PARAMETER_CAMERA_INFO {
        if component_of(port).kind != Kind::CameraInfo
            || (*param).size as usize != size_of::<MMAL_PARAMETER_CAMERA_INFO_T>()
        {
            return EINVAL;
        }
        let info = &mut *param.cast::<MMAL_PARAMETER_CAMERA_INFO_T>();
        info.num_cameras = 0;
        if let Some(cam) = camera() {
            info.num_cameras = 1;
            let c = &mut info.cameras[0];
            (c.max_width, c.max_height) = cam.size;
            c.lens_present = 1;
            c.camera_name = [0; 16];
            for (d, b) in c.camera_name.iter_mut().zip(cam.name.bytes().take(15)) {
                *d = b as c_char;
            }
        }
        return MMAL_SUCCESS;
    }
    if (*param).id == MMAL_PARAMETER_SYSTEM_TIME
        && (*param).size as usize == size_of::<MMAL_PARAMETER_UINT64_T>()
    {
        (*param.cast::<MMAL_PARAMETER_UINT64_T>()).value = stc_us();
        return MMAL_SUCCESS;
    }
    EINVAL
}

/// Encoders connected to a camera (for CAPTURE to find them).
static ENCODERS: Mutex<Vec<usize>> = Mutex::new(Vec::new());

#[no_mangle]
pub unsafe extern "C" fn mmal_port_send_buffer(
    port: *mut MMAL_PORT_T,
    b: *mut MMAL_BUFFER_HEADER_T,
) -> MMAL_STATUS_T {
    port_of(port).sent.lock().unwrap().push_back(b as usize);
    MMAL_SUCCESS
}

/// A pool: the C struct first, then its queue and buffers.
#[repr(C)]
struct Pool {
    pool: MMAL_POOL_T,
    queue: Box<Queue>,
    headers: Vec<*mut MMAL_BUFFER_HEADER_T>,
}

struct Queue(Mutex<VecDeque<usize>>);

#[no_mangle]
pub unsafe extern "C" fn mmal_port_pool_create(
    _port: *mut MMAL_PORT_T,
    n: u32,
    size: u32,
) -> *mut MMAL_POOL_T {
    let mut queue = Box::new(Queue(Mutex::new(VecDeque::new())));
    let qp: *mut Queue = &mut *queue;
    let headers: Vec<_> = (0..n)
        .map(|_| {
            let data = Box::into_raw(vec![0u8; size as usize].into_boxed_slice()).cast::<u8>();
            let mut h: MMAL_BUFFER_HEADER_T = std::mem::zeroed();
            h.data = data;
            h.alloc_size = size;
            h.priv_ = qp.cast();
            let h = Box::into_raw(Box::new(h));
            (*qp).0.lock().unwrap().push_back(h as usize);
            h
        })
        .collect();
    let mut p = Box::new(Pool {
        pool: MMAL_POOL_T {
            queue: qp.cast(),
            headers_num: n,
            header: ptr::null_mut(),
        },
        queue,
        headers,
    });
    p.pool.header = p.headers.as_mut_ptr();
    Box::into_raw(p).cast()
}

#[no_mangle]
pub unsafe extern "C" fn mmal_port_pool_destroy(_port: *mut MMAL_PORT_T, pool: *mut MMAL_POOL_T) {
    let p = Box::from_raw(pool.cast::<Pool>());
    for h in p.headers {
        let h = Box::from_raw(h);
        drop(Box::from_raw(ptr::slice_from_raw_parts_mut(
            h.data,
            h.alloc_size as usize,
        )));
    }
}

#[no_mangle]
pub unsafe extern "C" fn mmal_format_copy(dst: *mut MMAL_ES_FORMAT_T, src: *mut MMAL_ES_FORMAT_T) {
    let es = (*dst).es;
    ptr::copy_nonoverlapping(src, dst, 1);
    (*dst).es = es;
    ptr::copy_nonoverlapping((*src).es, es, 1);
}

#[no_mangle]
pub unsafe extern "C" fn mmal_queue_get(q: *mut MMAL_QUEUE_T) -> *mut MMAL_BUFFER_HEADER_T {
    let q = &*q.cast::<Queue>();
    q.0.lock()
        .unwrap()
        .pop_front()
        .map_or(ptr::null_mut(), |h| h as *mut _)
}

#[no_mangle]
pub unsafe extern "C" fn mmal_buffer_header_release(h: *mut MMAL_BUFFER_HEADER_T) {
    let q = &*(*h).priv_.cast::<Queue>();
    q.0.lock().unwrap().push_back(h as usize);
}

#[no_mangle]
pub unsafe extern "C" fn mmal_buffer_header_mem_lock(
    _h: *mut MMAL_BUFFER_HEADER_T,
) -> MMAL_STATUS_T {
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_buffer_header_mem_unlock(_h: *mut MMAL_BUFFER_HEADER_T) {}

#[no_mangle]
pub unsafe extern "C" fn mmal_connection_create(
    conn: *mut *mut MMAL_CONNECTION_T,
    out: *mut MMAL_PORT_T,
    inp: *mut MMAL_PORT_T,
    flags: u32,
) -> MMAL_STATUS_T {
    mmal_format_copy((*inp).format, (*out).format);
    let (src, dst) = (component_of(out), component_of(inp));
    if src.kind == Kind::Camera && dst.kind == Kind::Encoder {
        dst.source = src;
        ENCODERS
            .lock()
            .unwrap()
            .push(dst as *mut Component as usize);
    }
    let mut c: MMAL_CONNECTION_T = std::mem::zeroed();
    c.flags = flags;
    c.in_ = inp;
    c.out = out;
    *conn = Box::into_raw(Box::new(c));
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_connection_enable(c: *mut MMAL_CONNECTION_T) -> MMAL_STATUS_T {
    (*c).is_enabled = 1;
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_connection_disable(c: *mut MMAL_CONNECTION_T) -> MMAL_STATUS_T {
    (*c).is_enabled = 0;
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_connection_destroy(c: *mut MMAL_CONNECTION_T) -> MMAL_STATUS_T {
    let c = Box::from_raw(c);
    let dst = component_of(c.in_) as *mut Component as usize;
    ENCODERS.lock().unwrap().retain(|&e| e != dst);
    MMAL_SUCCESS
}

#[no_mangle]
pub unsafe extern "C" fn mmal_status_to_string(status: MMAL_STATUS_T) -> *const c_char {
    match status {
        MMAL_SUCCESS => c"success",
        ENOSYS => c"function not implemented",
        ENOENT => c"no such file or directory",
        EINVAL => c"invalid argument",
        EIO => c"I/O error",
        _ => c"unknown",
    }
    .as_ptr()
}

#[no_mangle]
pub unsafe extern "C" fn mmal_vc_init() -> MMAL_STATUS_T {
    if fault() == Fault::NoVchiq {
        ENOSYS
    } else {
        MMAL_SUCCESS
    }
}

#[no_mangle]
pub unsafe extern "C" fn mmal_vc_deinit() {}

#[no_mangle]
pub unsafe extern "C" fn bcm_host_init() {}

/// What the feeder thread needs (raw pointers into the component).
struct Feed {
    port: *mut MMAL_PORT_T,
    /// The camera's control port (for error events).
    control: *mut MMAL_PORT_T,
    width: u32,
    height: u32,
    fps: f64,
}

unsafe impl Send for Feed {}

/// Starts the encoder's output thread once its output is enabled and its
/// camera captures.
unsafe fn maybe_start(c: &mut Component) {
    if c.kind != Kind::Encoder || c.feeder.is_some() || c.source.is_null() {
        return;
    }
    let out = &mut *c.outputs[0];
    let cam = &mut *c.source;
    let control: *mut MMAL_PORT_T = &mut cam.control.port;
    let video = &cam.outputs[1];
    if out.port.is_enabled == 0 || !video.capture {
        return;
    }
    let (num, den) = (video.video.frame_rate.num, video.video.frame_rate.den);
    let feed = Feed {
        port: &mut out.port,
        control,
        width: video.video.crop.width as u32,
        height: video.video.crop.height as u32,
        fps: f64::from(num) / f64::from(den.max(1)),
    };
    let vectors = out.vectors;
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let handle = thread::spawn(move || run_feed(feed, vectors, &s));
    c.feeder = Some((stop, handle));
}

unsafe fn stop_feeder(c: &mut Component) {
    if let Some((stop, handle)) = c.feeder.take() {
        stop.store(true, Ordering::Relaxed);
        let _ = handle.join();
    }
}

/// CLOCK_MONOTONIC in µs (the clock `Instant` reads on Linux).
fn monotonic_us() -> u64 {
    #[repr(C)]
    struct Timespec {
        sec: std::ffi::c_long,
        nsec: std::ffi::c_long,
    }
    extern "C" {
        fn clock_gettime(clock: i32, t: *mut Timespec) -> i32;
    }
    const CLOCK_MONOTONIC: i32 = 1;
    let mut t = Timespec { sec: 0, nsec: 0 };
    // SAFETY: `t` is a timespec of the C library's layout (c_long fields).
    unsafe { clock_gettime(CLOCK_MONOTONIC, &mut t) };
    t.sec as u64 * 1_000_000 + t.nsec as u64 / 1_000
}

/// Bytes of one CME buffer.
fn cme_bytes(w: u32, h: u32) -> usize {
    (w.div_ceil(16) as usize + 1) * h.div_ceil(16) as usize * 4
}

/// The encoder: the dataset's buffers, in real time, with the flag sequence.
fn run_feed(feed: Feed, vectors: bool, stop: &AtomicBool) {
    let dir = std::env::var("FAKE_MMAL_DATASET").unwrap_or_default();
    let imv = std::fs::read(format!("{dir}/vectors.imv")).unwrap_or_default();
    let n = cme_bytes(feed.width, feed.height);
    let frames = imv.len() / n.max(1);
    let fault = fault();
    let interval = Duration::from_secs_f64(1.0 / feed.fps.max(1.0));
    let start = Instant::now();
    // Where the dataset's frame 0 falls on the board's clock, for tests
    // that compare the flow with the dataset's truth.
    eprintln!(
        "fake-mmal: serving {dir}: {frames} frames, frame 0 at monotonic {} us",
        monotonic_us()
    );
    // SAFETY: the port lives until mmal_port_disable, which joins us first.
    let emit = |flags: u32, pts: i64, data: &[u8]| unsafe { emit(feed.port, flags, pts, data) };
    emit(0x24, TIME_UNKNOWN, &[0, 0, 0, 1, 0x67]);
    for i in 0..frames as u64 {
        let due = start + interval * i as u32;
        while Instant::now() < due {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            thread::sleep(Duration::from_millis(1));
        }
        let silent = match fault {
            Fault::Stall(k) => i > k,
            Fault::EventError(k) | Fault::OutputError(k) => i > k,
            _ => false,
        };
        if matches!(fault, Fault::EventError(k) if i == k + 1) {
            // SAFETY: the control port lives while the encoder is connected.
            unsafe { error_event(feed.control) };
        }
        if matches!(fault, Fault::OutputError(k) if i == k + 1) {
            // SAFETY: as `emit`.
            unsafe { output_error(feed.port) };
        }
        if stop.load(Ordering::Relaxed) || silent {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            continue;
        }
        // Stamped when the frame was due, as a camera stamps the capture,
        // however late this thread delivers it.
        let pts = if fault == Fault::UnknownPts(i) {
            TIME_UNKNOWN
        } else {
            stc_at(due) as i64
        };
        if i == 0 || fault == Fault::Intra(i) {
            emit(0x0c, pts, &[0; 64]);
            continue;
        }
        emit(0x00, pts, &[0; 64]);
        emit(0x04, pts, &[0; 64]);
        if vectors && fault != Fault::Missing(i) {
            let k = i as usize * n;
            emit(0x84, 12345, &imv[k..k + n]);
        }
    }
    while !stop.load(Ordering::Relaxed) {
        thread::sleep(Duration::from_millis(1));
    }
}

/// Fills a buffer the client sent to `port` and hands it to the callback
/// (dropped, as the encoder would wait, when none is there).
unsafe fn emit(port: *mut MMAL_PORT_T, flags: u32, pts: i64, data: &[u8]) {
    let p = port_of(port);
    let Some(cb) = p.cb else { return };
    let Some(h) = p.sent.lock().unwrap().pop_front() else {
        return;
    };
    let h = h as *mut MMAL_BUFFER_HEADER_T;
    let len = data.len().min((*h).alloc_size as usize);
    ptr::copy_nonoverlapping(data.as_ptr(), (*h).data, len);
    (*h).cmd = 0;
    (*h).length = len as u32;
    (*h).offset = 0;
    (*h).flags = flags;
    (*h).pts = pts;
    (*h).dts = pts;
    cb(port, h);
}

/// Where event buffers go back to when released.
static EVENTS: Queue = Queue(Mutex::new(VecDeque::new()));

/// An MMAL_EVENT_ERROR buffer (data: the status EIO) to `port`'s callback,
/// if the port is enabled.
unsafe fn error_event(port: *mut MMAL_PORT_T) {
    let p = port_of(port);
    let (Some(cb), true) = (p.cb, (*port).is_enabled != 0) else {
        return;
    };
    let data = Box::into_raw(Box::new(EIO.to_le_bytes())).cast::<u8>();
    let mut h: MMAL_BUFFER_HEADER_T = std::mem::zeroed();
    h.cmd = MMAL_EVENT_ERROR;
    h.data = data;
    h.alloc_size = 4;
    h.length = 4;
    h.priv_ = (&EVENTS as *const Queue).cast_mut().cast();
    cb(port, Box::into_raw(Box::new(h)));
}

/// An MMAL_EVENT_ERROR in one of the buffers the client sent to the
/// encoder's output `port`.
unsafe fn output_error(port: *mut MMAL_PORT_T) {
    let p = port_of(port);
    let Some(cb) = p.cb else { return };
    let Some(h) = p.sent.lock().unwrap().pop_front() else {
        return;
    };
    let h = h as *mut MMAL_BUFFER_HEADER_T;
    ptr::copy_nonoverlapping(EIO.to_le_bytes().as_ptr(), (*h).data, 4);
    (*h).cmd = MMAL_EVENT_ERROR;
    (*h).length = 4;
    (*h).offset = 0;
    (*h).flags = 0;
    cb(port, h);
}
