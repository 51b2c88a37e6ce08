//! The HTTP upload body: JSON, `validate_upload` and `Episode::new`. Properties: `qbatch_fuzz_harness::episode_upload`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    qbatch_fuzz_harness::episode_upload(data);
});
