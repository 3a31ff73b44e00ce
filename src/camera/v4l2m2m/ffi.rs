//! The part of `linux/videodev2.h` and `linux/v4l2-controls.h` a stateful
//! memory-to-memory encoder needs beyond the capture backend's subset
//! ([`crate::camera::v4l2::ffi`], whose buffer, control and capability
//! structures are used as they are): multi-planar formats and buffers,
//! format enumeration, control menus, events, and the codec controls.
//! Sizes and offsets are asserted for 64-bit and 32-bit ARM (the values
//! of the kernel headers compiled for each).

use std::mem::{offset_of, size_of};

use nix::libc::{c_long, c_ulong};

use crate::camera::v4l2::ffi::Timeval;

/// `V4L2_BUF_TYPE_VIDEO_CAPTURE_MPLANE`: the encoder's coded side.
pub const BUF_TYPE_CAPTURE_MPLANE: u32 = 9;
/// `V4L2_BUF_TYPE_VIDEO_OUTPUT_MPLANE`: the encoder's raw side.
pub const BUF_TYPE_OUTPUT_MPLANE: u32 = 10;
/// `V4L2_CAP_VIDEO_M2M_MPLANE`.
pub const CAP_VIDEO_M2M_MPLANE: u32 = 0x0000_4000;
/// `V4L2_BUF_FLAG_KEYFRAME`.
pub const BUF_FLAG_KEYFRAME: u32 = 0x0008;
/// `V4L2_BUF_FLAG_LAST`: the last buffer before the queue stopped.
pub const BUF_FLAG_LAST: u32 = 0x0010_0000;
/// `V4L2_EVENT_EOS`.
pub const EVENT_EOS: u32 = 2;
/// `V4L2_EVENT_SOURCE_CHANGE`.
pub const EVENT_SOURCE_CHANGE: u32 = 5;
/// Most planes of a multi-planar buffer (`VIDEO_MAX_PLANES`).
pub const MAX_PLANES: usize = 8;

/// `V4L2_CID_MPEG_VIDEO_B_FRAMES`.
pub const CID_B_FRAMES: u32 = 0x0099_09ca;
/// `V4L2_CID_MPEG_VIDEO_GOP_SIZE`.
pub const CID_GOP_SIZE: u32 = 0x0099_09cb;
/// `V4L2_CID_MPEG_VIDEO_BITRATE`, bit/s.
pub const CID_BITRATE: u32 = 0x0099_09cf;
/// `V4L2_CID_MPEG_VIDEO_HEADER_MODE` (0 separate, 1 joined with the first
/// frame).
pub const CID_HEADER_MODE: u32 = 0x0099_09d8;
/// `V4L2_CID_MPEG_VIDEO_REPEAT_SEQ_HEADER`.
pub const CID_REPEAT_SEQ_HEADER: u32 = 0x0099_09e2;
/// `V4L2_CID_MPEG_VIDEO_H264_ENTROPY_MODE` (0 CAVLC, 1 CABAC).
pub const CID_H264_ENTROPY_MODE: u32 = 0x0099_0a65;
/// `V4L2_CID_MPEG_VIDEO_H264_I_PERIOD`.
pub const CID_H264_I_PERIOD: u32 = 0x0099_0a66;
/// `V4L2_CID_MPEG_VIDEO_H264_LEVEL` (a menu, [`H264_LEVELS`]).
pub const CID_H264_LEVEL: u32 = 0x0099_0a67;
/// `V4L2_CID_MPEG_VIDEO_H264_PROFILE` (a menu, [`H264_PROFILES`]).
pub const CID_H264_PROFILE: u32 = 0x0099_0a6b;
/// `V4L2_MPEG_VIDEO_HEADER_MODE_JOINED_WITH_1ST_FRAME`.
pub const HEADER_JOINED: i32 = 1;
/// `V4L2_MPEG_VIDEO_H264_ENTROPY_MODE_CAVLC`.
pub const ENTROPY_CAVLC: i32 = 0;
/// `V4L2_MPEG_VIDEO_H264_PROFILE_BASELINE`.
pub const PROFILE_BASELINE: i32 = 0;
/// `V4L2_MPEG_VIDEO_H264_PROFILE_CONSTRAINED_BASELINE`.
pub const PROFILE_CONSTRAINED_BASELINE: i32 = 1;

/// The H.264 profile menu's entries, by value.
pub const H264_PROFILES: [&str; 18] = [
    "Baseline",
    "Constrained Baseline",
    "Main",
    "Extended",
    "High",
    "High 10",
    "High 422",
    "High 444 Predictive",
    "High 10 Intra",
    "High 422 Intra",
    "High 444 Intra",
    "CAVLC 444 Intra",
    "Scalable Baseline",
    "Scalable High",
    "Scalable High Intra",
    "Stereo High",
    "Multiview High",
    "Constrained High",
];

/// The H.264 level menu's entries, by value (`level=` spells them so).
pub const H264_LEVELS: [&str; 20] = [
    "1", "1b", "1.1", "1.2", "1.3", "2", "2.1", "2.2", "3", "3.1", "3.2", "4", "4.1", "4.2", "5",
    "5.1", "5.2", "6", "6.1", "6.2",
];

/// `struct v4l2_plane_pix_format` (packed in the kernel; its fields fall
/// on their natural places anyway).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PlanePixFormat {
    pub sizeimage: u32,
    pub bytesperline: u32,
    pub reserved: [u16; 6],
}

/// `struct v4l2_pix_format_mplane`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PixFormatMplane {
    pub width: u32,
    pub height: u32,
    pub pixelformat: u32,
    pub field: u32,
    pub colorspace: u32,
    pub plane_fmt: [PlanePixFormat; MAX_PLANES],
    pub num_planes: u8,
    pub flags: u8,
    pub ycbcr_enc: u8,
    pub quantization: u8,
    pub xfer_func: u8,
    pub reserved: [u8; 7],
}

/// The union of `struct v4l2_format` with its multi-planar member.
#[repr(C)]
#[derive(Clone, Copy)]
pub union MplaneFormatUnion {
    pub pix_mp: PixFormatMplane,
    pub raw: [u8; 200],
    pub align: [c_ulong; 0],
}

/// `struct v4l2_format` for the multi-planar buffer types.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct MplaneFormat {
    pub kind: u32,
    pub fmt: MplaneFormatUnion,
}

/// The `m` union of `struct v4l2_plane`.
#[repr(C)]
#[derive(Clone, Copy)]
pub union PlaneLocation {
    pub mem_offset: u32,
    pub userptr: c_ulong,
    pub fd: i32,
}

/// `struct v4l2_plane`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct Plane {
    pub bytesused: u32,
    pub length: u32,
    pub m: PlaneLocation,
    pub data_offset: u32,
    pub reserved: [u32; 11],
}

impl Plane {
    /// A plane with every field zero.
    pub const ZERO: Plane = Plane {
        bytesused: 0,
        length: 0,
        m: PlaneLocation { userptr: 0 },
        data_offset: 0,
        reserved: [0; 11],
    };
}

/// `struct v4l2_fmtdesc`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct FmtDesc {
    pub index: u32,
    pub kind: u32,
    pub flags: u32,
    pub description: [u8; 32],
    pub pixelformat: u32,
    pub mbus_code: u32,
    pub reserved: [u32; 3],
}

/// `struct v4l2_querymenu` (packed in the kernel: 44 bytes; the name
/// stands for the union with the `s64` value, so no alignment is added).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct QueryMenu {
    pub id: u32,
    pub index: u32,
    pub name: [u8; 32],
    pub reserved: u32,
}

/// `struct v4l2_event_subscription`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct EventSubscription {
    pub kind: u32,
    pub id: u32,
    pub flags: u32,
    pub reserved: [u32; 5],
}

/// The union of `struct v4l2_event` (its control member holds an `s64`).
#[repr(C)]
#[derive(Clone, Copy)]
pub union EventUnion {
    pub data: [u8; 64],
    pub align: [u64; 0],
}

/// `struct timespec` as the kernel's native ioctls take it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct Timespec {
    pub sec: c_long,
    pub nsec: c_long,
}

/// `struct v4l2_event`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct Event {
    pub kind: u32,
    pub u: EventUnion,
    pub pending: u32,
    pub sequence: u32,
    pub timestamp: Timespec,
    pub id: u32,
    pub reserved: [u32; 8],
}

nix::ioctl_readwrite!(vidioc_enum_fmt, b'V', 2, FmtDesc);
nix::ioctl_readwrite!(vidioc_s_fmt_mplane, b'V', 5, MplaneFormat);
nix::ioctl_readwrite!(vidioc_querymenu, b'V', 37, QueryMenu);
nix::ioctl_read!(vidioc_dqevent, b'V', 89, Event);
nix::ioctl_write_ptr!(vidioc_subscribe_event, b'V', 90, EventSubscription);

/// A timestamp in µs as a buffer's `struct timeval`.
pub fn timeval_of(us: u64) -> Timeval {
    Timeval {
        sec: (us / 1_000_000) as c_long,
        usec: (us % 1_000_000) as c_long,
    }
}

/// A buffer's `struct timeval` in µs; `None` for a negative or malformed one.
pub fn micros_of(t: Timeval) -> Option<u64> {
    let sec = u64::try_from(t.sec).ok()?;
    let usec = u64::try_from(t.usec).ok().filter(|&u| u < 1_000_000)?;
    sec.checked_mul(1_000_000)?.checked_add(usec)
}

/// Sizes and offsets of the kernel headers on 64-bit and on 32-bit ARM
/// (`arm-linux-gnueabihf-gcc` on `linux/videodev2.h`).
const _: () = {
    let wide = size_of::<c_long>() == 8;
    assert!(size_of::<PlanePixFormat>() == 20);
    assert!(size_of::<PixFormatMplane>() == 192);
    assert!(offset_of!(PixFormatMplane, num_planes) == 180);
    assert!(size_of::<MplaneFormat>() == if wide { 208 } else { 204 });
    assert!(size_of::<Plane>() == if wide { 64 } else { 60 });
    assert!(offset_of!(Plane, data_offset) == if wide { 16 } else { 12 });
    assert!(size_of::<FmtDesc>() == 64);
    assert!(offset_of!(FmtDesc, pixelformat) == 44);
    assert!(size_of::<QueryMenu>() == 44);
    assert!(size_of::<EventSubscription>() == 32);
    assert!(size_of::<Event>() == if wide { 136 } else { 128 });
    assert!(offset_of!(Event, pending) == 72);
    assert!(offset_of!(Event, timestamp) == 80);
    assert!(offset_of!(Event, id) == if wide { 96 } else { 88 });
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_go_to_buffers_and_back_exactly() {
        for us in [0, 1, 999_999, 1_000_000, 12_345_678_901] {
            assert_eq!(micros_of(timeval_of(us)), Some(us));
        }
        assert_eq!(micros_of(Timeval { sec: -1, usec: 0 }), None);
        assert_eq!(
            micros_of(Timeval {
                sec: 1,
                usec: 1_000_000
            }),
            None
        );
    }
}
