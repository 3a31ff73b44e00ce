//! The encoder device as the state machine sees it: one method per ioctl
//! it issues ([`M2mIo`]), so that a model of a driver can stand in for the
//! kernel in tests, and the kernel's device node behind it ([`KernelIo`]).

use std::ffi::c_void;
use std::fs::{File, OpenOptions};
use std::num::NonZeroUsize;
use std::os::fd::{AsFd, AsRawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;
use std::ptr::NonNull;
use std::time::Duration;

use nix::errno::Errno;
use nix::libc::c_ulong;
use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use nix::sys::mman::{mmap, munmap, MapFlags, ProtFlags};

use super::ffi::*;
use crate::camera::v4l2::ffi::{
    vidioc_dqbuf, vidioc_g_parm, vidioc_qbuf, vidioc_querybuf, vidioc_querycap, vidioc_queryctrl,
    vidioc_reqbufs, vidioc_s_ctrl, vidioc_s_parm, vidioc_streamoff, vidioc_streamon, Buffer,
    Capability, Control, Fract, QueryCtrl, RequestBuffers, StreamParm, StreamParmUnion, Timeval,
    MEMORY_MMAP,
};

/// One of the encoder's two queues.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Queue {
    /// Raw frames in (V4L2's OUTPUT queue).
    Output,
    /// Coded frames out (V4L2's CAPTURE queue).
    Capture,
}

impl Queue {
    /// The buffer type of the queue.
    pub fn kind(self) -> u32 {
        match self {
            Self::Output => BUF_TYPE_OUTPUT_MPLANE,
            Self::Capture => BUF_TYPE_CAPTURE_MPLANE,
        }
    }

    /// The queue's position in per-queue tables.
    pub fn slot(self) -> usize {
        self as usize
    }
}

/// A buffer given back by the driver.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dequeued {
    /// Its index.
    pub index: u32,
    /// Bytes used in its first plane.
    pub bytesused: u32,
    /// `V4L2_BUF_FLAG_*`.
    pub flags: u32,
    /// Its timestamp (for an encoder's CAPTURE buffer: the one of the
    /// OUTPUT buffer it was coded from).
    pub timestamp: Timeval,
}

/// What `poll` reported.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Ready {
    /// A CAPTURE buffer can be dequeued (POLLIN).
    pub capture: bool,
    /// An OUTPUT buffer can be dequeued (POLLOUT).
    pub output: bool,
    /// An event is pending (POLLPRI).
    pub event: bool,
    /// The device reported an error or hung up (POLLERR, POLLHUP).
    pub error: bool,
}

/// The ioctls of a stateful memory-to-memory encoder, one method each
/// (QUERYBUF and mmap together in [`M2mIo::map_buffer`]). Errors are the
/// driver's errno; `EAGAIN` from [`M2mIo::dequeue_buffer`] and
/// [`M2mIo::dequeue_event`] means nothing is ready.
pub trait M2mIo: Send {
    /// VIDIOC_QUERYCAP.
    fn query_caps(&mut self) -> Result<Capability, Errno>;
    /// VIDIOC_ENUM_FMT: the `index`th format of `queue` (EINVAL past the last).
    fn enum_format(&mut self, queue: Queue, index: u32) -> Result<u32, Errno>;
    /// VIDIOC_S_FMT: `format` is asked for and holds what the driver agreed to.
    fn set_format(&mut self, queue: Queue, format: &mut PixFormatMplane) -> Result<(), Errno>;
    /// VIDIOC_S_PARM on the OUTPUT queue: the frame interval; the one kept.
    fn set_frame_interval(&mut self, interval: Fract) -> Result<Fract, Errno>;
    /// VIDIOC_QUERYCTRL.
    fn query_control(&mut self, id: u32) -> Result<QueryCtrl, Errno>;
    /// VIDIOC_QUERYMENU: whether the menu control `id` offers `index`.
    fn query_menu(&mut self, id: u32, index: u32) -> Result<(), Errno>;
    /// VIDIOC_S_CTRL: the value the driver kept.
    fn set_control(&mut self, id: u32, value: i32) -> Result<i32, Errno>;
    /// VIDIOC_REQBUFS (mmap): the number of buffers given.
    fn request_buffers(&mut self, queue: Queue, count: u32) -> Result<u32, Errno>;
    /// VIDIOC_QUERYBUF and mmap of each plane of buffer `index`.
    fn map_buffer(&mut self, queue: Queue, index: u32) -> Result<(), Errno>;
    /// The mapped bytes of a plane.
    fn plane(&mut self, queue: Queue, index: u32, plane: usize) -> Option<&mut [u8]>;
    /// VIDIOC_QBUF with `bytesused` per plane and `timestamp`.
    fn queue_buffer(
        &mut self,
        queue: Queue,
        index: u32,
        bytesused: &[u32],
        timestamp: Timeval,
    ) -> Result<(), Errno>;
    /// VIDIOC_DQBUF (non-blocking).
    fn dequeue_buffer(&mut self, queue: Queue) -> Result<Dequeued, Errno>;
    /// VIDIOC_STREAMON / VIDIOC_STREAMOFF.
    fn stream(&mut self, queue: Queue, on: bool) -> Result<(), Errno>;
    /// VIDIOC_SUBSCRIBE_EVENT.
    fn subscribe_event(&mut self, kind: u32) -> Result<(), Errno>;
    /// VIDIOC_DQEVENT: the event's type.
    fn dequeue_event(&mut self) -> Result<u32, Errno>;
    /// poll(2) for up to `timeout`.
    fn poll(&mut self, timeout: Duration) -> Result<Ready, Errno>;
}

/// A mapped plane.
struct Mapping {
    ptr: NonNull<c_void>,
    len: usize,
}

/// An encoder device node opened non-blocking.
pub struct KernelIo {
    file: File,
    /// Mapped planes per queue, per buffer.
    maps: [Vec<Vec<Mapping>>; 2],
    /// Planes per buffer of each queue (the agreed formats').
    planes: [u32; 2],
    streaming: [bool; 2],
}

// SAFETY: the mappings belong to the device and are used through
// `&mut self` only, by one thread at a time.
unsafe impl Send for KernelIo {}

impl KernelIo {
    /// Opens `path` read-write and non-blocking.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(nix::libc::O_NONBLOCK)
            .open(path)?;
        Ok(Self {
            file,
            maps: [Vec::new(), Vec::new()],
            planes: [1, 1],
            streaming: [false; 2],
        })
    }

    fn fd(&self) -> i32 {
        self.file.as_raw_fd()
    }

    /// A buffer description for `queue` whose planes are `planes`.
    fn buffer(queue: Queue, index: u32, planes: &mut [Plane]) -> Buffer {
        let mut b = Buffer::capture(index);
        b.kind = queue.kind();
        b.memory = MEMORY_MMAP;
        b.m.userptr = planes.as_mut_ptr() as c_ulong;
        b.length = planes.len() as u32;
        b
    }

    fn unmap(&mut self, queue: Queue) {
        for m in self.maps[queue.slot()].drain(..).flatten() {
            // SAFETY: each mapping was made by `map_buffer`, unmapped once.
            let _ = unsafe { munmap(m.ptr, m.len) };
        }
    }
}

impl M2mIo for KernelIo {
    fn query_caps(&mut self) -> Result<Capability, Errno> {
        // SAFETY: an all-zero `Capability` is valid; the kernel fills it.
        let mut cap: Capability = unsafe { std::mem::zeroed() };
        // SAFETY: `cap` outlives the call on an open file.
        unsafe { vidioc_querycap(self.fd(), &mut cap) }?;
        Ok(cap)
    }

    fn enum_format(&mut self, queue: Queue, index: u32) -> Result<u32, Errno> {
        // SAFETY: an all-zero `FmtDesc` is valid.
        let mut desc: FmtDesc = unsafe { std::mem::zeroed() };
        desc.index = index;
        desc.kind = queue.kind();
        // SAFETY: `desc` outlives the call.
        unsafe { vidioc_enum_fmt(self.fd(), &mut desc) }?;
        Ok(desc.pixelformat)
    }

    fn set_format(&mut self, queue: Queue, format: &mut PixFormatMplane) -> Result<(), Errno> {
        let mut request = MplaneFormat {
            kind: queue.kind(),
            fmt: MplaneFormatUnion { raw: [0; 200] },
        };
        request.fmt.pix_mp = *format;
        // SAFETY: `request` outlives the call.
        unsafe { vidioc_s_fmt_mplane(self.fd(), &mut request) }?;
        // SAFETY: S_FMT of a multi-planar type fills `pix_mp`.
        *format = unsafe { request.fmt.pix_mp };
        self.planes[queue.slot()] = u32::from(format.num_planes).clamp(1, MAX_PLANES as u32);
        Ok(())
    }

    fn set_frame_interval(&mut self, interval: Fract) -> Result<Fract, Errno> {
        let mut parm = StreamParm {
            kind: BUF_TYPE_OUTPUT_MPLANE,
            parm: StreamParmUnion { raw: [0; 200] },
        };
        // SAFETY: `parm` outlives the calls; `struct v4l2_outputparm` has the
        // layout of the capture member written here.
        unsafe {
            vidioc_g_parm(self.fd(), &mut parm)?;
            parm.parm.capture.timeperframe = interval;
            vidioc_s_parm(self.fd(), &mut parm)?;
            Ok(parm.parm.capture.timeperframe)
        }
    }

    fn query_control(&mut self, id: u32) -> Result<QueryCtrl, Errno> {
        // SAFETY: an all-zero `QueryCtrl` is valid.
        let mut query: QueryCtrl = unsafe { std::mem::zeroed() };
        query.id = id;
        // SAFETY: `query` outlives the call.
        unsafe { vidioc_queryctrl(self.fd(), &mut query) }?;
        Ok(query)
    }

    fn query_menu(&mut self, id: u32, index: u32) -> Result<(), Errno> {
        let mut menu = QueryMenu {
            id,
            index,
            name: [0; 32],
            reserved: 0,
        };
        // SAFETY: `menu` outlives the call.
        unsafe { vidioc_querymenu(self.fd(), &mut menu) }.map(drop)
    }

    fn set_control(&mut self, id: u32, value: i32) -> Result<i32, Errno> {
        let mut control = Control { id, value };
        // SAFETY: `control` outlives the call.
        unsafe { vidioc_s_ctrl(self.fd(), &mut control) }?;
        Ok(control.value)
    }

    fn request_buffers(&mut self, queue: Queue, count: u32) -> Result<u32, Errno> {
        let mut request = RequestBuffers {
            count,
            kind: queue.kind(),
            memory: MEMORY_MMAP,
            ..RequestBuffers::default()
        };
        // SAFETY: `request` outlives the call.
        unsafe { vidioc_reqbufs(self.fd(), &mut request) }?;
        Ok(request.count)
    }

    fn map_buffer(&mut self, queue: Queue, index: u32) -> Result<(), Errno> {
        let mut planes = [Plane::ZERO; MAX_PLANES];
        let n = self.planes[queue.slot()] as usize;
        let mut buffer = Self::buffer(queue, index, &mut planes[..n]);
        // SAFETY: `buffer` points at `planes`, both outlive the call.
        unsafe { vidioc_querybuf(self.fd(), &mut buffer) }?;
        let mut mapped = Vec::with_capacity(n);
        for plane in &planes[..n] {
            let len = NonZeroUsize::new(plane.length as usize).ok_or(Errno::EINVAL)?;
            // SAFETY: the offset the driver filled in for an mmap plane.
            let offset = unsafe { plane.m.mem_offset };
            // SAFETY: a shared mapping of the driver's plane at its offset,
            // unmapped before the file is closed.
            let ptr = unsafe {
                mmap(
                    None,
                    len,
                    ProtFlags::PROT_READ | ProtFlags::PROT_WRITE,
                    MapFlags::MAP_SHARED,
                    &self.file,
                    i64::from(offset) as nix::libc::off_t,
                )
            }?;
            mapped.push(Mapping {
                ptr,
                len: len.get(),
            });
        }
        let maps = &mut self.maps[queue.slot()];
        if maps.len() <= index as usize {
            maps.resize_with(index as usize + 1, Vec::new);
        }
        maps[index as usize] = mapped;
        Ok(())
    }

    fn plane(&mut self, queue: Queue, index: u32, plane: usize) -> Option<&mut [u8]> {
        let m = self.maps[queue.slot()].get(index as usize)?.get(plane)?;
        // SAFETY: the mapping is `len` bytes while the device is open; the
        // driver does not touch a buffer that is not queued, and `&mut self`
        // keeps the slice unique.
        Some(unsafe { std::slice::from_raw_parts_mut(m.ptr.as_ptr() as *mut u8, m.len) })
    }

    fn queue_buffer(
        &mut self,
        queue: Queue,
        index: u32,
        bytesused: &[u32],
        timestamp: Timeval,
    ) -> Result<(), Errno> {
        let mut planes = [Plane::ZERO; MAX_PLANES];
        let n = self.planes[queue.slot()] as usize;
        for (plane, &used) in planes[..n].iter_mut().zip(bytesused) {
            plane.bytesused = used;
        }
        let mut buffer = Self::buffer(queue, index, &mut planes[..n]);
        buffer.timestamp = timestamp;
        // SAFETY: as in `map_buffer`.
        unsafe { vidioc_qbuf(self.fd(), &mut buffer) }.map(drop)
    }

    fn dequeue_buffer(&mut self, queue: Queue) -> Result<Dequeued, Errno> {
        let mut planes = [Plane::ZERO; MAX_PLANES];
        let n = self.planes[queue.slot()] as usize;
        let mut buffer = Self::buffer(queue, 0, &mut planes[..n]);
        // SAFETY: as in `map_buffer`.
        unsafe { vidioc_dqbuf(self.fd(), &mut buffer) }?;
        Ok(Dequeued {
            index: buffer.index,
            bytesused: planes[0].bytesused,
            flags: buffer.flags,
            timestamp: buffer.timestamp,
        })
    }

    fn stream(&mut self, queue: Queue, on: bool) -> Result<(), Errno> {
        let kind = queue.kind() as nix::libc::c_int;
        // SAFETY: `kind` outlives the call.
        unsafe {
            if on {
                vidioc_streamon(self.fd(), &kind)
            } else {
                vidioc_streamoff(self.fd(), &kind)
            }
        }?;
        self.streaming[queue.slot()] = on;
        Ok(())
    }

    fn subscribe_event(&mut self, kind: u32) -> Result<(), Errno> {
        let sub = EventSubscription {
            kind,
            ..EventSubscription::default()
        };
        // SAFETY: `sub` outlives the call.
        unsafe { vidioc_subscribe_event(self.fd(), &sub) }.map(drop)
    }

    fn dequeue_event(&mut self) -> Result<u32, Errno> {
        // SAFETY: an all-zero `Event` is valid; the kernel fills it.
        let mut event: Event = unsafe { std::mem::zeroed() };
        // SAFETY: `event` outlives the call.
        unsafe { vidioc_dqevent(self.fd(), &mut event) }?;
        Ok(event.kind)
    }

    fn poll(&mut self, timeout: Duration) -> Result<Ready, Errno> {
        let ms = u16::try_from(timeout.as_millis()).unwrap_or(u16::MAX);
        let wanted = PollFlags::POLLIN | PollFlags::POLLOUT | PollFlags::POLLPRI;
        let mut fds = [PollFd::new(self.file.as_fd(), wanted)];
        if poll(&mut fds, PollTimeout::from(ms))? == 0 {
            return Ok(Ready::default());
        }
        let got = fds[0].revents().unwrap_or(PollFlags::empty());
        Ok(Ready {
            capture: got.contains(PollFlags::POLLIN),
            output: got.contains(PollFlags::POLLOUT),
            event: got.contains(PollFlags::POLLPRI),
            error: got.intersects(PollFlags::POLLERR | PollFlags::POLLHUP),
        })
    }
}

impl Drop for KernelIo {
    fn drop(&mut self) {
        for queue in [Queue::Output, Queue::Capture] {
            if self.streaming[queue.slot()] {
                let _ = self.stream(queue, false);
            }
            self.unmap(queue);
        }
    }
}
