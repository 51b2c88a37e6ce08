//! An agent seen: its slot (given on its first sighting), whether its robot has a baseline
//! controller, when it was seen, and the assignment it asked for, computed on the deployment
//! read in the same transaction.

use sqlx::AnyConnection;

use super::command::{Seen, Sighting};
use super::error::{WriteError, db_err};
use crate::db::deployments;
use qbatch_core::wire::assign;

/// Records the sighting and answers the agent's slot, the deployment and its assignment.
///
/// The assignment is [`assign`]'s on the agent's robot: one that says (now or before) it has
/// no baseline controller explores in its baseline episodes; one that never said is assumed
/// to have one, as before robots said.
pub(super) async fn seen(conn: &mut AnyConnection, s: &Sighting) -> Result<Seen, WriteError> {
    let (run, agent) = (&s.key.run, &s.key.agent);
    let stored = deployments::get(&mut *conn, run)
        .await
        .map_err(db_err)?
        .ok_or(WriteError::UnknownRun)?;
    let slot = deployments::slot(&mut *conn, run, agent)
        .await
        .map_err(db_err)?;
    let has_baseline = deployments::note_seen(&mut *conn, run, agent, s.has_baseline)
        .await
        .map_err(db_err)?;
    let d = &stored.deployment;
    let assignment = s.episode.map(|k| {
        (
            k,
            assign(d, slot, k).for_robot(d, has_baseline.unwrap_or(true)),
        )
    });
    if let Some((k, a)) = &assignment {
        deployments::note_assigned(&mut *conn, run, agent, *k, a)
            .await
            .map_err(db_err)?;
    }
    Ok(Seen {
        slot,
        assignment: assignment.map(|(_, a)| a),
        stored,
    })
}
