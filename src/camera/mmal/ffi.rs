//! Hand-written bindings for the part of MMAL the camera backend uses
//! (raspberrypi/userland `interface/mmal/`: mmal_buffer.h, mmal_port.h,
//! mmal_component.h, mmal_format.h, mmal_pool.h, mmal_queue.h,
//! mmal_parameters_*.h, util/mmal_connection.h, vc/mmal_vc_api.h; and
//! bcm_host.h). Types keep the C names, so they can be checked against
//! the headers; sizes and offsets are asserted at compile time for 32-bit
//! ARM, the only target userland builds MMAL for.
#![allow(non_camel_case_types, missing_docs)]

use std::ffi::{c_char, c_void};

/// `MMAL_STATUS_T` (an enum: `MMAL_SUCCESS` is 0).
pub type MMAL_STATUS_T = u32;
pub const MMAL_SUCCESS: MMAL_STATUS_T = 0;
/// `MMAL_BOOL_T`.
pub type MMAL_BOOL_T = i32;
/// `MMAL_FOURCC_T`.
pub type MMAL_FOURCC_T = u32;

/// `MMAL_FOURCC(a,b,c,d)`: little-endian character code.
pub const fn fourcc(c: [u8; 4]) -> MMAL_FOURCC_T {
    u32::from_le_bytes(c)
}
pub const MMAL_ENCODING_H264: MMAL_FOURCC_T = fourcc(*b"H264");
pub const MMAL_ENCODING_OPAQUE: MMAL_FOURCC_T = fourcc(*b"OPQV");
pub const MMAL_ENCODING_I420: MMAL_FOURCC_T = fourcc(*b"I420");

/// `MMAL_CONNECTION_FLAG_TUNNELLING`.
pub const MMAL_CONNECTION_FLAG_TUNNELLING: u32 = 0x1;
/// `MMAL_CONNECTION_FLAG_ALLOCATION_ON_INPUT`.
pub const MMAL_CONNECTION_FLAG_ALLOCATION_ON_INPUT: u32 = 0x2;

// Parameter ids: group (id >> 16) and position in its enum.
pub const MMAL_PARAMETER_GROUP_CAMERA: u32 = 1 << 16;
pub const MMAL_PARAMETER_GROUP_VIDEO: u32 = 2 << 16;
/// Common group, 13th: takes `MMAL_PARAMETER_UINT64_T` (STC µs).
pub const MMAL_PARAMETER_SYSTEM_TIME: u32 = 13;
/// Camera group: `MMAL_PARAMETER_ROTATION` (`MMAL_PARAMETER_INT32_T`, per
/// output port).
pub const MMAL_PARAMETER_ROTATION: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x02;
/// Camera group: `MMAL_PARAMETER_AWB_MODE` (`MMAL_PARAMETER_AWBMODE_T`).
pub const MMAL_PARAMETER_AWB_MODE: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x05;
/// Camera group: `MMAL_PARAMETER_MIRROR` (`MMAL_PARAMETER_MIRROR_T`, per
/// output port).
pub const MMAL_PARAMETER_MIRROR: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x0f;
/// Camera group: `MMAL_PARAMETER_EXPOSURE_MODE` (`MMAL_PARAMETER_EXPOSUREMODE_T`).
pub const MMAL_PARAMETER_EXPOSURE_MODE: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x12;
/// Camera group: `MMAL_PARAMETER_CAMERA_INFO` (`MMAL_PARAMETER_CAMERA_INFO_T`,
/// on `vc.camera_info`'s control port).
pub const MMAL_PARAMETER_CAMERA_INFO: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x1c;
/// Camera group: `MMAL_PARAMETER_CAMERA_CUSTOM_SENSOR_CONFIG` (uint32: the
/// sensor mode, 0 = automatic).
pub const MMAL_PARAMETER_CAMERA_CUSTOM_SENSOR_CONFIG: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x37;
/// Camera group: `MMAL_PARAMETER_SHUTTER_SPEED` (uint32, µs; 0 = auto).
pub const MMAL_PARAMETER_SHUTTER_SPEED: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x43;
/// Camera group: `MMAL_PARAMETER_CAPTURE` (boolean, on the video port).
pub const MMAL_PARAMETER_CAPTURE: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x11;
/// Camera group: `MMAL_PARAMETER_CAMERA_CONFIG`.
pub const MMAL_PARAMETER_CAMERA_CONFIG: u32 = MMAL_PARAMETER_GROUP_CAMERA + 0x15;
/// Video group: `MMAL_PARAMETER_PROFILE` (`MMAL_PARAMETER_VIDEO_PROFILE_T`).
pub const MMAL_PARAMETER_PROFILE: u32 = MMAL_PARAMETER_GROUP_VIDEO + 0x02;
/// Video group: `MMAL_PARAMETER_INTRAPERIOD` (`MMAL_PARAMETER_UINT32_T`).
pub const MMAL_PARAMETER_INTRAPERIOD: u32 = MMAL_PARAMETER_GROUP_VIDEO + 0x03;
/// Video group: `MMAL_PARAMETER_VIDEO_ENCODE_INLINE_VECTORS` (boolean).
pub const MMAL_PARAMETER_VIDEO_ENCODE_INLINE_VECTORS: u32 = MMAL_PARAMETER_GROUP_VIDEO + 0x2c;

/// `MMAL_EVENT_ERROR`: an event buffer whose data is a `MMAL_STATUS_T`.
pub const MMAL_EVENT_ERROR: u32 = fourcc(*b"ERRO");

/// `MMAL_PARAM_EXPOSUREMODE_T` values used.
pub const MMAL_PARAM_EXPOSUREMODE_OFF: u32 = 0;
pub const MMAL_PARAM_EXPOSUREMODE_AUTO: u32 = 1;
pub const MMAL_PARAM_EXPOSUREMODE_SPORTS: u32 = 6;
/// `MMAL_PARAM_AWBMODE_HORIZON`, the last AWB mode piflow offers
/// (0 off, 1 auto, 2 sunlight … 9 horizon: the enum's order).
pub const MMAL_PARAM_AWBMODE_HORIZON: u32 = 9;
/// `MMAL_PARAM_MIRROR_T`: 0 none, 1 vertical, 2 horizontal, 3 both.
pub const MMAL_PARAM_MIRROR_VERTICAL: u32 = 1;
pub const MMAL_PARAM_MIRROR_HORIZONTAL: u32 = 2;

/// `MMAL_PARAMETER_CAMERA_INFO_MAX_CAMERAS`, `_MAX_FLASHES`, `_MAX_STR_LEN`.
pub const MMAL_PARAMETER_CAMERA_INFO_MAX_CAMERAS: usize = 4;
pub const MMAL_PARAMETER_CAMERA_INFO_MAX_FLASHES: usize = 2;
pub const MMAL_PARAMETER_CAMERA_INFO_MAX_STR_LEN: usize = 16;

/// `MMAL_PARAM_TIMESTAMP_MODE_RAW_STC`.
pub const MMAL_PARAM_TIMESTAMP_MODE_RAW_STC: u32 = 1;
/// `MMAL_VIDEO_PROFILE_H264_BASELINE`.
pub const MMAL_VIDEO_PROFILE_H264_BASELINE: u32 = 25;
/// `MMAL_VIDEO_LEVEL_H264_4`.
pub const MMAL_VIDEO_LEVEL_H264_4: u32 = 28;

/// `MMAL_BUFFER_HEADER_T`.
#[repr(C)]
pub struct MMAL_BUFFER_HEADER_T {
    pub next: *mut MMAL_BUFFER_HEADER_T,
    pub priv_: *mut c_void,
    pub cmd: u32,
    pub data: *mut u8,
    pub alloc_size: u32,
    pub length: u32,
    pub offset: u32,
    pub flags: u32,
    pub pts: i64,
    pub dts: i64,
    pub type_: *mut c_void,
    pub user_data: *mut c_void,
}

/// `MMAL_RECT_T`.
#[repr(C)]
pub struct MMAL_RECT_T {
    pub x: i32,
    pub y: i32,
    pub width: i32,
    pub height: i32,
}

/// `MMAL_RATIONAL_T`.
#[repr(C)]
pub struct MMAL_RATIONAL_T {
    pub num: i32,
    pub den: i32,
}

/// `MMAL_VIDEO_FORMAT_T`, the `video` member of the
/// `MMAL_ES_SPECIFIC_FORMAT_T` union (at offset 0, so a pointer to the
/// union is a pointer to it).
#[repr(C)]
pub struct MMAL_VIDEO_FORMAT_T {
    pub width: u32,
    pub height: u32,
    pub crop: MMAL_RECT_T,
    pub frame_rate: MMAL_RATIONAL_T,
    pub par: MMAL_RATIONAL_T,
    pub color_space: MMAL_FOURCC_T,
}

/// `MMAL_ES_FORMAT_T`.
#[repr(C)]
pub struct MMAL_ES_FORMAT_T {
    pub type_: u32,
    pub encoding: MMAL_FOURCC_T,
    pub encoding_variant: MMAL_FOURCC_T,
    pub es: *mut MMAL_VIDEO_FORMAT_T,
    pub bitrate: u32,
    pub flags: u32,
    pub extradata_size: u32,
    pub extradata: *mut u8,
}

/// `MMAL_PORT_T`.
#[repr(C)]
pub struct MMAL_PORT_T {
    pub priv_: *mut c_void,
    pub name: *const c_char,
    pub type_: u32,
    pub index: u16,
    pub index_all: u16,
    pub is_enabled: u32,
    pub format: *mut MMAL_ES_FORMAT_T,
    pub buffer_num_min: u32,
    pub buffer_size_min: u32,
    pub buffer_alignment_min: u32,
    pub buffer_num_recommended: u32,
    pub buffer_size_recommended: u32,
    pub buffer_num: u32,
    pub buffer_size: u32,
    pub component: *mut MMAL_COMPONENT_T,
    pub userdata: *mut c_void,
    pub capabilities: u32,
}

/// `MMAL_COMPONENT_T`.
#[repr(C)]
pub struct MMAL_COMPONENT_T {
    pub priv_: *mut c_void,
    pub userdata: *mut c_void,
    pub name: *const c_char,
    pub is_enabled: u32,
    pub control: *mut MMAL_PORT_T,
    pub input_num: u32,
    pub input: *mut *mut MMAL_PORT_T,
    pub output_num: u32,
    pub output: *mut *mut MMAL_PORT_T,
    pub clock_num: u32,
    pub clock: *mut *mut MMAL_PORT_T,
    pub port_num: u32,
    pub port: *mut *mut MMAL_PORT_T,
    pub id: u32,
}

/// `MMAL_QUEUE_T` (opaque).
#[repr(C)]
pub struct MMAL_QUEUE_T {
    _private: [u8; 0],
}

/// `MMAL_POOL_T`.
#[repr(C)]
pub struct MMAL_POOL_T {
    pub queue: *mut MMAL_QUEUE_T,
    pub headers_num: u32,
    pub header: *mut *mut MMAL_BUFFER_HEADER_T,
}

/// `MMAL_CONNECTION_CALLBACK_T`.
pub type MMAL_CONNECTION_CALLBACK_T = Option<unsafe extern "C" fn(*mut MMAL_CONNECTION_T)>;

/// `MMAL_CONNECTION_T`.
#[repr(C)]
pub struct MMAL_CONNECTION_T {
    pub user_data: *mut c_void,
    pub callback: MMAL_CONNECTION_CALLBACK_T,
    pub is_enabled: u32,
    pub flags: u32,
    pub in_: *mut MMAL_PORT_T,
    pub out: *mut MMAL_PORT_T,
    pub pool: *mut MMAL_POOL_T,
    pub queue: *mut MMAL_QUEUE_T,
    pub name: *const c_char,
    pub time_setup: i64,
    pub time_enable: i64,
    pub time_disable: i64,
}

/// `MMAL_PORT_BH_CB_T`: a port's buffer callback.
pub type MMAL_PORT_BH_CB_T =
    Option<unsafe extern "C" fn(*mut MMAL_PORT_T, *mut MMAL_BUFFER_HEADER_T)>;

/// `MMAL_PARAMETER_HEADER_T`.
#[repr(C)]
pub struct MMAL_PARAMETER_HEADER_T {
    pub id: u32,
    pub size: u32,
}

impl MMAL_PARAMETER_HEADER_T {
    /// The header of parameter `id` held in a `T`.
    pub fn of<T>(id: u32) -> Self {
        Self {
            id,
            size: std::mem::size_of::<T>() as u32,
        }
    }
}

/// `MMAL_PARAMETER_CAMERA_CONFIG_T`.
#[repr(C)]
pub struct MMAL_PARAMETER_CAMERA_CONFIG_T {
    pub hdr: MMAL_PARAMETER_HEADER_T,
    pub max_stills_w: u32,
    pub max_stills_h: u32,
    pub stills_yuv422: u32,
    pub one_shot_stills: u32,
    pub max_preview_video_w: u32,
    pub max_preview_video_h: u32,
    pub num_preview_video_frames: u32,
    pub stills_capture_circular_buffer_height: u32,
    pub fast_preview_resume: u32,
    pub use_stc_timestamp: u32,
}

/// `MMAL_PARAMETER_UINT64_T`.
#[repr(C)]
pub struct MMAL_PARAMETER_UINT64_T {
    pub hdr: MMAL_PARAMETER_HEADER_T,
    pub value: u64,
}

/// `MMAL_PARAMETER_UINT32_T`.
#[repr(C)]
pub struct MMAL_PARAMETER_UINT32_T {
    pub hdr: MMAL_PARAMETER_HEADER_T,
    pub value: u32,
}

/// `MMAL_PARAMETER_BOOLEAN_T`.
#[repr(C)]
pub struct MMAL_PARAMETER_BOOLEAN_T {
    pub hdr: MMAL_PARAMETER_HEADER_T,
    pub enable: MMAL_BOOL_T,
}

/// `MMAL_PARAMETER_INT32_T` (also the layout of the one-enum parameters:
/// `MMAL_PARAMETER_EXPOSUREMODE_T`, `_AWBMODE_T`, `_MIRROR_T`).
#[repr(C)]
pub struct MMAL_PARAMETER_INT32_T {
    pub hdr: MMAL_PARAMETER_HEADER_T,
    pub value: i32,
}

/// `MMAL_PARAMETER_CAMERA_INFO_CAMERA_T`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct MMAL_PARAMETER_CAMERA_INFO_CAMERA_T {
    pub port_id: u32,
    pub max_width: u32,
    pub max_height: u32,
    pub lens_present: MMAL_BOOL_T,
    pub camera_name: [c_char; MMAL_PARAMETER_CAMERA_INFO_MAX_STR_LEN],
}

/// `MMAL_PARAMETER_CAMERA_INFO_T`.
#[repr(C)]
pub struct MMAL_PARAMETER_CAMERA_INFO_T {
    pub hdr: MMAL_PARAMETER_HEADER_T,
    pub num_cameras: u32,
    pub num_flashes: u32,
    pub cameras: [MMAL_PARAMETER_CAMERA_INFO_CAMERA_T; MMAL_PARAMETER_CAMERA_INFO_MAX_CAMERAS],
    /// `MMAL_PARAMETER_CAMERA_INFO_FLASH_T` (one enum each).
    pub flashes: [u32; MMAL_PARAMETER_CAMERA_INFO_MAX_FLASHES],
}

/// `MMAL_PARAMETER_VIDEO_PROFILE_T` with its one-element `profile` array.
#[repr(C)]
pub struct MMAL_PARAMETER_VIDEO_PROFILE_T {
    pub hdr: MMAL_PARAMETER_HEADER_T,
    pub profile: u32,
    pub level: u32,
}

/// Component names.
pub const CAMERA: &std::ffi::CStr = c"vc.ril.camera";
pub const VIDEO_ENCODER: &std::ffi::CStr = c"vc.ril.video_encode";
pub const NULL_SINK: &std::ffi::CStr = c"vc.null_sink";
/// `MMAL_COMPONENT_DEFAULT_CAMERA_INFO`.
pub const CAMERA_INFO: &std::ffi::CStr = c"vc.camera_info";

/// The camera's output ports.
pub const CAMERA_PREVIEW_PORT: usize = 0;
pub const CAMERA_VIDEO_PORT: usize = 1;

// The userland libraries; which ones (and from where) is the build
// script's choice (`PIFLOW_MMAL_LIBS`, `PIFLOW_MMAL_LIB_DIR`).
extern "C" {
    // libmmal_core
    pub fn mmal_component_create(
        name: *const c_char,
        component: *mut *mut MMAL_COMPONENT_T,
    ) -> MMAL_STATUS_T;
    pub fn mmal_component_destroy(component: *mut MMAL_COMPONENT_T) -> MMAL_STATUS_T;
    pub fn mmal_component_enable(component: *mut MMAL_COMPONENT_T) -> MMAL_STATUS_T;
    pub fn mmal_component_disable(component: *mut MMAL_COMPONENT_T) -> MMAL_STATUS_T;
    pub fn mmal_port_format_commit(port: *mut MMAL_PORT_T) -> MMAL_STATUS_T;
    pub fn mmal_port_enable(port: *mut MMAL_PORT_T, cb: MMAL_PORT_BH_CB_T) -> MMAL_STATUS_T;
    pub fn mmal_port_disable(port: *mut MMAL_PORT_T) -> MMAL_STATUS_T;
    pub fn mmal_port_parameter_set(
        port: *mut MMAL_PORT_T,
        param: *const MMAL_PARAMETER_HEADER_T,
    ) -> MMAL_STATUS_T;
    pub fn mmal_port_parameter_get(
        port: *mut MMAL_PORT_T,
        param: *mut MMAL_PARAMETER_HEADER_T,
    ) -> MMAL_STATUS_T;
    pub fn mmal_port_send_buffer(
        port: *mut MMAL_PORT_T,
        buffer: *mut MMAL_BUFFER_HEADER_T,
    ) -> MMAL_STATUS_T;
    pub fn mmal_port_pool_create(
        port: *mut MMAL_PORT_T,
        headers: u32,
        payload_size: u32,
    ) -> *mut MMAL_POOL_T;
    pub fn mmal_port_pool_destroy(port: *mut MMAL_PORT_T, pool: *mut MMAL_POOL_T);
    pub fn mmal_format_copy(dst: *mut MMAL_ES_FORMAT_T, src: *mut MMAL_ES_FORMAT_T);
    pub fn mmal_queue_get(queue: *mut MMAL_QUEUE_T) -> *mut MMAL_BUFFER_HEADER_T;
    pub fn mmal_buffer_header_release(buffer: *mut MMAL_BUFFER_HEADER_T);
    pub fn mmal_buffer_header_mem_lock(buffer: *mut MMAL_BUFFER_HEADER_T) -> MMAL_STATUS_T;
    pub fn mmal_buffer_header_mem_unlock(buffer: *mut MMAL_BUFFER_HEADER_T);

    // libmmal_util
    pub fn mmal_connection_create(
        connection: *mut *mut MMAL_CONNECTION_T,
        out: *mut MMAL_PORT_T,
        in_: *mut MMAL_PORT_T,
        flags: u32,
    ) -> MMAL_STATUS_T;
    pub fn mmal_connection_enable(connection: *mut MMAL_CONNECTION_T) -> MMAL_STATUS_T;
    pub fn mmal_connection_disable(connection: *mut MMAL_CONNECTION_T) -> MMAL_STATUS_T;
    pub fn mmal_connection_destroy(connection: *mut MMAL_CONNECTION_T) -> MMAL_STATUS_T;
    pub fn mmal_status_to_string(status: MMAL_STATUS_T) -> *const c_char;

    // libmmal_vc_client (reference-counted; also keeps the library, whose
    // loading registers the vc.* components, linked)
    pub fn mmal_vc_init() -> MMAL_STATUS_T;
    pub fn mmal_vc_deinit();

    // libbcm_host
    pub fn bcm_host_init();
}

/// Size, alignment and field offsets as the userland headers give them
/// for armv7 (gcc, `arm-linux-gnueabihf`).
#[cfg(all(target_arch = "arm", target_pointer_width = "32"))]
mod layout {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    macro_rules! layout {
        ($t:ty, $size:expr, $align:expr $(, $f:ident @ $off:expr)*) => {
            const _: () = assert!(size_of::<$t>() == $size && align_of::<$t>() == $align);
            $(const _: () = assert!(offset_of!($t, $f) == $off);)*
        };
    }

    layout!(MMAL_BUFFER_HEADER_T, 56, 8, cmd @ 8, data @ 12, length @ 20, offset @ 24, flags @ 28, pts @ 32, dts @ 40, user_data @ 52);
    layout!(MMAL_PORT_T, 64, 4, type_ @ 8, index @ 12, is_enabled @ 16, format @ 20, buffer_num_min @ 24, buffer_size_recommended @ 40, buffer_num @ 44, buffer_size @ 48, component @ 52, userdata @ 56, capabilities @ 60);
    layout!(MMAL_COMPONENT_T, 56, 4, is_enabled @ 12, control @ 16, input @ 24, output_num @ 28, output @ 32, id @ 52);
    layout!(MMAL_ES_FORMAT_T, 32, 4, encoding @ 4, es @ 12, bitrate @ 16, extradata @ 28);
    layout!(MMAL_VIDEO_FORMAT_T, 44, 4, crop @ 8, frame_rate @ 24, par @ 32, color_space @ 40);
    layout!(MMAL_POOL_T, 12, 4, headers_num @ 4, header @ 8);
    layout!(MMAL_CONNECTION_T, 64, 8, flags @ 12, in_ @ 16, out @ 20, pool @ 24, queue @ 28, time_setup @ 40, time_disable @ 56);
    layout!(MMAL_PARAMETER_CAMERA_CONFIG_T, 48, 4, fast_preview_resume @ 40, use_stc_timestamp @ 44);
    layout!(MMAL_PARAMETER_UINT64_T, 16, 8, value @ 8);
    layout!(MMAL_PARAMETER_UINT32_T, 12, 4, value @ 8);
    layout!(MMAL_PARAMETER_BOOLEAN_T, 12, 4, enable @ 8);
    layout!(MMAL_PARAMETER_VIDEO_PROFILE_T, 16, 4, profile @ 8, level @ 12);
    layout!(MMAL_PARAMETER_INT32_T, 12, 4, value @ 8);
    layout!(MMAL_PARAMETER_CAMERA_INFO_CAMERA_T, 32, 4, max_width @ 4, max_height @ 8, lens_present @ 12, camera_name @ 16);
    layout!(MMAL_PARAMETER_CAMERA_INFO_T, 152, 4, num_cameras @ 8, num_flashes @ 12, cameras @ 16, flashes @ 144);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constants_are_the_headers_values() {
        // Values printed from the userland headers compiled for armv7.
        assert_eq!(MMAL_ENCODING_H264, 0x3436_3248);
        assert_eq!(MMAL_ENCODING_OPAQUE, 0x5651_504f);
        assert_eq!(MMAL_ENCODING_I420, 0x3032_3449);
        assert_eq!(MMAL_PARAMETER_CAMERA_CONFIG, 0x10015);
        assert_eq!(MMAL_PARAMETER_CAPTURE, 0x10011);
        assert_eq!(MMAL_PARAMETER_PROFILE, 0x20002);
        assert_eq!(MMAL_PARAMETER_INTRAPERIOD, 0x20003);
        assert_eq!(MMAL_PARAMETER_VIDEO_ENCODE_INLINE_VECTORS, 0x2002c);
        assert_eq!(MMAL_PARAMETER_ROTATION, 0x10002);
        assert_eq!(MMAL_PARAMETER_AWB_MODE, 0x10005);
        assert_eq!(MMAL_PARAMETER_MIRROR, 0x1000f);
        assert_eq!(MMAL_PARAMETER_EXPOSURE_MODE, 0x10012);
        assert_eq!(MMAL_PARAMETER_CAMERA_INFO, 0x1001c);
        assert_eq!(MMAL_PARAMETER_CAMERA_CUSTOM_SENSOR_CONFIG, 0x10037);
        assert_eq!(MMAL_PARAMETER_SHUTTER_SPEED, 0x10043);
        assert_eq!(MMAL_EVENT_ERROR, 0x4f52_5245);
    }
}
