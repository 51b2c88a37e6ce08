//! The writer task: takes the queued commands in groups, applies each group in one
//! transaction, commits once, then answers.

use std::sync::Arc;
use std::time::Duration;

use sqlx::SqliteConnection;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::command::Command;
use super::faults::WriterFaults;
use super::group::{Group, MAX_GROUP, parts};
use super::stats::{Counters, GroupStats};
use super::stream::OpenEpisodes;
use crate::db;
use crate::hub::Hub;
use crate::telemetry::Telemetry;

/// The task's body: runs until `stop` is cancelled or every handle is dropped.
pub(super) async fn run(
    mut conn: SqliteConnection,
    mut rx: mpsc::Receiver<Command>,
    hub: Hub,
    stop: CancellationToken,
    faults: WriterFaults,
    counters: Arc<Counters>,
    telemetry: Telemetry,
) {
    faults.announce();
    let mut open = OpenEpisodes::default();
    let mut closing = false;
    loop {
        let next = tokio::select! {
            c = rx.recv() => c,
            _ = stop.cancelled(), if !closing => {
                // Refuse new commands; what is queued is still received, committed and answered.
                rx.close();
                closing = true;
                continue;
            }
        };
        let Some(first) = next else { break };
        faults.before_group().await;
        let mut commands = vec![first];
        while commands.len() < MAX_GROUP
            && let Ok(c) = rx.try_recv()
        {
            commands.push(c);
        }
        let carried = GroupStats::of(&commands);
        match Group::begin(&mut conn, &mut open, carried).await {
            Ok(mut group) => {
                for part in parts(commands) {
                    group.apply(part).await;
                }
                group.commit(&faults, &hub, &counters, &telemetry).await;
            }
            Err(e) => {
                telemetry.write_group(commands.len(), Duration::ZERO, Err(e.to_string()));
                commands.into_iter().for_each(|c| c.refuse(e.clone()));
            }
        }
        open.trim();
    }
    db::close(conn).await;
    tracing::debug!("writer stopped");
}
