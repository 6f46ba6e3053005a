//! The scene importers. The body is `sanerf_fuzz::pose_files`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| sanerf_fuzz::pose_files(data));
