//! The start of a server: the listener is bound first, and while the store opens (its
//! migrations run) the server already answers `/healthz` (alive), `/readyz` (`503`, not ready:
//! migrating) and every other request `503` with the JSON envelope and `Retry-After`, so a load
//! balancer and a client see an instance that is starting rather than a refused connection.

use std::future::Future;
use std::io::ErrorKind;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::routing::get;
use tokio::net::{TcpListener, TcpStream};
use tokio_util::sync::CancellationToken;

use crate::api::health;
use crate::db::Engine;
use crate::error::ApiError;
use crate::readiness::Readiness;

/// How long connections of the starting phase may take to finish once the store is open.
const HANDOVER: Duration = Duration::from_secs(2);

/// The listener, lent to the starting phase's server and handed back afterwards.
struct Lent(Arc<TcpListener>);

impl axum::serve::Listener for Lent {
    type Io = TcpStream;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (TcpStream, SocketAddr) {
        loop {
            match self.0.accept().await {
                Ok(accepted) => return accepted,
                // As axum's own listener: a connection that failed is the client's business;
                // anything else (out of file descriptors) is waited out.
                Err(e)
                    if matches!(
                        e.kind(),
                        ErrorKind::ConnectionRefused
                            | ErrorKind::ConnectionAborted
                            | ErrorKind::ConnectionReset
                    ) => {}
                Err(e) => {
                    tracing::error!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.0.local_addr()
    }
}

fn router(database: (Engine, Arc<str>), readiness: Readiness) -> Router {
    let (engine, version) = database;
    Router::new()
        .route(
            "/healthz",
            get(move || std::future::ready(health::alive(engine, &version))),
        )
        .route(
            "/readyz",
            get(move || std::future::ready(health::readiness(readiness.check()))),
        )
        .fallback(|| async {
            ApiError::Overloaded(
                "the server is starting: the store is opening".into(),
                Duration::from_secs(1),
            )
        })
}

/// Serves the starting phase on `listener` (through TLS when `tls` is given) until `opening`
/// completes; returns the listener, with no connection of that phase left on it, and what
/// `opening` returned.
pub async fn serve_while<T>(
    listener: TcpListener,
    tls: Option<Arc<rustls::ServerConfig>>,
    database: (Engine, Arc<str>),
    readiness: Readiness,
    opening: impl Future<Output = T>,
) -> (TcpListener, T) {
    let listener = Arc::new(listener);
    let done = CancellationToken::new();
    let mut server = tokio::spawn(crate::tls::serve(
        Lent(listener.clone()),
        tls,
        router(database, readiness),
        done.clone().cancelled_owned(),
    ));
    let opened = opening.await;
    done.cancel();
    // Its connections close after their current request; one that never sends one is dropped.
    if tokio::time::timeout(HANDOVER, &mut server).await.is_err() {
        tracing::warn!("a connection of the starting phase did not finish; dropped");
        server.abort();
        let _ = server.await;
    }
    let listener =
        Arc::try_unwrap(listener).expect("the starting phase's server has ended with its listener");
    (listener, opened)
}
