//! A TLS listener for `axum::serve`: it accepts TCP connections from any axum listener and
//! hands over each one once its handshake is done, so axum's graceful shutdown, the starting
//! phase's lent listener and `TCP_NODELAY` work as without TLS.
//!
//! Handshakes run in their own tasks, several at a time, each bounded by
//! [`HANDSHAKE_TIMEOUT`]: a client that stalls in its handshake holds up no other.

use std::fmt::Debug;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::serve::Listener;
use tokio::task::JoinSet;
use tokio_rustls::TlsAcceptor;
use tokio_rustls::server::TlsStream;

/// Longest a client may take for its TLS handshake.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// Serves `app` on `listener` until `shutdown` completes, through TLS when `tls` is given.
pub async fn serve<L>(
    listener: L,
    tls: Option<Arc<rustls::ServerConfig>>,
    app: Router,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()>
where
    L: Listener,
    L::Addr: Debug + 'static,
{
    match tls {
        None => {
            axum::serve(listener, app)
                .with_graceful_shutdown(shutdown)
                .await
        }
        Some(config) => {
            axum::serve(TlsListener::new(listener, config), app)
                .with_graceful_shutdown(shutdown)
                .await
        }
    }
}

/// A connection of `L` with its TLS handshake done, and the peer's address.
type Accepted<L> = (TlsStream<<L as Listener>::Io>, <L as Listener>::Addr);

/// Connections of `L` after a completed TLS handshake.
pub struct TlsListener<L: Listener> {
    inner: L,
    acceptor: TlsAcceptor,
    /// The handshakes under way: a connection, or `None` for one that failed.
    handshakes: JoinSet<Option<Accepted<L>>>,
}

impl<L: Listener> TlsListener<L>
where
    L::Addr: 'static,
{
    /// TLS with `config` over the connections of `inner`.
    pub fn new(inner: L, config: Arc<rustls::ServerConfig>) -> Self {
        Self {
            inner,
            acceptor: TlsAcceptor::from(config),
            handshakes: JoinSet::new(),
        }
    }
}

impl<L> Listener for TlsListener<L>
where
    L: Listener,
    L::Addr: Debug + 'static,
{
    type Io = TlsStream<L::Io>;
    type Addr = L::Addr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        // Both branches are cancel-safe: what is in progress stays in `self`.
        loop {
            tokio::select! {
                (io, addr) = self.inner.accept() => {
                    let acceptor = self.acceptor.clone();
                    self.handshakes.spawn(async move {
                        match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(io)).await {
                            Ok(Ok(stream)) => Some((stream, addr)),
                            Ok(Err(e)) => {
                                tracing::info!(peer = ?addr, error = %e, "TLS handshake failed");
                                None
                            }
                            Err(_) => {
                                tracing::info!(peer = ?addr, "TLS handshake timed out");
                                None
                            }
                        }
                    });
                }
                Some(done) = self.handshakes.join_next(), if !self.handshakes.is_empty() => {
                    if let Ok(Some(connection)) = done {
                        return connection;
                    }
                }
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        self.inner.local_addr()
    }
}
