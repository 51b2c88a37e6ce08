//! The run's deployment as the agent knows it: its slot and the [`Deployment`], pushed over
//! the WebSocket (`deployment` messages) and polled with `GET /api/runs/{id}/assignment`, so a
//! lost push only delays a change by one poll interval. The control loop evaluates
//! [`qbatch_core::wire::assign`] on it at the start of each episode, never mid-episode.

use std::time::Duration;

use qbatch_core::wire::{AssignmentAnswer, Deployment};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

use super::http::{RequestError, ServerClient};

/// The agent's slot and the run's deployment, as last heard from the server.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KnownDeployment {
    /// The agent's slot (given by the server once per agent name).
    pub slot: u32,
    /// The run's deployment.
    pub deployment: Deployment,
}

impl From<AssignmentAnswer> for KnownDeployment {
    fn from(a: AssignmentAnswer) -> Self {
        Self {
            slot: a.slot,
            deployment: a.deployment,
        }
    }
}

/// The latest [`KnownDeployment`]; `None` until the server told one (or when it has none).
pub type DeploymentWatch = watch::Receiver<Option<KnownDeployment>>;

/// Follows the deployment's pushes and polls it.
pub struct DeploymentSource {
    client: ServerClient,
    agent: String,
    has_baseline: bool,
    pushes: mpsc::Receiver<KnownDeployment>,
    poll_interval: Duration,
    known: watch::Sender<Option<KnownDeployment>>,
}

impl DeploymentSource {
    /// A source for `agent` (whose robot has a baseline controller or not) on `client`'s run,
    /// starting from `initial` (the answer at join); `pushes` carries the WebSocket's messages.
    pub fn new(
        client: ServerClient,
        agent: String,
        has_baseline: bool,
        initial: Option<KnownDeployment>,
        pushes: mpsc::Receiver<KnownDeployment>,
        poll_interval: Duration,
    ) -> (Self, DeploymentWatch) {
        let (known, rx) = watch::channel(initial);
        (
            Self {
                client,
                agent,
                has_baseline,
                pushes,
                poll_interval,
                known,
            },
            rx,
        )
    }

    /// Asks the server once (at join, so the first episode already follows the assignment);
    /// `None` when the server has no deployment or cannot answer now.
    pub async fn ask(
        client: &ServerClient,
        agent: &str,
        has_baseline: bool,
    ) -> Option<KnownDeployment> {
        match client.assignment(agent, has_baseline).await {
            Ok(answer) => answer.map(KnownDeployment::from),
            Err(e) => {
                tracing::debug!(error = %e, "no assignment at join; polled later");
                None
            }
        }
    }

    /// Polls and follows pushes until cancelled.
    pub async fn run(mut self, cancel: CancellationToken) {
        let mut poll = tokio::time::interval(self.poll_interval);
        poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut told_unsupported = false;
        let mut pushing = true;
        loop {
            let heard = tokio::select! {
                _ = cancel.cancelled() => return,
                _ = poll.tick() => match self.client.assignment(&self.agent, self.has_baseline).await {
                    Ok(Some(a)) => Some(a.into()),
                    Ok(None) => {
                        if !told_unsupported {
                            tracing::info!("the server assigns no episodes (no assignment endpoint): exploring with the newest version");
                            told_unsupported = true;
                        }
                        None
                    }
                    Err(RequestError::Denied { status, detail }) => {
                        tracing::warn!(status, %detail, "the assignment was refused");
                        None
                    }
                    Err(e) => {
                        tracing::debug!(error = %e, "the assignment poll failed; the next one retries");
                        None
                    }
                },
                p = self.pushes.recv(), if pushing => {
                    // None: no more pushes (the uplink stopped); keep polling.
                    pushing = p.is_some();
                    p
                }
            };
            if let Some(heard) = heard {
                // A poll answered before a change can arrive after its push: keep the later.
                self.known.send_if_modified(|k| {
                    let newer = k.is_none_or(|k| heard.deployment.is_not_older_than(&k.deployment));
                    let changed = newer && *k != Some(heard);
                    if changed {
                        *k = Some(heard);
                    }
                    changed
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_core::wire::DeploymentConfig;
    use qbatch_core::wire::Version;

    /// A client of a server that is not there (the discard port).
    fn client() -> ServerClient {
        let tls = qbatch_tls_client::client_config(None).unwrap();
        ServerClient::new("http://127.0.0.1:9", "r", "t", tls).unwrap()
    }

    #[tokio::test]
    async fn a_push_reaches_the_watch_while_the_polls_fail() {
        // Nothing listens on the discard port: every poll fails, pushes still arrive.
        let client = client();
        let (tx, rx) = mpsc::channel(4);
        let (source, mut known) = DeploymentSource::new(
            client,
            "robot-1".into(),
            true,
            None,
            rx,
            Duration::from_millis(50),
        );
        let cancel = CancellationToken::new();
        let task = tokio::spawn(source.run(cancel.clone()));
        let pushed = KnownDeployment {
            slot: 3,
            deployment: Deployment {
                revision: 0,
                champion: Some(Version::new(2)),
                challenger: None,
                pinned: None,
                newest: Some(Version::new(4)),
                config: DeploymentConfig::default(),
            },
        };
        tx.send(pushed).await.unwrap();
        tokio::time::timeout(Duration::from_secs(5), known.changed())
            .await
            .expect("the push arrives")
            .unwrap();
        assert_eq!(*known.borrow(), Some(pushed));
        // A failed poll keeps what was heard.
        tokio::time::sleep(Duration::from_millis(150)).await;
        assert_eq!(*known.borrow(), Some(pushed));
        cancel.cancel();
        task.await.unwrap();
    }

    #[tokio::test]
    async fn an_older_deployment_never_replaces_a_newer_one() {
        let client = client();
        let (tx, rx) = mpsc::channel(4);
        let (source, mut known) = DeploymentSource::new(
            client,
            "robot-1".into(),
            true,
            None,
            rx,
            Duration::from_secs(60),
        );
        let cancel = CancellationToken::new();
        let task = tokio::spawn(source.run(cancel.clone()));
        let at = |revision: u64, pinned: Option<u64>| KnownDeployment {
            slot: 0,
            deployment: Deployment {
                revision,
                champion: Some(Version::new(2)),
                challenger: None,
                pinned: pinned.map(Version::new),
                newest: Some(Version::new(4)),
                config: DeploymentConfig::default(),
            },
        };
        // The pin's push (revision 5), then a poll answered before the pin (revision 4).
        tx.send(at(5, Some(1))).await.unwrap();
        tx.send(at(4, None)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert_eq!(
            *known.borrow_and_update(),
            Some(at(5, Some(1))),
            "the older answer replaced the pin"
        );
        // The unpin (revision 6) replaces it.
        tx.send(at(6, None)).await.unwrap();
        tokio::time::timeout(Duration::from_secs(5), known.changed())
            .await
            .expect("the unpin arrives")
            .unwrap();
        assert_eq!(*known.borrow(), Some(at(6, None)));
        cancel.cancel();
        task.await.unwrap();
    }
}
