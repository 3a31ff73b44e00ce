//! libFuzzer entry point of `piflow_fuzz::h264` (see fuzz/src/lib.rs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| piflow_fuzz::h264(data));
