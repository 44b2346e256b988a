//! Fuzz target: `tasktokens_fuzz::bfm_file` on each input (see fuzz/README.md).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| tasktokens_fuzz::bfm_file(data));
