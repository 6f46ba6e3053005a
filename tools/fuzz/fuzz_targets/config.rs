//! The pipeline config parser. The body is `sanerf_fuzz::config`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| sanerf_fuzz::config(data));
