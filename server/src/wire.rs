//! The JSON types of the HTTP API, the Server-Sent Events and the WebSocket protocol.
//!
//! They are defined once, in [`qbatch_core::wire`], which the robot agent uses too (built here
//! with its `openapi` feature, for `/api/openapi.json`); this module re-exports them so the
//! server's modules name them `crate::wire::…`. The contract is written out in
//! `docs/protocol.md`.

pub use qbatch_core::wire::*;
