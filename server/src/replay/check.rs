//! The hash check: a replay under the run's own spec must publish, iteration by iteration, the
//! versions the run stored, bit for bit (their content hashes).

use std::io::Write;

use anyhow::bail;

use super::phases::{PhaseReplay, ReplayPlan, replay};
use super::record::TrainingRecord;

/// How a replayed phase compares with its stored iteration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// It published the stored version's content hash, or diverged as the stored one did.
    Matches,
    /// It did not.
    Differs {
        /// The version it should have published (or did publish where the stored one diverged).
        version: u64,
        /// The stored hash; `None` when the stored iteration diverged.
        stored: Option<String>,
        /// The replayed hash; `None` when the replay diverged.
        replayed: Option<String>,
    },
}

/// Compares a replayed phase with what its iteration stored.
pub fn verdict(record: &TrainingRecord, phase: &PhaseReplay) -> anyhow::Result<Verdict> {
    let Some(stored) = record
        .iterations
        .iter()
        .find(|i| i.entry.iteration == phase.iteration)
    else {
        bail!("iteration {} is not recorded", phase.iteration);
    };
    let replayed = phase.published.as_ref().map(|d| d.content_hash.clone());
    let stored_hash = match (stored.entry.diverged, stored.entry.policy_version) {
        (true, _) => None,
        (false, Some(v)) => Some(record.version(v)?.content_hash.clone()),
        (false, None) => bail!("iteration {} published no version", phase.iteration),
    };
    if replayed == stored_hash {
        return Ok(Verdict::Matches);
    }
    let version = match (&phase.published, stored.entry.policy_version) {
        (Some(doc), _) => doc.version,
        (None, Some(v)) => v.get(),
        (None, None) => 0,
    };
    Ok(Verdict::Differs {
        version,
        stored: stored_hash,
        replayed,
    })
}

/// Replays the run under its own spec, one line per phase on `out`, then a summary; fails on
/// the first version that does not match, naming it and the first episode it read that no
/// longer has its stored digest, or else the episodes new to its phase (the previous phase
/// matched, so what changed is among them).
pub fn verify(
    record: &TrainingRecord,
    fallback_threads: usize,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let plan = ReplayPlan {
        spec: record.spec.clone(),
        fallback_threads,
    };
    let (mut matched, mut unrecorded) = (0, Vec::new());
    let mut first_mismatch = None;
    replay(record, &plan, |phase| {
        let verdict = verdict(record, phase)?;
        if !phase.kernel_recorded {
            unrecorded.push(phase.iteration);
        }
        let outcome = match (&verdict, &phase.published) {
            (Verdict::Matches, Some(doc)) => {
                format!("version {} matches ({})", doc.version, doc.content_hash)
            }
            (Verdict::Matches, None) => "diverged, as stored".to_string(),
            (Verdict::Differs { version, .. }, _) => format!("version {version} DIFFERS"),
        };
        writeln!(
            out,
            "iteration {}: {}: {outcome}",
            phase.iteration,
            describe(phase)
        )?;
        match verdict {
            Verdict::Matches => {
                matched += 1;
                Ok(true)
            }
            differs => {
                first_mismatch = Some((phase.clone(), differs));
                Ok(false)
            }
        }
    })?;
    if !unrecorded.is_empty() {
        writeln!(
            out,
            "iterations {} recorded no kernel; they ran on this machine's ({fallback_threads} threads, the CPU's best instruction set)",
            list(&unrecorded)
        )?;
    }
    let Some((
        phase,
        Verdict::Differs {
            version,
            stored,
            replayed,
        },
    )) = first_mismatch
    else {
        writeln!(
            out,
            "every iteration matches: {matched} of {} replayed",
            record.iterations.len()
        )?;
        return Ok(());
    };
    let hash = |h: Option<String>| h.unwrap_or_else(|| "none (diverged)".into());
    let read = &phase.new_episodes;
    let cause = match record.changed.iter().find(|&&i| i < phase.upto) {
        Some(i) => format!("stored episode {i}, which it read, changed since it was stored"),
        None => format!(
            "the episodes new to its phase are {}..{}",
            read.start, read.end
        ),
    };
    let message = format!(
        "version {version} (iteration {}) does not match: stored {}, replayed {}; {cause}",
        phase.iteration,
        hash(stored),
        hash(replayed),
    );
    writeln!(out, "{matched} iterations match, then {message}")?;
    bail!(message)
}

/// A phase's episodes and kernel, as its line shows them.
pub fn describe(phase: &PhaseReplay) -> String {
    let k = phase.kernel;
    let threads = if k.threads == 1 { "thread" } else { "threads" };
    let recorded = if phase.kernel_recorded {
        ""
    } else {
        " (not recorded: this machine's)"
    };
    format!(
        "episodes 0..{} ({} new) on {} {threads}, {}{recorded}",
        phase.upto,
        phase.new_episodes.end - phase.new_episodes.start,
        k.threads,
        k.isa.name()
    )
}

fn list(iterations: &[u64]) -> String {
    let names: Vec<String> = iterations.iter().map(u64::to_string).collect();
    names.join(", ")
}
