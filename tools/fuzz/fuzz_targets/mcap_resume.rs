//! The resume reader: stage files, their restore, checkpoints, the replay scan. The body is `sanerf_fuzz::mcap_resume`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| sanerf_fuzz::mcap_resume(data));
