//! Agent crash: one real `robot-agent run` with a persistent outbox is SIGKILLed 10 times at
//! random moments (after a random delay, or right after an episode reached its outbox, or
//! while episodes wait to be uploaded), restarted on the same outbox each time, and finally
//! left to drain and stopped. The server must then hold every episode the agent ever wrote to
//! its outbox, exactly once, with the content of its outbox file, and no partial episode.
//!
//! "Written to the outbox" is what the agent itself records: `recorded.log` (appended after the
//! outbox file is durable) together with every complete outbox file the test saw (a kill can
//! land between the two). The test copies outbox files as they appear and after each kill, so
//! the content of most episodes is compared with what the server stores.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use rand::Rng;

use crate::support::{self, AgentProcess, Server, ServerOptions};

const KILLS: usize = 10;

/// How a kill is aimed.
#[derive(Clone, Copy, Debug)]
enum Aim {
    /// After a random delay (mid-episode or mid-upload, wherever it lands).
    Delay(Duration),
    /// Within a millisecond or two after the `n`-th new line of `recorded.log`.
    AfterRecorded(usize),
    /// As soon as at least `n` episodes wait in the outbox (mid-upload).
    Pending(usize),
}

/// Copies every complete outbox file not seen yet; returns how many half-written files exist.
fn snapshot(agent: &AgentProcess, seen: &mut BTreeMap<String, Vec<u8>>) -> usize {
    let (files, partial) = agent.outbox_files();
    for (id, bytes) in files {
        seen.entry(id).or_insert(bytes);
    }
    partial
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_killed_ten_times_loses_and_duplicates_no_outbox_episode() {
    let seed = support::seed("agent crash");
    let mut rng = support::rng(seed);
    let server = Server::start(ServerOptions::default());
    let api = server.api();
    let (run, token) = api.quiet_run().await;
    let tmp = tempfile::tempdir().expect("a temporary directory");
    let agent_seed = rng.random::<u32>().to_string();
    let mut agent = AgentProcess::new(
        tmp.path(),
        "crash-agent",
        &server.base(),
        &run,
        &token,
        &["--episodes-per-version", "0", "--seed", &agent_seed],
    );
    let mut seen: BTreeMap<String, Vec<u8>> = BTreeMap::new();
    let mut partial_at_kill = 0;
    let mut aims = Vec::new();
    for k in 0..KILLS {
        let aim = match rng.random_range(0..3) {
            0 => Aim::Delay(Duration::from_millis(rng.random_range(50..2500))),
            1 => Aim::AfterRecorded(rng.random_range(1..40)),
            _ => Aim::Pending(rng.random_range(1..6)),
        };
        aims.push(aim);
        let recorded_before = agent.recorded_ids().len();
        agent.start(&[]);
        let started = Instant::now();
        // Every aim gives up after 8 s (then the kill lands wherever the agent is).
        let limit = Duration::from_secs(8);
        loop {
            snapshot(&agent, &mut seen);
            let done = match aim {
                Aim::Delay(d) => started.elapsed() >= d,
                Aim::AfterRecorded(n) => agent.recorded_ids().len() >= recorded_before + n,
                Aim::Pending(n) => agent.outbox_files().0.len() >= n,
            };
            if done || started.elapsed() >= limit {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        agent.sigkill();
        partial_at_kill += snapshot(&agent, &mut seen);
        println!(
            "agent crash: kill {} ({aim:?}) after {} ms; {} episodes recorded so far",
            k + 1,
            started.elapsed().as_millis(),
            agent.recorded_ids().len()
        );
    }

    // Drain: record nothing more, send the backlog, exit.
    agent.start(&["--episodes", "0", "--drain-timeout", "60"]);
    let exited = agent.wait_exit(Duration::from_secs(90));
    assert_eq!(
        exited,
        Some(true),
        "the draining agent did not exit cleanly; logs:\n{}",
        agent.logs()
    );
    let (left, _) = agent.outbox_files();
    assert!(
        left.is_empty(),
        "{} episodes still in the outbox after the drain",
        left.len()
    );

    // Everything the agent wrote to its outbox, by its own record.
    let recorded = agent.recorded_ids();
    let mut written: BTreeSet<String> = recorded.iter().cloned().collect();
    assert_eq!(
        written.len(),
        recorded.len(),
        "recorded.log names an episode twice"
    );
    written.extend(seen.keys().cloned());
    let support::Reconciliation {
        stored,
        duplicated,
        lost,
        unknown,
        mismatches,
    } = api.reconcile(&run, &written, &seen).await;
    let rows = support::rows(&server.db).await;
    println!(
        "agent crash: {KILLS} kills ({} by delay, {} right after an outbox write, {} with episodes pending), \
         {} episodes written to the outbox ({} in recorded.log, {} outbox files copied, {} half-written files at kills), \
         {} stored; lost {}, duplicated {}, unknown {}, content mismatches {} of {} compared, open episodes left {}",
        aims.iter().filter(|a| matches!(a, Aim::Delay(_))).count(),
        aims.iter()
            .filter(|a| matches!(a, Aim::AfterRecorded(_)))
            .count(),
        aims.iter().filter(|a| matches!(a, Aim::Pending(_))).count(),
        written.len(),
        recorded.len(),
        seen.len(),
        partial_at_kill,
        stored.len(),
        lost.len(),
        duplicated,
        unknown.len(),
        mismatches.len(),
        seen.len(),
        rows.open_episodes,
    );
    assert!(
        written.len() >= 20,
        "too few episodes to mean anything: {}",
        written.len()
    );
    assert!(
        lost.is_empty(),
        "episodes written to the outbox but not stored: {lost:?}"
    );
    assert_eq!(duplicated, 0, "an episode is stored twice");
    assert!(
        unknown.is_empty(),
        "stored episodes the agent never wrote to its outbox: {unknown:?}"
    );
    assert!(
        mismatches.is_empty(),
        "stored content differs: {mismatches:?}"
    );
    assert_eq!(rows.open_episodes, 0, "a partial (open) episode is left");
    assert_eq!(rows.open_steps, 0, "partial steps are left");
    assert_eq!(rows.episodes as usize, stored.len());
    assert_eq!(support::integrity_check(&server.db).await, "ok");
}
