//! Between the server instances of one PostgreSQL database: what an instance's writer commits
//! is announced with `NOTIFY` inside the committing transaction (so a notification exists only
//! for what was committed), and every other instance's listener repeats it to its own hub. A
//! policy published on one instance then reaches the WebSocket agents and the dashboards of
//! all, the trainers hear of episodes stored anywhere, and a run created on one instance gets
//! a trainer job on every other.
//!
//! Notifications lost while a listener reconnects are made good by polling: trainer jobs look
//! at their run every lease period, and agents poll for policies.

use serde::{Deserialize, Serialize};
use sqlx::AnyConnection;
use sqlx::postgres::PgListener;
use tokio_util::sync::CancellationToken;

use crate::hub::{Hub, ServerEvent};
use crate::trainer::Trainer;

/// The channel every instance listens on.
pub const CHANNEL: &str = "qbatch";

/// Below PostgreSQL's 8000-byte payload limit; larger events go out as a bare "changed".
const MAX_PAYLOAD: usize = 7_800;

/// One committed group's news, as one notification.
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
pub struct Note {
    /// The instance that committed it (its own listener skips it).
    pub from: String,
    /// Runs whose summary changed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub changed: Vec<String>,
    /// Runs with new episodes for their trainer.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub wake: Vec<String>,
    /// Server events, as (SSE name, JSON data).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub events: Vec<(String, serde_json::Value)>,
}

impl Note {
    /// Whether there is nothing to tell.
    pub fn is_empty(&self) -> bool {
        self.changed.is_empty() && self.wake.is_empty() && self.events.is_empty()
    }

    /// The payload; events that would not fit are left out (their runs are in `changed`, so
    /// other instances still refresh the run's summary).
    pub fn payload(mut self) -> String {
        self.changed.sort_unstable();
        self.changed.dedup();
        self.wake.sort_unstable();
        self.wake.dedup();
        let full = serde_json::to_string(&self).unwrap_or_default();
        if full.len() <= MAX_PAYLOAD {
            return full;
        }
        self.events.clear();
        serde_json::to_string(&self).unwrap_or_default()
    }

    /// Repeats the note to this instance's hub and trainer.
    pub fn deliver(self, hub: &Hub, trainer: &Trainer) {
        for run in &self.changed {
            trainer.start_job(run);
            hub.run_changed(run);
        }
        for run in &self.wake {
            trainer.start_job(run);
            hub.wake_trainer(run);
        }
        for (name, data) in self.events {
            match ServerEvent::from_parts(&name, data) {
                Some(event) => hub.send(event),
                None => tracing::warn!(event = %name, "an instance sent an unknown event"),
            }
        }
    }
}

/// Queues the note in the open transaction of `conn`; it is sent when that commits.
pub async fn announce(conn: &mut AnyConnection, note: Note) -> anyhow::Result<()> {
    if note.is_empty() {
        return Ok(());
    }
    sqlx::query("SELECT CAST(pg_notify($1, $2) AS TEXT)")
        .bind(CHANNEL)
        .bind(note.payload())
        .execute(conn)
        .await?;
    Ok(())
}

/// Listens until cancelled, repeating other instances' notes to `hub` and `trainer`. sqlx's
/// listener connects again by itself after a lost connection.
pub async fn listen(url: String, hub: Hub, trainer: Trainer, cancel: CancellationToken) {
    let mut listener = loop {
        match connect(&url).await {
            Ok(l) => break l,
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for other instances yet");
                tokio::select! {
                    _ = cancel.cancelled() => return,
                    _ = tokio::time::sleep(std::time::Duration::from_secs(1)) => {}
                }
            }
        }
    };
    loop {
        let received = tokio::select! {
            _ = cancel.cancelled() => return,
            n = listener.recv() => n,
        };
        match received {
            Ok(n) => match serde_json::from_str::<Note>(n.payload()) {
                Ok(note) if note.from != hub.instance() => note.deliver(&hub, &trainer),
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "an unreadable notification"),
            },
            Err(e) => {
                tracing::warn!(error = %e, "listening for other instances");
                tokio::time::sleep(std::time::Duration::from_millis(250)).await;
            }
        }
    }
}

async fn connect(url: &str) -> anyhow::Result<PgListener> {
    let mut listener = PgListener::connect(url).await?;
    listener.listen(CHANNEL).await?;
    Ok(listener)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_note_reads_back_as_written_and_oversized_events_are_left_out() {
        let note = Note {
            from: "a".into(),
            changed: vec!["r2".into(), "r1".into(), "r2".into()],
            wake: vec!["r1".into()],
            events: vec![("policy".into(), serde_json::json!({"version": 3}))],
        };
        let back: Note = serde_json::from_str(&note.clone().payload()).unwrap();
        assert_eq!(back.changed, ["r1", "r2"]);
        assert_eq!(back.events, note.events);
        let big = Note {
            events: vec![("metric".into(), serde_json::json!("x".repeat(9_000)))],
            ..note
        };
        let payload = big.payload();
        assert!(payload.len() <= MAX_PAYLOAD, "{}", payload.len());
        let back: Note = serde_json::from_str(&payload).unwrap();
        assert!(back.events.is_empty() && back.changed == ["r1", "r2"]);
    }
}
