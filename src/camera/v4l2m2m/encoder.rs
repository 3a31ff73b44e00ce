//! The stateful encoder's state machine over an [`M2mIo`]: format
//! negotiation (coded format on CAPTURE first, then the raw format on
//! OUTPUT), the codec controls, mmap buffers, STREAMON; then raw frames
//! in ([`Encoder::push`]) and coded frames out ([`Encoder::pull`]), paired
//! by the timestamp the encoder copies from each OUTPUT buffer to the
//! CAPTURE buffer coded from it.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use nix::errno::Errno;

use super::ffi::*;
use super::io::{Dequeued, M2mIo, Queue};
use super::{M2mConfig, M2mCounters};
use crate::camera::v4l2::ffi::{fourcc, Fract, Timeval, BUF_FLAG_ERROR, CAP_DEVICE_CAPS};
use crate::camera::v4l2::ffi::{CAP_STREAMING, FIELD_NONE};
use crate::camera::v4l2::luma::{fourcc_text, PixelFormat};
use crate::camera::SourceError;
use crate::estimation::flow::h264::holds_picture;
use crate::estimation::time::Micros;

/// Buffers asked for on each queue.
pub const BUFFERS: u32 = 4;
/// Raw frames in the encoder at most before it counts as stalled.
pub const MAX_IN_FLIGHT: usize = BUFFERS as usize;
/// Room kept for parameter sets sent in a buffer of their own.
pub const HEADER_BYTES: usize = 4096;
/// Highest number of formats enumerated per queue.
const MAX_FORMATS: u32 = 64;

/// The coded format.
const H264: u32 = fourcc(b"H264");

/// Why a frame could not go through the encoder.
#[derive(Debug)]
pub enum M2mError {
    /// Nothing came back within the timeout.
    Timeout(Duration),
    /// The encoder stopped (EOS event, or its last buffer came back).
    Stopped(&'static str),
    /// The device failed or vanished.
    Failed(SourceError),
}

/// A coded frame taken from the encoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Coded {
    /// The capture time of the raw frame it was coded from, µs.
    pub t_us: Micros,
    /// The encoder marked it damaged, or it did not fit: no data.
    pub damaged: bool,
    /// A key (IDR) frame.
    pub keyframe: bool,
}

/// What the encoder agreed to.
#[derive(Clone, Debug, PartialEq)]
pub struct Agreed {
    /// Driver name.
    pub driver: String,
    /// Device name.
    pub card: String,
    /// The raw format fed in.
    pub input: PixelFormat,
    /// The profile set.
    pub profile: &'static str,
    /// The level set, if the encoder took it.
    pub level: Option<&'static str>,
    /// The I-frame period set, if the encoder has the control.
    pub i_period: Option<i32>,
    /// Bytes of a CAPTURE buffer.
    pub coded_bytes: usize,
}

/// The layout of the OUTPUT buffers.
#[derive(Clone, Copy, Debug, Default)]
struct RawLayout {
    width: usize,
    height: usize,
    /// Bytes from one luma row to the next.
    stride: usize,
    planes: usize,
    /// Bytes of each plane.
    sizes: [u32; MAX_PLANES],
}

/// An open, streaming encoder; closed on drop (the device closes its
/// queues and mappings).
pub struct Encoder {
    io: Box<dyn M2mIo>,
    /// The device node, for messages.
    name: String,
    raw: RawLayout,
    /// OUTPUT buffers not queued.
    free: Vec<u32>,
    /// Timestamps of the raw frames queued, oldest first.
    pending: VecDeque<Micros>,
    /// Parameter sets that came in a buffer of their own, for the next
    /// coded frame.
    header: Vec<u8>,
    /// What was agreed at the start.
    pub agreed: Agreed,
    /// Settings the encoder did not take as asked (for the operator).
    pub notices: Vec<String>,
}

impl Encoder {
    /// Negotiates formats and controls on `io`, maps and queues the
    /// buffers and starts both queues.
    pub fn open(io: Box<dyn M2mIo>, config: &M2mConfig) -> Result<Self, SourceError> {
        let mut e = Self {
            io,
            name: config.encoder.display().to_string(),
            raw: RawLayout::default(),
            free: Vec::with_capacity(BUFFERS as usize),
            pending: VecDeque::with_capacity(MAX_IN_FLIGHT + 1),
            header: Vec::with_capacity(HEADER_BYTES),
            agreed: Agreed {
                driver: String::new(),
                card: String::new(),
                input: PixelFormat::Nv12,
                profile: "",
                level: None,
                i_period: None,
                coded_bytes: 0,
            },
            notices: Vec::new(),
        };
        e.check_caps()?;
        e.set_coded_format(config)?;
        e.set_raw_format(config)?;
        e.set_frame_rate(config);
        e.set_controls(config)?;
        e.map_buffers()?;
        e.start()?;
        Ok(e)
    }

    /// A refusal as an error naming the device.
    fn fail(&self, text: impl std::fmt::Display) -> SourceError {
        SourceError(format!("v4l2m2m: {}: {text}", self.name))
    }

    fn ioctl(&self, what: &str, e: Errno) -> SourceError {
        self.fail(format_args!("{what}: {e}"))
    }

    fn check_caps(&mut self) -> Result<(), SourceError> {
        let cap = self
            .io
            .query_caps()
            .map_err(|e| self.ioctl("not a V4L2 device (QUERYCAP)", e))?;
        let caps = if cap.capabilities & CAP_DEVICE_CAPS != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        };
        let text = |b: &[u8]| {
            let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
            String::from_utf8_lossy(&b[..end]).into_owned()
        };
        self.agreed.driver = text(&cap.driver);
        self.agreed.card = text(&cap.card);
        let need = CAP_VIDEO_M2M_MPLANE | CAP_STREAMING;
        if caps & need != need {
            return Err(self.fail(format_args!(
                "{} is not a multi-planar memory-to-memory device (capabilities {caps:#010x})",
                self.agreed.card
            )));
        }
        Ok(())
    }

    /// The formats `queue` offers.
    fn formats(&mut self, queue: Queue) -> Vec<u32> {
        (0..MAX_FORMATS)
            .map_while(|i| self.io.enum_format(queue, i).ok())
            .collect()
    }

    /// H.264 on CAPTURE, set first as the stateful encoder interface asks.
    fn set_coded_format(&mut self, config: &M2mConfig) -> Result<(), SourceError> {
        let offered = self.formats(Queue::Capture);
        if !offered.contains(&H264) {
            return Err(self.fail(format_args!(
                "the encoder codes {} only, not H264",
                names(&offered)
            )));
        }
        let mut format = PixFormatMplane {
            width: config.capture.width,
            height: config.capture.height,
            pixelformat: H264,
            field: FIELD_NONE,
            num_planes: 1,
            ..PixFormatMplane::default()
        };
        format.plane_fmt[0].sizeimage = config.coded_bytes() as u32;
        self.io
            .set_format(Queue::Capture, &mut format)
            .map_err(|e| self.ioctl("S_FMT (H264 on CAPTURE)", e))?;
        if format.pixelformat != H264 {
            return Err(self.fail("the encoder refused H264 on its CAPTURE queue"));
        }
        self.agreed.coded_bytes = format.plane_fmt[0].sizeimage as usize;
        Ok(())
    }

    /// The raw format on OUTPUT: the one asked for, else NV12 or YU12.
    fn set_raw_format(&mut self, config: &M2mConfig) -> Result<(), SourceError> {
        let offered = self.formats(Queue::Output);
        let wanted: &[PixelFormat] = match &config.input {
            Some(f) => std::slice::from_ref(f),
            None => &[PixelFormat::Nv12, PixelFormat::Yu12],
        };
        let input = wanted
            .iter()
            .copied()
            .find(|f| offered.contains(&f.fourcc()))
            .ok_or_else(|| {
                self.fail(format_args!(
                    "the encoder takes {} as input, not {}",
                    names(&offered),
                    wanted
                        .iter()
                        .map(|f| f.name())
                        .collect::<Vec<_>>()
                        .join(" or ")
                ))
            })?;
        let (width, height) = (config.capture.width, config.capture.height);
        let mut format = PixFormatMplane {
            width,
            height,
            pixelformat: input.fourcc(),
            field: FIELD_NONE,
            num_planes: 1,
            ..PixFormatMplane::default()
        };
        self.io
            .set_format(Queue::Output, &mut format)
            .map_err(|e| self.ioctl("S_FMT (raw frames on OUTPUT)", e))?;
        if format.pixelformat != input.fourcc() || (format.width, format.height) != (width, height)
        {
            return Err(self.fail(format_args!(
                "asked for {} {width}x{height} input, the encoder offers {} {}x{}",
                input.name(),
                fourcc_text(format.pixelformat),
                format.width,
                format.height
            )));
        }
        self.agreed.input = input;
        self.raw = layout(&format)
            .ok_or_else(|| self.fail("the encoder's raw planes are too small for the frame"))?;
        Ok(())
    }

    /// The frame rate, as information for the rate control (not needed to
    /// code: a refusal is told, not an error).
    fn set_frame_rate(&mut self, config: &M2mConfig) {
        let per_thousand = (config.capture.fps * 1000.0).round() as u32;
        let interval = Fract {
            numerator: 1000,
            denominator: per_thousand.max(1),
        };
        if let Err(e) = self.io.set_frame_interval(interval) {
            self.notices
                .push(format!("the encoder's frame rate cannot be set ({e})"));
        }
    }

    /// Baseline profile (required), then level, CAVLC, the I-frame period,
    /// no B frames, headers with every I frame, bit rate.
    fn set_controls(&mut self, config: &M2mConfig) -> Result<(), SourceError> {
        self.agreed.profile = self.set_profile()?;
        if let Some(level) = config.level {
            match self.io.set_control(CID_H264_LEVEL, level as i32) {
                Ok(v) if v == level as i32 => self.agreed.level = Some(H264_LEVELS[level]),
                other => self.notices.push(format!(
                    "the encoder refused level {} ({})",
                    H264_LEVELS[level],
                    refusal(other)
                )),
            }
        }
        self.optional(CID_H264_ENTROPY_MODE, ENTROPY_CAVLC, "CAVLC entropy coding");
        self.agreed.i_period = self.set_clamped(CID_H264_I_PERIOD, config.gop);
        self.set_clamped(CID_GOP_SIZE, config.gop);
        self.optional(CID_B_FRAMES, 0, "no B frames");
        self.optional(CID_REPEAT_SEQ_HEADER, 1, "repeated sequence headers");
        self.optional(
            CID_HEADER_MODE,
            HEADER_JOINED,
            "headers joined to the first frame",
        );
        if let Some(bps) = config.bitrate {
            let bps = i32::try_from(bps).unwrap_or(i32::MAX);
            self.optional(CID_BITRATE, bps, "the bit rate");
        }
        Ok(())
    }

    /// Sets a control the stream does not depend on; a refusal by an
    /// encoder that has the control is told.
    fn optional(&mut self, id: u32, value: i32, what: &str) {
        if self.io.query_control(id).is_err() {
            return;
        }
        match self.io.set_control(id, value) {
            Ok(v) if v == value => {}
            other => self
                .notices
                .push(format!("the encoder refused {what} ({})", refusal(other))),
        }
    }

    /// Sets `id` to `value` within its range; the value kept.
    fn set_clamped(&mut self, id: u32, value: u32) -> Option<i32> {
        let range = self.io.query_control(id).ok()?;
        let wanted = i32::try_from(value)
            .unwrap_or(i32::MAX)
            .clamp(range.minimum, range.maximum.max(range.minimum));
        self.io.set_control(id, wanted).ok()
    }

    /// Baseline, or Constrained Baseline; refused with what the encoder
    /// offers when it has neither.
    fn set_profile(&mut self) -> Result<&'static str, SourceError> {
        let Ok(range) = self.io.query_control(CID_H264_PROFILE) else {
            self.notices.push(
                "the encoder has no H.264 profile control: Baseline not requested \
                 (a CABAC stream will be refused)"
                    .into(),
            );
            return Ok("the encoder's own");
        };
        for profile in [PROFILE_BASELINE, PROFILE_CONSTRAINED_BASELINE] {
            let offered = self.io.query_menu(CID_H264_PROFILE, profile as u32).is_ok();
            if offered && self.io.set_control(CID_H264_PROFILE, profile) == Ok(profile) {
                return Ok(H264_PROFILES[profile as usize]);
            }
        }
        let offered: Vec<&str> = (range.minimum.max(0)..=range.maximum.max(0))
            .filter(|&i| self.io.query_menu(CID_H264_PROFILE, i as u32).is_ok())
            .map(|i| H264_PROFILES.get(i as usize).copied().unwrap_or("unknown"))
            .collect();
        Err(self.fail(format_args!(
            "the encoder refuses the Baseline profile (it offers {}); the motion vectors \
             are read from CAVLC streams only",
            if offered.is_empty() {
                "no profile".to_string()
            } else {
                offered.join(", ")
            }
        )))
    }

    /// Requests and maps the buffers of both queues; OUTPUT buffers are
    /// filled with neutral grey (the chroma stays so), CAPTURE buffers
    /// queued.
    fn map_buffers(&mut self) -> Result<(), SourceError> {
        for queue in [Queue::Output, Queue::Capture] {
            let n = self
                .io
                .request_buffers(queue, BUFFERS)
                .map_err(|e| self.ioctl("REQBUFS (mmap streaming)", e))?;
            if n == 0 {
                return Err(self.fail("the driver gave no buffers"));
            }
            for index in 0..n {
                self.io
                    .map_buffer(queue, index)
                    .map_err(|e| self.ioctl("QUERYBUF/mmap", e))?;
                if queue == Queue::Capture {
                    self.requeue(index)?;
                    continue;
                }
                for plane in 0..self.raw.planes {
                    if let Some(bytes) = self.io.plane(queue, index, plane) {
                        bytes.fill(128);
                    }
                }
                self.free.push(index);
            }
        }
        if self.io.plane(Queue::Output, 0, 0).map(|p| p.len()) < Some(self.raw.needed()) {
            return Err(self.fail("the encoder's OUTPUT buffers are smaller than a frame"));
        }
        Ok(())
    }

    /// Subscribes to EOS and starts both queues.
    fn start(&mut self) -> Result<(), SourceError> {
        if let Err(e) = self.io.subscribe_event(EVENT_EOS) {
            log::debug!("v4l2m2m: {}: no EOS event ({e})", self.name);
        }
        for queue in [Queue::Output, Queue::Capture] {
            self.io
                .stream(queue, true)
                .map_err(|e| self.ioctl("STREAMON", e))?;
        }
        Ok(())
    }

    /// Raw frames queued whose coded frame has not come.
    pub fn in_flight(&self) -> usize {
        self.pending.len()
    }

    /// Queues the `width`×`height` luma plane `luma` (packed) taken at
    /// `t_us`, waiting up to `timeout` for a free OUTPUT buffer.
    pub fn push(
        &mut self,
        luma: &[u8],
        t_us: Micros,
        timeout: Duration,
        counts: &mut M2mCounters,
    ) -> Result<(), M2mError> {
        let (w, h, stride) = (self.raw.width, self.raw.height, self.raw.stride);
        if luma.len() < w * h {
            return Err(M2mError::Failed(self.fail(format_args!(
                "a raw frame of {} bytes for a {w}x{h} encoder",
                luma.len()
            ))));
        }
        let index = self.free_output(timeout)?;
        let Some(plane) = self.io.plane(Queue::Output, index, 0) else {
            return Err(M2mError::Failed(self.fail("OUTPUT buffer not mapped")));
        };
        for (row, src) in plane.chunks_mut(stride).zip(luma.chunks(w)).take(h) {
            row[..w].copy_from_slice(src);
        }
        let sizes = self.raw.sizes;
        self.io
            .queue_buffer(
                Queue::Output,
                index,
                &sizes[..self.raw.planes],
                timeval_of(t_us),
            )
            .map_err(|e| M2mError::Failed(self.ioctl("QBUF (OUTPUT)", e)))?;
        self.pending.push_back(t_us);
        counts.frames_in += 1;
        Ok(())
    }

    /// A free OUTPUT buffer, waiting up to `timeout` for the encoder to
    /// give one back.
    fn free_output(&mut self, timeout: Duration) -> Result<u32, M2mError> {
        let deadline = Instant::now() + timeout;
        loop {
            self.reclaim_output()?;
            if let Some(index) = self.free.pop() {
                return Ok(index);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(M2mError::Timeout(timeout));
            }
            let ready = self.wait(left)?;
            if ready == Waited::Nothing {
                return Err(M2mError::Timeout(timeout));
            }
        }
    }

    /// Takes back the OUTPUT buffers the encoder is done with.
    fn reclaim_output(&mut self) -> Result<(), M2mError> {
        loop {
            match self.io.dequeue_buffer(Queue::Output) {
                Ok(b) => {
                    if !self.free.contains(&b.index) && b.index < BUFFERS {
                        self.free.push(b.index);
                    }
                }
                Err(Errno::EAGAIN) => return Ok(()),
                Err(Errno::EINTR) => {}
                Err(e) => return Err(M2mError::Failed(self.ioctl("DQBUF (OUTPUT)", e))),
            }
        }
    }

    /// Waits up to `timeout` for the device; handles its events.
    fn wait(&mut self, timeout: Duration) -> Result<Waited, M2mError> {
        let ready = match self.io.poll(timeout) {
            Ok(r) => r,
            Err(Errno::EINTR) => return Ok(Waited::Something),
            Err(e) => return Err(M2mError::Failed(self.ioctl("poll", e))),
        };
        if ready.error {
            return Err(M2mError::Failed(
                self.fail("the device reported an error (gone?)"),
            ));
        }
        if ready.event {
            self.events()?;
        }
        Ok(if ready.capture || ready.output || ready.event {
            Waited::Something
        } else {
            Waited::Nothing
        })
    }

    /// Reads the pending events: EOS means the encoder stopped.
    fn events(&mut self) -> Result<(), M2mError> {
        loop {
            match self.io.dequeue_event() {
                Ok(EVENT_EOS) => return Err(M2mError::Stopped("the encoder sent EOS")),
                Ok(other) => log::debug!("v4l2m2m: {}: event {other}", self.name),
                Err(Errno::EINTR) => {}
                Err(_) => return Ok(()),
            }
        }
    }

    /// The next coded frame, waiting up to `timeout`; `None` if none came.
    /// Its bytes go to `out` (which must have room: nothing is allocated),
    /// after the parameter sets that came in a buffer of their own.
    pub fn pull(
        &mut self,
        out: &mut Vec<u8>,
        timeout: Duration,
        counts: &mut M2mCounters,
    ) -> Result<Option<Coded>, M2mError> {
        let deadline = Instant::now() + timeout;
        loop {
            self.reclaim_output()?;
            match self.io.dequeue_buffer(Queue::Capture) {
                Ok(b) => match self.take(b, out, counts)? {
                    Some(coded) => return Ok(Some(coded)),
                    None => continue,
                },
                Err(Errno::EAGAIN) => {}
                Err(Errno::EINTR) => continue,
                Err(Errno::EPIPE) => return Err(M2mError::Stopped("the last buffer came back")),
                Err(e) => return Err(M2mError::Failed(self.ioctl("DQBUF (CAPTURE)", e))),
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || self.wait(left)? == Waited::Nothing {
                return Ok(None);
            }
        }
    }

    /// A dequeued CAPTURE buffer: copied out and given back. `None` for a
    /// buffer that holds no frame of ours (parameter sets alone, a
    /// timestamp no queued frame has).
    fn take(
        &mut self,
        b: Dequeued,
        out: &mut Vec<u8>,
        counts: &mut M2mCounters,
    ) -> Result<Option<Coded>, M2mError> {
        let t_us = micros_of(b.timestamp);
        let result = self.copy_out(&b, t_us, out, counts);
        self.requeue(b.index).map_err(M2mError::Failed)?;
        if b.flags & BUF_FLAG_LAST != 0 {
            return Err(M2mError::Stopped("the encoder returned its last buffer"));
        }
        Ok(result)
    }

    fn copy_out(
        &mut self,
        b: &Dequeued,
        t_us: Option<Micros>,
        out: &mut Vec<u8>,
        counts: &mut M2mCounters,
    ) -> Option<Coded> {
        let damaged = |t_us| {
            Some(Coded {
                t_us,
                damaged: true,
                keyframe: false,
            })
        };
        if b.flags & BUF_FLAG_ERROR != 0 {
            counts.buffer_errors += 1;
            return pair(&mut self.pending, t_us?, counts).and_then(damaged);
        }
        let bytes = self.io.plane(Queue::Capture, b.index, 0)?;
        let bytes = &bytes[..(b.bytesused as usize).min(bytes.len())];
        if !holds_picture(bytes) {
            counts.headers += 1;
            if self.header.len() + bytes.len() <= self.header.capacity() {
                self.header.extend_from_slice(bytes);
            }
            return None;
        }
        let Some(t_us) = t_us.and_then(|t| pair(&mut self.pending, t, counts)) else {
            counts.unpaired += 1;
            return None;
        };
        if self.header.len() + bytes.len() > out.capacity() {
            counts.oversize += 1;
            self.header.clear();
            return damaged(t_us);
        }
        out.clear();
        out.extend_from_slice(&self.header);
        out.extend_from_slice(bytes);
        self.header.clear();
        counts.frames_out += 1;
        Some(Coded {
            t_us,
            damaged: false,
            keyframe: b.flags & BUF_FLAG_KEYFRAME != 0,
        })
    }

    /// Gives a CAPTURE buffer back to the encoder.
    fn requeue(&mut self, index: u32) -> Result<(), SourceError> {
        self.io
            .queue_buffer(Queue::Capture, index, &[0], Timeval::default())
            .map_err(|e| self.ioctl("QBUF (CAPTURE)", e))
    }
}

/// Pairs a coded frame's timestamp with the raw frame queued with it in
/// `pending` (exactly); raw frames queued before it whose coded frame never
/// came are counted as lost.
fn pair(pending: &mut VecDeque<Micros>, t_us: Micros, counts: &mut M2mCounters) -> Option<Micros> {
    let at = pending.iter().position(|&t| t == t_us)?;
    counts.lost += at as u64;
    pending.drain(..=at);
    Some(t_us)
}

/// What a wait saw.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Waited {
    Nothing,
    Something,
}

impl RawLayout {
    /// Bytes of the first plane a frame's luma needs.
    fn needed(&self) -> usize {
        match self.height {
            0 => 0,
            h => (h - 1) * self.stride + self.width,
        }
    }
}

/// The OUTPUT layout of an agreed raw format.
fn layout(format: &PixFormatMplane) -> Option<RawLayout> {
    let planes = usize::from(format.num_planes).clamp(1, MAX_PLANES);
    let mut sizes = [0; MAX_PLANES];
    for (size, plane) in sizes.iter_mut().zip(&format.plane_fmt[..planes]) {
        *size = plane.sizeimage;
    }
    let width = format.width as usize;
    let stride = (format.plane_fmt[0].bytesperline as usize).max(width);
    let raw = RawLayout {
        width,
        height: format.height as usize,
        stride,
        planes,
        sizes,
    };
    (sizes[0] as usize >= raw.needed()).then_some(raw)
}

/// Format codes as text, for messages.
fn names(codes: &[u32]) -> String {
    if codes.is_empty() {
        return "no format".into();
    }
    let names: Vec<String> = codes.iter().map(|&c| fourcc_text(c)).collect();
    names.join(", ")
}

/// Why a control was not set as asked, for messages.
fn refusal(result: Result<i32, Errno>) -> String {
    match result {
        Ok(kept) => format!("it kept {kept}"),
        Err(e) => e.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_layouts_follow_the_agreed_stride_and_refuse_short_planes() {
        let mut f = PixFormatMplane {
            width: 100,
            height: 10,
            num_planes: 1,
            ..PixFormatMplane::default()
        };
        f.plane_fmt[0] = PlanePixFormat {
            sizeimage: 128 * 15,
            bytesperline: 128,
            reserved: [0; 6],
        };
        let raw = layout(&f).expect("layout");
        assert_eq!(
            (raw.stride, raw.planes, raw.needed()),
            (128, 1, 9 * 128 + 100)
        );
        f.plane_fmt[0].sizeimage = 9 * 128 + 99;
        assert!(layout(&f).is_none());
        assert_eq!(names(&[H264, fourcc(b"MJPG")]), "H264, MJPG");
        assert_eq!(names(&[]), "no format");
        assert_eq!(refusal(Ok(3)), "it kept 3");
    }
}
