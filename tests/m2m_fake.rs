//! `--source v4l2m2m:`: the encoder state machine against a model of a
//! stateful V4L2 H.264 encoder at the ioctl level (no virtual H.264
//! encoder exists in Debian's kernel). The model has formats, controls
//! with ranges and menus, two mmap queues that take and give back buffers
//! as vb2 does, copies each OUTPUT buffer's timestamp to the CAPTURE
//! buffer coded from it, and "encodes" by returning the access units of a
//! committed H.264 fixture; it checks every raw frame it gets (the
//! capture's luma at the agreed stride, neutral chroma). Raw frames come
//! from a model camera; the coded frames go through the same
//! `CameraSource` and `H264Flow` as the daemon's, so the whole path from
//! raw frame to motion field runs here, and each field is compared with
//! the fixture decoded directly.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use nix::errno::Errno;
use piflow::app::source::{CameraSource, FrameSource};
use piflow::camera::v4l2::ffi::{
    fourcc, Capability, Fract, QueryCtrl, Timeval, BUF_FLAG_ERROR, CAP_DEVICE_CAPS, CAP_STREAMING,
};
use piflow::camera::v4l2m2m::encoder::BUFFERS;
use piflow::camera::v4l2m2m::ffi::*;
use piflow::camera::v4l2m2m::io::{Dequeued, M2mIo, Queue, Ready};
use piflow::camera::v4l2m2m::{M2mBackend, M2mConfig, M2mCounters, Opener};
use piflow::camera::{PayloadKind, SourceError, VideoBackend, VideoFrame};
use piflow::estimation::flow::h264::{access_units, H264Flow};
use piflow::estimation::flow::{FlowEstimator, MotionField, Payload};
use piflow::estimation::frame::SensorFrame;
use piflow::estimation::motion::camera::CameraModel;

mod common;
use common::alloc_counter::allocations;

const W: u32 = 256;
const H: u32 = 192;
/// The model's row pitch: wider than a row, as real encoders align it.
const STRIDE: u32 = 320;
/// Capture times: frame `i` at `T0 + i · DT`.
const T0: u64 = 5_000_000;
const DT: u64 = 33_333;

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/h264")
            .join(name),
    )
    .expect("fixture")
}

/// The access units of a fixture holding a picture, the parameter sets
/// in front of the first.
fn units(name: &str) -> Vec<Vec<u8>> {
    let stream = fixture(name);
    let mut out: Vec<Vec<u8>> = Vec::new();
    let mut carry = Vec::new();
    for au in access_units(&stream) {
        carry.extend_from_slice(au);
        if piflow::estimation::flow::h264::holds_picture(&carry) {
            out.push(std::mem::take(&mut carry));
        }
    }
    out
}

/// The luma value of pixel (x, y) of the raw frame taken at `t_us`.
fn pixel(t_us: u64, x: usize, y: usize) -> u8 {
    ((t_us / DT) as usize * 7 + x + 3 * y) as u8
}

/// A camera of `W`×`H` luma frames at 30 fps (its own clock).
struct Camera {
    next: u64,
    frames: u64,
}

impl VideoBackend for Camera {
    fn kind(&self) -> PayloadKind {
        PayloadKind::Luma
    }
    fn max_frame_bytes(&self) -> usize {
        (W * H) as usize
    }
    fn next(&mut self, video: &mut VideoFrame, _: &mut SensorFrame) -> Result<bool, SourceError> {
        if self.next == self.frames {
            return Ok(false);
        }
        let t = T0 + self.next * DT;
        self.next += 1;
        video.data.clear();
        for y in 0..H as usize {
            video.data.extend((0..W as usize).map(|x| pixel(t, x, y)));
        }
        video.t_us = t;
        (video.width, video.height, video.motion) = (W, H, true);
        Ok(true)
    }
    fn camera(&self) -> Option<CameraModel> {
        None
    }
    fn live(&self) -> bool {
        true
    }
}

/// What a model encoder does wrong, and when (counted in coded frames).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    None,
    /// The coded frame `n` comes back with V4L2_BUF_FLAG_ERROR.
    ErrorFlag(usize),
    /// Nothing comes back after `n` coded frames.
    Stall(usize),
    /// The device goes away after `n` coded frames (POLLERR, ENODEV).
    Vanish(usize),
    /// EOS after `n` coded frames.
    Eos(usize),
    /// Coded frame `n` comes back with a timestamp no raw frame had.
    WrongTimestamp(usize),
    /// The encoder holds one raw frame before coding it.
    OneFrameLate,
    /// SPS and PPS in a buffer of their own (timestamp 0) before frame 0.
    SeparateHeader,
}

/// How a model encoder is built.
#[derive(Clone, Debug)]
struct Model {
    stream: &'static str,
    fault: Fault,
    /// Profiles its menu offers.
    profiles: Vec<i32>,
    /// Raw formats it takes.
    inputs: Vec<u32>,
    /// The I-period control's maximum.
    i_period_max: i32,
}

impl Default for Model {
    fn default() -> Self {
        Self {
            stream: "translate.h264",
            fault: Fault::None,
            profiles: vec![0, 1, 2, 4],
            inputs: vec![fourcc(b"YU12"), fourcc(b"NV12")],
            i_period_max: 600,
        }
    }
}

#[derive(Clone, Default)]
struct Buf {
    planes: Vec<Vec<u8>>,
    bytesused: u32,
    timestamp: Timeval,
    flags: u32,
}

/// What the model saw, for the test to read after the fact.
#[derive(Debug, Default)]
struct Seen {
    /// The ioctls, in order ("S_FMT CAPTURE", "S_CTRL 0x990a6b=0", …).
    calls: Vec<String>,
    /// Raw frames whose luma or chroma was not what the camera gave.
    bad_frames: Vec<String>,
    opens: usize,
}

struct FakeEncoder {
    model: Model,
    seen: Arc<Mutex<Seen>>,
    units: Vec<Vec<u8>>,
    coded: usize,
    formats: [Option<PixFormatMplane>; 2],
    controls: Vec<(u32, i32)>,
    buffers: [Vec<Buf>; 2],
    /// Queued buffers, in order.
    queued: [VecDeque<u32>; 2],
    /// Buffers ready to be dequeued.
    done: [VecDeque<u32>; 2],
    streaming: [bool; 2],
    events: VecDeque<u32>,
    gone: bool,
    header_sent: bool,
}

impl FakeEncoder {
    fn new(model: Model, seen: Arc<Mutex<Seen>>) -> Self {
        let units = units(model.stream);
        Self {
            model,
            seen,
            units,
            coded: 0,
            formats: [None, None],
            controls: Vec::new(),
            buffers: [Vec::new(), Vec::new()],
            queued: [VecDeque::new(), VecDeque::new()],
            done: [VecDeque::new(), VecDeque::new()],
            streaming: [false; 2],
            events: VecDeque::new(),
            gone: false,
            header_sent: false,
        }
    }

    fn log(&self, call: String) {
        self.seen.lock().unwrap().calls.push(call);
    }

    fn check_alive(&self) -> Result<(), Errno> {
        if self.gone {
            Err(Errno::ENODEV)
        } else {
            Ok(())
        }
    }

    /// Checks a raw frame: the camera's luma in every row at the stride,
    /// grey everywhere else.
    fn check_raw(&self, buf: &Buf) {
        let t = micros_of(buf.timestamp).unwrap_or(0);
        let plane = &buf.planes[0];
        let stride = STRIDE as usize;
        for (i, &b) in plane.iter().enumerate() {
            let (x, y) = (i % stride, i / stride);
            let want = if x < W as usize && y < H as usize {
                pixel(t, x, y)
            } else {
                128
            };
            if b != want {
                let text = format!("frame at {t}: byte {i} is {b}, not {want}");
                self.seen.lock().unwrap().bad_frames.push(text);
                return;
            }
        }
    }

    /// Codes queued raw frames into queued CAPTURE buffers while both are
    /// there, as the device would between two ioctls.
    fn run(&mut self) {
        if !(self.streaming[0] && self.streaming[1]) || self.gone {
            return;
        }
        let hold = usize::from(self.model.fault == Fault::OneFrameLate);
        while self.queued[0].len() > hold && !self.queued[1].is_empty() {
            if self.fault_now() {
                return;
            }
            if self.model.fault == Fault::SeparateHeader && !self.header_sent {
                self.send_header();
                continue;
            }
            let raw = self.queued[0].pop_front().unwrap();
            self.check_raw(&self.buffers[0][raw as usize]);
            self.done[0].push_back(raw);
            let stamp = self.buffers[0][raw as usize].timestamp;
            let unit = &self.units[self.coded % self.units.len()];
            let out = self.queued[1].pop_front().unwrap();
            let b = &mut self.buffers[1][out as usize];
            b.planes[0][..unit.len()].copy_from_slice(unit);
            b.bytesused = unit.len() as u32;
            b.timestamp = stamp;
            b.flags = if self.coded == 0 {
                BUF_FLAG_KEYFRAME
            } else {
                0
            };
            match self.model.fault {
                Fault::ErrorFlag(n) if n == self.coded => b.flags |= BUF_FLAG_ERROR,
                Fault::WrongTimestamp(n) if n == self.coded => b.timestamp = timeval_of(1),
                _ => {}
            }
            self.done[1].push_back(out);
            self.coded += 1;
        }
    }

    /// The parameter sets of the first unit, alone, with timestamp 0.
    fn send_header(&mut self) {
        self.header_sent = true;
        let first = self.units[0].clone();
        let slice = first
            .windows(4)
            .position(|w| w[..3] == [0, 0, 1] && w[3] & 0x1f == 5)
            .expect("IDR slice");
        let out = self.queued[1].pop_front().unwrap();
        let b = &mut self.buffers[1][out as usize];
        b.planes[0][..slice].copy_from_slice(&first[..slice]);
        b.bytesused = slice as u32;
        b.timestamp = Timeval::default();
        b.flags = 0;
        self.done[1].push_back(out);
    }

    /// Applies a fault due at this coded frame; true if coding stops.
    fn fault_now(&mut self) -> bool {
        match self.model.fault {
            Fault::Stall(n) if self.coded >= n => true,
            Fault::Vanish(n) if self.coded >= n => {
                self.gone = true;
                true
            }
            Fault::Eos(n) if self.coded >= n => {
                if self.events.is_empty() {
                    self.events.push_back(EVENT_EOS);
                }
                true
            }
            _ => false,
        }
    }

    fn control_range(&self, id: u32) -> Option<(i32, i32)> {
        let profiles = &self.model.profiles;
        match id {
            CID_H264_PROFILE => Some((*profiles.iter().min()?, *profiles.iter().max()?)),
            CID_H264_LEVEL => Some((0, 13)),
            CID_H264_I_PERIOD => Some((0, self.model.i_period_max)),
            CID_H264_ENTROPY_MODE | CID_REPEAT_SEQ_HEADER | CID_HEADER_MODE => Some((0, 1)),
            CID_BITRATE => Some((25_000, 25_000_000)),
            _ => None,
        }
    }
}

impl M2mIo for FakeEncoder {
    fn query_caps(&mut self) -> Result<Capability, Errno> {
        self.log("QUERYCAP".into());
        let mut cap = Capability {
            driver: [0; 16],
            card: [0; 32],
            bus_info: [0; 32],
            version: 0,
            capabilities: CAP_DEVICE_CAPS | CAP_VIDEO_M2M_MPLANE | CAP_STREAMING,
            device_caps: CAP_VIDEO_M2M_MPLANE | CAP_STREAMING,
            reserved: [0; 3],
        };
        cap.card[..10].copy_from_slice(b"model-h264");
        Ok(cap)
    }

    fn enum_format(&mut self, queue: Queue, index: u32) -> Result<u32, Errno> {
        let formats = match queue {
            Queue::Capture => vec![fourcc(b"H264"), fourcc(b"MJPG")],
            Queue::Output => self.model.inputs.clone(),
        };
        formats.get(index as usize).copied().ok_or(Errno::EINVAL)
    }

    fn set_format(&mut self, queue: Queue, f: &mut PixFormatMplane) -> Result<(), Errno> {
        self.log(format!("S_FMT {queue:?}"));
        if !self.buffers[queue.slot()].is_empty() {
            return Err(Errno::EBUSY);
        }
        match queue {
            Queue::Capture => {
                f.pixelformat = fourcc(b"H264");
                f.plane_fmt[0].sizeimage = f.plane_fmt[0].sizeimage.max(64 * 1024);
            }
            Queue::Output => {
                // The stateful encoder interface: the coded format first.
                if self.formats[Queue::Capture.slot()].is_none() {
                    return Err(Errno::EINVAL);
                }
                if !self.model.inputs.contains(&f.pixelformat) {
                    f.pixelformat = self.model.inputs[0];
                }
                f.plane_fmt[0].bytesperline = STRIDE;
                f.plane_fmt[0].sizeimage = STRIDE * f.height * 3 / 2;
            }
        }
        f.num_planes = 1;
        self.formats[queue.slot()] = Some(*f);
        Ok(())
    }

    fn set_frame_interval(&mut self, interval: Fract) -> Result<Fract, Errno> {
        self.log(format!(
            "S_PARM {}/{}",
            interval.numerator, interval.denominator
        ));
        Ok(interval)
    }

    fn query_control(&mut self, id: u32) -> Result<QueryCtrl, Errno> {
        let (minimum, maximum) = self.control_range(id).ok_or(Errno::EINVAL)?;
        Ok(QueryCtrl {
            id,
            kind: 1,
            name: [0; 32],
            minimum,
            maximum,
            step: 1,
            default_value: minimum,
            flags: 0,
            reserved: [0; 2],
        })
    }

    fn query_menu(&mut self, id: u32, index: u32) -> Result<(), Errno> {
        match id {
            CID_H264_PROFILE if self.model.profiles.contains(&(index as i32)) => Ok(()),
            CID_H264_LEVEL if index <= 13 => Ok(()),
            _ => Err(Errno::EINVAL),
        }
    }

    fn set_control(&mut self, id: u32, value: i32) -> Result<i32, Errno> {
        self.log(format!("S_CTRL {id:#x}={value}"));
        let (min, max) = self.control_range(id).ok_or(Errno::EINVAL)?;
        if id == CID_H264_PROFILE && !self.model.profiles.contains(&value) {
            return Err(Errno::EINVAL);
        }
        if !(min..=max).contains(&value) {
            return Err(Errno::ERANGE);
        }
        self.controls.push((id, value));
        Ok(value)
    }

    fn request_buffers(&mut self, queue: Queue, count: u32) -> Result<u32, Errno> {
        self.log(format!("REQBUFS {queue:?} {count}"));
        let format = self.formats[queue.slot()].ok_or(Errno::EINVAL)?;
        let size = format.plane_fmt[0].sizeimage as usize;
        let buf = Buf {
            planes: vec![vec![0; size]],
            ..Buf::default()
        };
        self.buffers[queue.slot()] = vec![buf; count as usize];
        Ok(count)
    }

    fn map_buffer(&mut self, queue: Queue, index: u32) -> Result<(), Errno> {
        self.check_alive()?;
        match self.buffers[queue.slot()].get(index as usize) {
            Some(_) => Ok(()),
            None => Err(Errno::EINVAL),
        }
    }

    fn plane(&mut self, queue: Queue, index: u32, plane: usize) -> Option<&mut [u8]> {
        let b = self.buffers[queue.slot()].get_mut(index as usize)?;
        b.planes.get_mut(plane).map(|p| p.as_mut_slice())
    }

    fn queue_buffer(
        &mut self,
        queue: Queue,
        index: u32,
        bytesused: &[u32],
        timestamp: Timeval,
    ) -> Result<(), Errno> {
        self.check_alive()?;
        let slot = queue.slot();
        let b = self.buffers[slot]
            .get_mut(index as usize)
            .ok_or(Errno::EINVAL)?;
        if self.queued[slot].contains(&index) || self.done[slot].contains(&index) {
            return Err(Errno::EINVAL);
        }
        if queue == Queue::Output {
            // A raw frame fills its plane.
            if bytesused.first() != Some(&(b.planes[0].len() as u32)) {
                return Err(Errno::EINVAL);
            }
            b.timestamp = timestamp;
        }
        self.queued[slot].push_back(index);
        self.run();
        Ok(())
    }

    fn dequeue_buffer(&mut self, queue: Queue) -> Result<Dequeued, Errno> {
        self.check_alive()?;
        let slot = queue.slot();
        if !self.streaming[slot] {
            return Err(Errno::EINVAL);
        }
        let index = self.done[slot].pop_front().ok_or(Errno::EAGAIN)?;
        let b = &self.buffers[slot][index as usize];
        Ok(Dequeued {
            index,
            bytesused: b.bytesused,
            flags: b.flags,
            timestamp: b.timestamp,
        })
    }

    fn stream(&mut self, queue: Queue, on: bool) -> Result<(), Errno> {
        self.log(format!("STREAM{} {queue:?}", if on { "ON" } else { "OFF" }));
        if self.buffers[queue.slot()].is_empty() {
            return Err(Errno::EINVAL);
        }
        self.streaming[queue.slot()] = on;
        self.run();
        Ok(())
    }

    fn subscribe_event(&mut self, kind: u32) -> Result<(), Errno> {
        self.log(format!("SUBSCRIBE {kind}"));
        Ok(())
    }

    fn dequeue_event(&mut self) -> Result<u32, Errno> {
        self.events.pop_front().ok_or(Errno::ENOENT)
    }

    fn poll(&mut self, timeout: Duration) -> Result<Ready, Errno> {
        let ready = Ready {
            capture: !self.done[1].is_empty(),
            output: !self.done[0].is_empty(),
            event: !self.events.is_empty(),
            error: self.gone,
        };
        if ready == Ready::default() {
            std::thread::sleep(timeout);
        }
        Ok(ready)
    }
}

/// An `M2mBackend` on the model camera (`frames` frames) and model
/// encoders built from `model` (a new one at each opening).
fn encoder_backend(model: Model, frames: u64) -> (M2mBackend, Arc<Mutex<Seen>>) {
    let config = M2mConfig::parse(
        "/dev/model-encoder,capture=/dev/model-camera,width=256,height=192,fps=30",
        480,
        480,
        30.0,
    )
    .expect("config");
    let seen = Arc::new(Mutex::new(Seen::default()));
    let for_opener = Arc::clone(&seen);
    let opener: Opener = Box::new(move |_: &M2mConfig| {
        for_opener.lock().unwrap().opens += 1;
        let io = FakeEncoder::new(model.clone(), Arc::clone(&for_opener));
        Ok(Box::new(io) as Box<dyn M2mIo>)
    });
    let camera = Box::new(Camera { next: 0, frames });
    (M2mBackend::with_parts(config, camera, opener), seen)
}

/// The fixture's motion fields, decoded directly.
fn expected_fields(stream: &str) -> Vec<MotionField> {
    let mut flow = H264Flow::new();
    units(stream)
        .iter()
        .map(|au| {
            let mut field = MotionField::new(0, 0);
            flow.estimate(Payload::H264(au), &mut field)
                .expect("decode");
            field
        })
        .collect()
}

/// Runs a source until it ends or fails; the frames' times and fields.
fn run(source: &mut CameraSource) -> (Vec<(u64, MotionField)>, Option<String>) {
    let mut frame = SensorFrame::boxed();
    let mut got = Vec::new();
    loop {
        match source.next_frame(&mut frame) {
            Ok(true) => got.push((frame.t_us, frame.field.clone())),
            Ok(false) => return (got, None),
            Err(e) => return (got, Some(e.0)),
        }
    }
}

fn camera_source(backend: M2mBackend) -> CameraSource {
    CameraSource::new(Box::new(backend), Box::new(H264Flow::new()))
}

#[test]
fn raw_frames_become_the_encoders_motion_fields_at_their_capture_times() {
    let (backend, seen) = encoder_backend(Model::default(), 24);
    let mut source = camera_source(backend);
    let (got, error) = run(&mut source);
    assert_eq!(error, None);
    let want = expected_fields("translate.h264");
    assert_eq!(got.len(), 24);
    for (i, ((t, field), want)) in got.iter().zip(&want).enumerate() {
        assert_eq!(*t, T0 + i as u64 * DT, "frame {i}: paired by its timestamp");
        assert_eq!((field.width, field.height), (W, H));
        assert_eq!(field.vectors[..], want.vectors[..], "frame {i}");
        assert_eq!(field.vectors.is_empty(), i == 0, "frame {i}");
    }
    let seen = seen.lock().unwrap();
    assert!(seen.bad_frames.is_empty(), "{:?}", seen.bad_frames);
    let stats = source.stream_stats();
    let m2m = stats.m2m.expect("encoder counters");
    assert_eq!(
        m2m,
        M2mCounters {
            opens: 1,
            frames_in: 24,
            frames_out: 24,
            ..M2mCounters::default()
        }
    );
    let h264 = stats.h264.expect("decoder counters");
    assert_eq!((h264.access_units, h264.inter, h264.intra), (24, 23, 1));
}

#[test]
fn formats_then_controls_then_buffers_then_streaming() {
    let (backend, seen) = encoder_backend(Model::default(), 2);
    let mut source = camera_source(backend);
    run(&mut source);
    let calls = seen.lock().unwrap().calls.clone();
    let expected = [
        "QUERYCAP".to_string(),
        "S_FMT Capture".into(),
        "S_FMT Output".into(),
        "S_PARM 1000/30000".into(),
        format!("S_CTRL {CID_H264_PROFILE:#x}={PROFILE_BASELINE}"),
        format!("S_CTRL {CID_H264_LEVEL:#x}=11"),
        format!("S_CTRL {CID_H264_ENTROPY_MODE:#x}={ENTROPY_CAVLC}"),
        format!("S_CTRL {CID_H264_I_PERIOD:#x}=600"),
        format!("S_CTRL {CID_REPEAT_SEQ_HEADER:#x}=1"),
        format!("S_CTRL {CID_HEADER_MODE:#x}=1"),
        format!("REQBUFS Output {BUFFERS}"),
        format!("REQBUFS Capture {BUFFERS}"),
        format!("SUBSCRIBE {EVENT_EOS}"),
        "STREAMON Output".into(),
        "STREAMON Capture".into(),
    ];
    assert_eq!(calls, expected);
    // YU12 is the model's first input format, but NV12 is asked for first.
    let notices: Vec<String> = std::iter::from_fn(|| source.take_notice())
        .map(|n| n.text)
        .collect();
    assert!(
        notices[0].contains("H.264 Baseline level 4, I-period 600, from NV12 256x192"),
        "{notices:?}"
    );
}

#[test]
fn a_late_encoder_and_a_separate_header_still_pair_every_frame() {
    for fault in [Fault::OneFrameLate, Fault::SeparateHeader] {
        let model = Model {
            fault,
            ..Model::default()
        };
        let (backend, _) = encoder_backend(model, 12);
        let mut source = camera_source(backend);
        let (got, error) = run(&mut source);
        assert_eq!(error, None, "{fault:?}");
        let want = expected_fields("translate.h264");
        // One frame late: the last raw frame is still in the encoder when
        // the camera ends.
        let n = if fault == Fault::OneFrameLate { 11 } else { 12 };
        assert_eq!(got.len(), n, "{fault:?}");
        for (i, (t, field)) in got.iter().enumerate() {
            assert_eq!(*t, T0 + i as u64 * DT, "{fault:?} frame {i}");
            assert_eq!(
                field.vectors[..],
                want[i].vectors[..],
                "{fault:?} frame {i}"
            );
        }
        let m2m = source.stream_stats().m2m.unwrap();
        assert_eq!(m2m.headers, u64::from(fault == Fault::SeparateHeader));
        assert_eq!((m2m.lost, m2m.unpaired), (0, 0), "{fault:?}");
    }
}

#[test]
fn a_buffer_with_the_error_flag_is_a_frame_without_motion() {
    let model = Model {
        fault: Fault::ErrorFlag(5),
        ..Model::default()
    };
    let (backend, _) = encoder_backend(model, 10);
    let mut source = camera_source(backend);
    let (got, error) = run(&mut source);
    assert_eq!(error, None);
    assert_eq!(got.len(), 10);
    assert_eq!(got[5].0, T0 + 5 * DT, "its time starts the next interval");
    assert!(got[5].1.vectors.is_empty());
    assert!(!got[6].1.vectors.is_empty());
    let m2m = source.stream_stats().m2m.unwrap();
    assert_eq!((m2m.buffer_errors, m2m.frames_out), (1, 9));
}

#[test]
fn a_coded_frame_of_an_unknown_time_is_dropped_and_counted() {
    let model = Model {
        fault: Fault::WrongTimestamp(3),
        ..Model::default()
    };
    let (backend, _) = encoder_backend(model, 8);
    let mut source = camera_source(backend);
    let (got, error) = run(&mut source);
    assert_eq!(error, None);
    let times: Vec<u64> = got.iter().map(|(t, _)| (t - T0) / DT).collect();
    assert_eq!(times, [0, 1, 2, 4, 5, 6, 7]);
    let m2m = source.stream_stats().m2m.unwrap();
    assert_eq!((m2m.unpaired, m2m.lost), (1, 1));
}

#[test]
fn a_stalled_vanished_or_stopped_encoder_is_closed_and_reopened() {
    for (fault, words) in [
        (Fault::Stall(3), "no coded frame for 333 ms"),
        (Fault::Vanish(3), "ENODEV"),
        (Fault::Eos(3), "EOS"),
    ] {
        let model = Model {
            fault,
            ..Model::default()
        };
        let (backend, seen) = encoder_backend(model, 40);
        let mut source = camera_source(backend);
        let (got, error) = run(&mut source);
        let error = error.expect("failed");
        assert!(
            error.contains("/dev/model-encoder") && error.contains(words),
            "{error}"
        );
        assert_eq!(got.len(), 3, "{fault:?}");
        // The retry: a new encoder, starting with an IDR frame.
        let (again, error) = run(&mut source);
        assert!(error.is_some(), "{fault:?}: fails again after 3");
        assert_eq!(again.len(), 3, "{fault:?}");
        assert!(again[0].1.vectors.is_empty() && !again[1].1.vectors.is_empty());
        assert!(again[0].0 > got[2].0, "{fault:?}: later frames");
        let m2m = source.stream_stats().m2m.unwrap();
        assert_eq!(m2m.opens, 2, "{fault:?}");
        let stalls = u64::from(matches!(fault, Fault::Stall(_)));
        assert_eq!((m2m.stalls, m2m.failures), (2 * stalls, 2 - 2 * stalls));
        assert_eq!(seen.lock().unwrap().opens, 2);
    }
}

#[test]
fn an_encoder_without_baseline_is_refused_naming_what_it_offers() {
    let model = Model {
        profiles: vec![2, 4],
        ..Model::default()
    };
    let (backend, _) = encoder_backend(model, 4);
    let mut source = camera_source(backend);
    let (got, error) = run(&mut source);
    assert!(got.is_empty());
    let error = error.expect("refused");
    assert!(
        error.contains("refuses the Baseline profile (it offers Main, High)"),
        "{error}"
    );
    let model = Model {
        profiles: vec![1, 2],
        ..Model::default()
    };
    let (backend, seen) = encoder_backend(model, 4);
    let mut source = camera_source(backend);
    assert_eq!(run(&mut source).1, None, "Constrained Baseline will do");
    let calls = seen.lock().unwrap().calls.clone();
    assert!(
        calls.contains(&format!("S_CTRL {CID_H264_PROFILE:#x}=1")),
        "{calls:?}"
    );
}

#[test]
fn cabac_output_is_refused_naming_the_entropy_mode() {
    let model = Model {
        stream: "cabac.h264",
        ..Model::default()
    };
    let (backend, _) = encoder_backend(model, 4);
    let mut source = camera_source(backend);
    let error = run(&mut source).1.expect("refused");
    assert!(
        error.contains("CABAC") && error.contains("entropy_coding_mode_flag = 1"),
        "{error}"
    );
}

#[test]
fn an_input_format_the_encoder_lacks_is_refused_naming_its_own() {
    let model = Model {
        inputs: vec![fourcc(b"RGB3")],
        ..Model::default()
    };
    let (backend, _) = encoder_backend(model, 4);
    let mut source = camera_source(backend);
    let error = run(&mut source).1.expect("refused");
    assert!(
        error.contains("takes RGB3 as input, not NV12 or YU12"),
        "{error}"
    );
}

#[test]
fn the_frame_path_allocates_nothing_once_warm() {
    let (backend, _) = encoder_backend(Model::default(), 24);
    let mut source = camera_source(backend);
    let mut frame = SensorFrame::boxed();
    for _ in 0..8 {
        assert!(source.next_frame(&mut frame).expect("frame"));
    }
    let before = allocations();
    for _ in 8..24 {
        assert!(source.next_frame(&mut frame).expect("frame"));
        assert!(!frame.field.vectors.is_empty());
    }
    assert_eq!(allocations() - before, 0, "allocations over 16 frames");
}

#[path = "common/named.rs"]
mod named;

#[test]
fn the_encoders_and_the_decoders_counters_reach_the_link() {
    let model = Model {
        fault: Fault::ErrorFlag(5),
        ..Model::default()
    };
    let (backend, _) = encoder_backend(model, 20);
    let sent = named::named_values(Box::new(camera_source(backend)), 3);
    for (name, value) in [
        ("M2M_OPENS", 1),
        ("M2M_IN", 20),
        ("M2M_OUT", 19),
        ("M2M_BUFERR", 1),
        ("M2M_LOST", 0),
        ("M2M_STALL", 0),
        ("H264_AU", 19),
        ("H264_INTER", 18),
        ("H264_INTRA", 1),
        ("H264_ERR", 0),
    ] {
        assert_eq!(named::last(&sent, name), Some(value), "{name}: {sent:?}");
    }
}
