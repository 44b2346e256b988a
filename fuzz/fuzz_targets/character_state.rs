//! Fuzz target: `tasktokens_fuzz::character_state` on each input (see fuzz/README.md).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| tasktokens_fuzz::character_state(data));
