//! Task-spec JSON and `TaskSpec::validate`. Properties: `qbatch_fuzz_harness::task_spec`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    qbatch_fuzz_harness::task_spec(data);
});
