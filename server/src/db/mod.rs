//! The store, on SQLite (the embedded default: one file) or PostgreSQL (several server
//! instances on one database): one write connection (owned by [`crate::writer`]) and a pool of
//! readers, over sqlx's `Any` driver so that every statement is written once for both.
//!
//! What differs between the engines lives in [`sqlite`] and [`postgres`]: how a connection is
//! opened and made durable (SQLite: WAL with `synchronous=FULL`; PostgreSQL:
//! `synchronous_commit=on`), the migrations (`migrations/sqlite/`, `migrations/postgres/`,
//! applied at start), how a write transaction begins and locks rows, and the database's clock.
//! [`sql`] holds what keeps the shared statements portable; [`schema`] checks that an existing
//! database is ours.
//!
//! Layout: [`store`] opens it ([`open`] a [`Target`], on an [`Engine`]); [`runs`],
//! [`episodes`] (stored and open ones), [`export`] (a run's episodes as NDJSON), [`policies`],
//! [`metrics`], [`versions`] (per-version measurements), [`deployments`] (champion, events,
//! agent slots), [`leases`] (which instance trains a run); [`tx`] the writer's transactions
//! and savepoints; [`codec`] packs f32/u32
//! arrays into little-endian BLOBs. This file only lists and re-exports: the files import each
//! other by their defining file, in one direction only.

pub mod codec;
pub mod deployments;
pub mod engine;
pub mod episodes;
pub mod export;
pub mod leases;
pub mod metrics;
pub mod policies;
pub mod postgres;
pub mod runs;
pub mod schema;
pub mod sql;
pub mod sqlite;
pub mod store;
pub mod target;
pub mod tx;
pub mod versions;

pub use engine::Engine;
pub use sqlite::check_is_ours;
pub use store::{Store, WriteConnection, open, ping};
pub use target::Target;
