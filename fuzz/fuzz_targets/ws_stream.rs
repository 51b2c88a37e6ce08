//! WebSocket frames: `AgentMessage` decoding and episode assembly. Properties: `qbatch_fuzz_harness::ws_stream`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    qbatch_fuzz_harness::ws_stream(data);
});
