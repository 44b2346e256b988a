//! Fuzz target: `tasktokens_fuzz::task_encoder_file` on each input (see fuzz/README.md).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| tasktokens_fuzz::task_encoder_file(data));
