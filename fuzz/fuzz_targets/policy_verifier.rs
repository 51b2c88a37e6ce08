//! The agent's policy verifier. Properties: `qbatch_fuzz_harness::policy_verifier`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    qbatch_fuzz_harness::policy_verifier(data);
});
