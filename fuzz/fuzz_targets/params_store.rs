//! libFuzzer entry point of `piflow_fuzz::params_store` (see fuzz/src/lib.rs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| piflow_fuzz::params_store(data));
