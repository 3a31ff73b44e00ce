//! An open V4L2 capture device streaming into mmap buffers.

use std::ffi::c_void;
use std::fs::{File, OpenOptions};
use std::num::NonZeroUsize;
use std::os::fd::{AsFd, AsRawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::time::Duration;

use nix::errno::Errno;
use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use nix::sys::mman::{mmap, munmap, MapFlags, ProtFlags};

use super::ffi::*;
use super::luma::{copy_luma, fourcc_text, frame_time, PixelFormat, TimestampSource};
use super::V4l2Config;
use crate::camera::SourceError;
use crate::estimation::time::Micros;
use crate::platform::clock::monotonic_us;

/// Buffers the driver is asked for.
const BUFFERS: u32 = 4;

/// What the device agreed to.
#[derive(Clone, Debug, PartialEq)]
pub struct Negotiated {
    /// Driver and card names.
    pub driver: String,
    /// The device's name.
    pub card: String,
    /// Frame width, px.
    pub width: u32,
    /// Frame height, px.
    pub height: u32,
    /// Bytes from one row to the next.
    pub stride: usize,
    /// The pixel format.
    pub format: PixelFormat,
    /// Frames per second, when the device reports it.
    pub fps: Option<f32>,
    /// Where the frame times come from: what the buffers' flags said when
    /// they were mapped, then what the last frame's said.
    pub timestamps: TimestampSource,
}

/// One dequeued frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Captured {
    /// CLOCK_MONOTONIC time, µs.
    pub t_us: Micros,
    /// The driver's frame counter.
    pub sequence: u32,
    /// Where the time came from.
    pub timestamps: TimestampSource,
}

/// Why no frame came.
#[derive(Debug)]
pub enum CaptureError {
    /// No frame within the timeout.
    Timeout(Duration),
    /// The driver marked the frame as damaged (it is returned and skipped).
    Damaged,
    /// The device failed or vanished.
    Failed(SourceError),
}

/// A buffer mapped into our memory.
struct Mapping {
    ptr: NonNull<c_void>,
    len: usize,
}

/// A streaming capture device; stops streaming and unmaps on drop.
pub struct Device {
    file: File,
    /// The device node, for messages.
    path: PathBuf,
    buffers: Vec<Mapping>,
    /// The agreed format.
    pub negotiated: Negotiated,
}

// SAFETY: the mappings are owned by the device and only read through it,
// by one thread at a time (`&mut self`).
unsafe impl Send for Device {}

/// A failed ioctl as a source error naming the device and the request.
fn failed(config: &V4l2Config, what: &str, e: Errno) -> SourceError {
    failed_at(&config.device, what, e)
}

fn failed_at(path: &Path, what: &str, e: Errno) -> SourceError {
    SourceError(format!("v4l2: {}: {what}: {e}", path.display()))
}

/// Text of a NUL-padded name field.
fn name_text(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

impl Device {
    /// Opens `config.device`, agrees on a format, frame rate and controls,
    /// maps the buffers and starts streaming. Every refusal is an error
    /// that says what the device offered instead.
    pub fn open(config: &V4l2Config) -> Result<Self, SourceError> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(nix::libc::O_NONBLOCK)
            .open(&config.device)
            .map_err(|e| SourceError(format!("v4l2: {}: {e}", config.device.display())))?;
        let (driver, card) = check_capabilities(&file, config)?;
        let pix = set_format(&file, config)?;
        let format = PixelFormat::from_fourcc(pix.pixelformat).ok_or_else(|| {
            SourceError(format!(
                "v4l2: {}: the device offers {} only; GREY, YUYV, NV12 and YU12 are read",
                config.device.display(),
                fourcc_text(pix.pixelformat)
            ))
        })?;
        if (pix.width, pix.height) != (config.width, config.height) {
            // The flow estimator and the camera model are made for the
            // size asked for.
            return Err(SourceError(format!(
                "v4l2: {}: asked for {}x{}, the device offers {}x{}: ask for that size \
                 (width={},height={}) and set the CAM_* intrinsics for it",
                config.device.display(),
                config.width,
                config.height,
                pix.width,
                pix.height,
                pix.width,
                pix.height
            )));
        }
        let fps = set_frame_rate(&file, config)?;
        set_controls(&file, config)?;
        let mut device = Self {
            buffers: Vec::new(),
            negotiated: Negotiated {
                driver,
                card,
                width: pix.width,
                height: pix.height,
                stride: pix.bytesperline as usize,
                format,
                fps,
                timestamps: TimestampSource::Dequeued,
            },
            file,
            path: config.device.clone(),
        };
        device.map_buffers(config)?;
        device.start(config)?;
        Ok(device)
    }

    /// Requests, maps and queues the buffers.
    fn map_buffers(&mut self, config: &V4l2Config) -> Result<(), SourceError> {
        let fd = self.file.as_raw_fd();
        let mut request = RequestBuffers {
            count: BUFFERS,
            kind: BUF_TYPE_VIDEO_CAPTURE,
            memory: MEMORY_MMAP,
            ..RequestBuffers::default()
        };
        // SAFETY: `fd` is an open V4L2 device; `request` outlives the call.
        unsafe { vidioc_reqbufs(fd, &mut request) }
            .map_err(|e| failed(config, "REQBUFS (mmap streaming)", e))?;
        if request.count == 0 {
            return Err(SourceError(format!(
                "v4l2: {}: the driver gave no buffers",
                config.device.display()
            )));
        }
        for index in 0..request.count {
            let mut buffer = Buffer::capture(index);
            // SAFETY: as above, `buffer` is a capture/mmap buffer description.
            unsafe { vidioc_querybuf(fd, &mut buffer) }
                .map_err(|e| failed(config, "QUERYBUF", e))?;
            // The queue's timestamp type is in every buffer's flags.
            self.negotiated.timestamps = TimestampSource::of_flags(buffer.flags);
            let mapping = map(&self.file, &buffer).map_err(|e| failed(config, "mmap", e))?;
            self.buffers.push(mapping);
            // SAFETY: as above.
            unsafe { vidioc_qbuf(fd, &mut buffer) }.map_err(|e| failed(config, "QBUF", e))?;
        }
        Ok(())
    }

    /// Starts streaming.
    fn start(&mut self, config: &V4l2Config) -> Result<(), SourceError> {
        let kind = BUF_TYPE_VIDEO_CAPTURE as nix::libc::c_int;
        // SAFETY: `kind` outlives the call on an open device.
        unsafe { vidioc_streamon(self.file.as_raw_fd(), &kind) }
            .map_err(|e| failed(config, "STREAMON", e))?;
        Ok(())
    }

    /// Waits up to `timeout` for the next frame and copies its luma into
    /// `luma` (which must have room for a frame: nothing is allocated),
    /// then gives the buffer back to the driver.
    pub fn next(
        &mut self,
        timeout: Duration,
        luma: &mut Vec<u8>,
    ) -> Result<Captured, CaptureError> {
        let buffer = self.dequeue(timeout)?;
        let dequeued_us = monotonic_us();
        let copied = self.copy_frame(&buffer, luma);
        let mut back = buffer;
        // SAFETY: `back` is the buffer just dequeued from this device.
        unsafe { vidioc_qbuf(self.file.as_raw_fd(), &mut back) }
            .map_err(|e| CaptureError::Failed(failed_at(&self.path, "QBUF", e)))?;
        copied.map_err(|e| {
            CaptureError::Failed(SourceError(format!("v4l2: {}: {e}", self.path.display())))
        })?;
        if buffer.flags & BUF_FLAG_ERROR != 0 {
            return Err(CaptureError::Damaged);
        }
        let (t_us, timestamps) = frame_time(buffer.flags, buffer.timestamp, dequeued_us);
        self.negotiated.timestamps = timestamps;
        Ok(Captured {
            t_us,
            sequence: buffer.sequence,
            timestamps,
        })
    }

    /// The next filled buffer, waiting up to `timeout`.
    fn dequeue(&mut self, timeout: Duration) -> Result<Buffer, CaptureError> {
        let fd = self.file.as_raw_fd();
        loop {
            let mut buffer = Buffer::capture(0);
            // SAFETY: `buffer` is a capture/mmap buffer description.
            match unsafe { vidioc_dqbuf(fd, &mut buffer) } {
                Ok(_) => return Ok(buffer),
                Err(Errno::EAGAIN) => {}
                Err(Errno::EINTR) => continue,
                Err(e) => return Err(CaptureError::Failed(failed_at(&self.path, "DQBUF", e))),
            }
            let ms = u16::try_from(timeout.as_millis()).unwrap_or(u16::MAX);
            let mut fds = [PollFd::new(self.file.as_fd(), PollFlags::POLLIN)];
            match poll(&mut fds, PollTimeout::from(ms)) {
                Ok(0) => return Err(CaptureError::Timeout(timeout)),
                Ok(_) => {
                    let events = fds[0].revents().unwrap_or(PollFlags::empty());
                    if events.intersects(PollFlags::POLLERR | PollFlags::POLLHUP) {
                        let e = SourceError(format!(
                            "v4l2: {}: the device reported an error (unplugged?)",
                            self.path.display()
                        ));
                        return Err(CaptureError::Failed(e));
                    }
                }
                Err(Errno::EINTR) => {}
                Err(e) => return Err(CaptureError::Failed(failed_at(&self.path, "poll", e))),
            }
        }
    }

    /// Copies the luma of a dequeued buffer.
    fn copy_frame(&self, buffer: &Buffer, luma: &mut Vec<u8>) -> Result<(), String> {
        let mapping = self
            .buffers
            .get(buffer.index as usize)
            .ok_or_else(|| format!("the driver returned buffer {} unknown", buffer.index))?;
        let used = (buffer.bytesused as usize).min(mapping.len);
        // SAFETY: the mapping is `len` readable bytes while the device is
        // open, and the driver does not write a dequeued buffer.
        let bytes = unsafe { std::slice::from_raw_parts(mapping.ptr.as_ptr() as *const u8, used) };
        let n = &self.negotiated;
        copy_luma(n.format, bytes, n.width, n.height, n.stride, luma).map_err(|short| {
            format!(
                "a {} frame of {}x{} needs {} bytes, the buffer holds {}",
                n.format.name(),
                n.width,
                n.height,
                short.needed,
                short.got
            )
        })
    }
}

fn failed_text(config: &V4l2Config, text: &str) -> SourceError {
    SourceError(format!("v4l2: {}: {text}", config.device.display()))
}

impl Drop for Device {
    fn drop(&mut self) {
        let kind = BUF_TYPE_VIDEO_CAPTURE as nix::libc::c_int;
        // SAFETY: `kind` outlives the call; a failure leaves nothing to undo.
        let _ = unsafe { vidioc_streamoff(self.file.as_raw_fd(), &kind) };
        for m in self.buffers.drain(..) {
            // SAFETY: each mapping was made by `map` and is unmapped once.
            let _ = unsafe { munmap(m.ptr, m.len) };
        }
    }
}

/// Maps `buffer` read-only.
fn map(file: &File, buffer: &Buffer) -> Result<Mapping, Errno> {
    let len = NonZeroUsize::new(buffer.length as usize).ok_or(Errno::EINVAL)?;
    // SAFETY: reading the offset the driver filled in for an mmap buffer.
    let offset = unsafe { buffer.m.offset };
    // SAFETY: a shared read-only mapping of the driver's buffer at the
    // offset it gave; the mapping is unmapped before the file is closed.
    let ptr = unsafe {
        mmap(
            None,
            len,
            ProtFlags::PROT_READ,
            MapFlags::MAP_SHARED,
            file,
            i64::from(offset) as nix::libc::off_t,
        )
    }?;
    Ok(Mapping {
        ptr,
        len: len.get(),
    })
}

/// Checks that the device captures video by streaming; its driver and
/// card names.
fn check_capabilities(file: &File, config: &V4l2Config) -> Result<(String, String), SourceError> {
    // SAFETY: an all-zero `Capability` is valid; the kernel fills it.
    let mut cap: Capability = unsafe { std::mem::zeroed() };
    // SAFETY: `cap` outlives the call on an open file.
    unsafe { vidioc_querycap(file.as_raw_fd(), &mut cap) }
        .map_err(|e| failed(config, "not a V4L2 device (QUERYCAP)", e))?;
    let caps = if cap.capabilities & CAP_DEVICE_CAPS != 0 {
        cap.device_caps
    } else {
        cap.capabilities
    };
    let need = CAP_VIDEO_CAPTURE | CAP_STREAMING;
    if caps & need != need {
        return Err(SourceError(format!(
            "v4l2: {}: {} is not a streaming video capture device (capabilities {caps:#010x}; \
             multi-planar and memory-to-memory devices are not read)",
            config.device.display(),
            name_text(&cap.card)
        )));
    }
    Ok((name_text(&cap.driver), name_text(&cap.card)))
}

/// Sets the frame size and the first pixel format the device takes (the
/// one asked for, or GREY, YUYV, NV12, YU12 in that order); what the
/// device agreed to.
fn set_format(file: &File, config: &V4l2Config) -> Result<PixFormat, SourceError> {
    let wanted: &[PixelFormat] = match &config.format {
        Some(f) => std::slice::from_ref(f),
        None => &PixelFormat::ALL,
    };
    let mut offered = None;
    for &format in wanted {
        let mut request = Format {
            kind: BUF_TYPE_VIDEO_CAPTURE,
            fmt: FormatUnion { raw: [0; 200] },
        };
        request.fmt.pix = PixFormat {
            width: config.width,
            height: config.height,
            pixelformat: format.fourcc(),
            field: FIELD_NONE,
            ..PixFormat::default()
        };
        // SAFETY: `request` outlives the call on an open device.
        unsafe { vidioc_s_fmt(file.as_raw_fd(), &mut request) }
            .map_err(|e| failed(config, "S_FMT", e))?;
        // SAFETY: S_FMT of a capture type fills the `pix` member.
        let pix = unsafe { request.fmt.pix };
        if pix.pixelformat == format.fourcc() {
            return Ok(pix);
        }
        offered = Some(pix);
    }
    // The driver substituted a format of its own for each asked.
    offered.ok_or_else(|| failed_text(config, "no pixel format asked for"))
}

/// Asks for the configured frame rate; the rate the device reports.
fn set_frame_rate(file: &File, config: &V4l2Config) -> Result<Option<f32>, SourceError> {
    let fd = file.as_raw_fd();
    let mut parm = StreamParm {
        kind: BUF_TYPE_VIDEO_CAPTURE,
        parm: StreamParmUnion { raw: [0; 200] },
    };
    // SAFETY: `parm` outlives the call on an open device.
    if unsafe { vidioc_g_parm(fd, &mut parm) }.is_err() {
        log::warn!(
            "v4l2: {}: the frame rate cannot be read or set",
            config.device.display()
        );
        return Ok(None);
    }
    // SAFETY: G_PARM of a capture type fills the `capture` member.
    let capability = unsafe { parm.parm.capture.capability };
    if capability & CAP_TIMEPERFRAME != 0 {
        let (numerator, denominator) = fraction(config.fps);
        // The member the device reads for a capture type.
        parm.parm.capture.timeperframe = Fract {
            numerator,
            denominator,
        };
        // SAFETY: as above.
        unsafe { vidioc_s_parm(fd, &mut parm) }.map_err(|e| failed(config, "S_PARM", e))?;
    } else {
        log::warn!(
            "v4l2: {}: the frame rate cannot be set; the device's own is used",
            config.device.display()
        );
    }
    // SAFETY: S_PARM/G_PARM filled the `capture` member.
    let t = unsafe { parm.parm.capture.timeperframe };
    Ok((t.numerator > 0 && t.denominator > 0).then(|| t.denominator as f32 / t.numerator as f32))
}

/// `1 / fps` as a fraction of whole numbers (to 1/1000 of a frame per
/// second).
fn fraction(fps: f32) -> (u32, u32) {
    let per_thousand = (fps * 1000.0).round().clamp(1.0, u32::MAX as f32) as u32;
    (1000, per_thousand)
}

/// Sets the exposure and the controls named in the options.
fn set_controls(file: &File, config: &V4l2Config) -> Result<(), SourceError> {
    if let Some(us) = config.exposure_us {
        let manual = set_control(file, CID_EXPOSURE_AUTO, EXPOSURE_MANUAL);
        let units = i32::try_from(us.div_ceil(100)).unwrap_or(i32::MAX);
        if let Err(e) = manual.and_then(|()| set_control(file, CID_EXPOSURE_ABSOLUTE, units)) {
            log::warn!(
                "v4l2: {}: a fixed exposure of {us} us cannot be set ({e}); the device's own is used",
                config.device.display()
            );
        }
    }
    for (name, value) in &config.controls {
        let id = find_control(file, name).ok_or_else(|| {
            failed_text(
                config,
                &format!(
                    "no control {name:?} (the device has: {})",
                    control_names(file).join(", ")
                ),
            )
        })?;
        set_control(file, id, *value)
            .map_err(|e| failed(config, &format!("setting {name} to {value}"), e))?;
    }
    Ok(())
}

fn set_control(file: &File, id: u32, value: i32) -> Result<(), Errno> {
    let mut control = Control { id, value };
    // SAFETY: `control` outlives the call on an open device.
    unsafe { vidioc_s_ctrl(file.as_raw_fd(), &mut control) }.map(drop)
}

/// The controls of the device: id and name as options spell it
/// (lower case, words joined by `_`).
fn controls(file: &File) -> Vec<(u32, String)> {
    let mut found = Vec::new();
    let mut id = CTRL_FLAG_NEXT_CTRL;
    // Bounded: a driver that never ends the list is not followed forever.
    for _ in 0..1024 {
        // SAFETY: an all-zero `QueryCtrl` is valid; the kernel fills it.
        let mut query: QueryCtrl = unsafe { std::mem::zeroed() };
        query.id = id;
        // SAFETY: `query` outlives the call on an open device.
        if unsafe { vidioc_queryctrl(file.as_raw_fd(), &mut query) }.is_err() {
            break;
        }
        if query.flags & CTRL_FLAG_DISABLED == 0 && query.kind != CTRL_TYPE_CTRL_CLASS {
            found.push((query.id, option_name(&name_text(&query.name))));
        }
        id = query.id | CTRL_FLAG_NEXT_CTRL;
    }
    found
}

fn find_control(file: &File, name: &str) -> Option<u32> {
    controls(file)
        .into_iter()
        .find(|(_, n)| n == name)
        .map(|(id, _)| id)
}

fn control_names(file: &File) -> Vec<String> {
    controls(file).into_iter().map(|(_, n)| n).collect()
}

/// A control's name as options spell it: "Horizontal Movement" →
/// `horizontal_movement`.
pub fn option_name(name: &str) -> String {
    let words: Vec<String> = name
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_ascii_lowercase)
        .collect();
    words.join("_")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_names_as_options_spell_them() {
        assert_eq!(option_name("Horizontal Movement"), "horizontal_movement");
        assert_eq!(
            option_name("Exposure, Auto Priority"),
            "exposure_auto_priority"
        );
        assert_eq!(option_name("  "), "");
    }

    #[test]
    fn frame_rates_become_frame_intervals() {
        assert_eq!(fraction(30.0), (1000, 30_000));
        assert_eq!(fraction(29.97), (1000, 29_970));
        assert_eq!(fraction(0.0), (1000, 1));
    }

    #[test]
    fn a_missing_device_is_named() {
        let config = V4l2Config::parse("/dev/no-such-video", 640, 480, 30.0).unwrap();
        let e = Device::open(&config).err().unwrap();
        assert!(e.0.contains("/dev/no-such-video"), "{e}");
        // A file that is no V4L2 device.
        let dir = tempfile::tempdir().unwrap();
        let plain = dir.path().join("video0");
        std::fs::write(&plain, b"").unwrap();
        let spec = plain.to_str().unwrap();
        let config = V4l2Config::parse(spec, 640, 480, 30.0).unwrap();
        let e = Device::open(&config).err().unwrap();
        assert!(e.0.contains("not a V4L2 device"), "{e}");
    }
}
