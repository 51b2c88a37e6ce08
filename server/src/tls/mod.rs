//! TLS on the server's own listener (`--tls-cert`, `--tls-key`): rustls with the ring
//! provider, for the whole router (REST, WebSocket, dashboard) and the starting phase alike.
//!
//! Layout:
//! - [`config`]: the flags and the PEM files, read and checked once at start.
//! - [`listener`]: a listener that hands axum connections once their handshake is done.

pub mod config;
pub mod listener;

pub use config::{TlsFiles, TlsFlags};
pub use listener::{TlsListener, serve};
