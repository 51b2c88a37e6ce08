//! Network faults: two real `robot-agent run` processes (one on the WebSocket, one on HTTP
//! uploads) reach the real server only through [`qbatch_e2e::fault_proxy`], which resets
//! connections at random moments, cuts uploads at a random byte and forwards in 1–16 byte
//! fragments with small delays, all from the test's seed. After a fault-free drain the server
//! must hold every episode the agents wrote to their outboxes, once, with the outbox content,
//! and no open (partial) episode.
//!
//! The resume is read off the wire: the proxy records every byte, the test decodes the
//! WebSocket frames (unmasking the agent's), and for each `welcome` that names an open episode
//! with `committed_steps = c > 0` it checks that the agent's first `step` of that episode on the
//! new connection has index `c`, never an earlier one. The steps the resumes skipped are
//! counted against what restarting every interrupted episode from step 0 would have sent.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::{Duration, Instant};

use qbatch_e2e::fault_proxy::{FaultConfig, FaultProxy};
use rand::Rng;
use serde_json::Value;

use crate::support::{self, AgentProcess, Server, ServerOptions};

/// The WebSocket text messages of one direction of a recorded connection (after the HTTP
/// upgrade), or nothing if the connection was not a WebSocket.
fn ws_messages(bytes: &[u8]) -> Vec<Value> {
    let Some(end) = bytes.windows(4).position(|w| w == b"\r\n\r\n") else {
        return Vec::new();
    };
    let head = String::from_utf8_lossy(&bytes[..end]).to_ascii_lowercase();
    if !head.contains("upgrade: websocket") {
        return Vec::new();
    }
    let mut at = end + 4;
    let mut out = Vec::new();
    let mut message: Vec<u8> = Vec::new();
    while at + 2 <= bytes.len() {
        let (b0, b1) = (bytes[at], bytes[at + 1]);
        let (fin, opcode, masked) = (b0 & 0x80 != 0, b0 & 0x0f, b1 & 0x80 != 0);
        let mut len = u64::from(b1 & 0x7f);
        let mut p = at + 2;
        if len == 126 {
            let Some(b) = bytes.get(p..p + 2) else { break };
            len = u64::from(u16::from_be_bytes([b[0], b[1]]));
            p += 2;
        } else if len == 127 {
            let Some(b) = bytes.get(p..p + 8) else { break };
            len = u64::from_be_bytes(b.try_into().expect("8 bytes"));
            p += 8;
        }
        let mask = if masked {
            let Some(m) = bytes.get(p..p + 4) else { break };
            p += 4;
            Some([m[0], m[1], m[2], m[3]])
        } else {
            None
        };
        let Some(payload) = bytes.get(p..p + len as usize) else {
            break; // The connection was cut inside this frame.
        };
        let payload: Vec<u8> = match mask {
            Some(m) => payload
                .iter()
                .enumerate()
                .map(|(i, b)| b ^ m[i % 4])
                .collect(),
            None => payload.to_vec(),
        };
        at = p + len as usize;
        if opcode == 0x1 || opcode == 0x0 {
            message.extend_from_slice(&payload);
            if fin {
                if let Ok(v) = serde_json::from_slice(&message) {
                    out.push(v);
                }
                message.clear();
            }
        }
    }
    out
}

/// What the recorded WebSocket connections show about resuming.
#[derive(Debug, Default)]
struct Resumes {
    ws_connections: usize,
    welcomes: usize,
    /// Welcomes' open episodes with committed steps > 0 whose steps were then sent.
    resumed: usize,
    /// Of those, how many started from the committed step (the rest started earlier).
    from_committed: usize,
    /// Steps the resumes did not send again.
    skipped: u64,
    /// Step messages sent over all WebSocket connections.
    steps_sent: u64,
    started_too_early: Vec<String>,
}

fn resumes(records: &[(Vec<u8>, Vec<u8>)]) -> Resumes {
    let mut r = Resumes::default();
    for (up, down) in records {
        let from_agent = ws_messages(up);
        let from_server = ws_messages(down);
        if from_agent.is_empty() && from_server.is_empty() {
            continue;
        }
        r.ws_connections += 1;
        let mut first_step: HashMap<String, u64> = HashMap::new();
        for m in &from_agent {
            if m["type"] == "step" {
                r.steps_sent += 1;
                let id = m["episode"].as_str().unwrap_or_default().to_string();
                let index = m["index"].as_u64().unwrap_or(u64::MAX);
                let e = first_step.entry(id).or_insert(index);
                *e = (*e).min(index);
            }
        }
        for w in from_server.iter().filter(|m| m["type"] == "welcome") {
            r.welcomes += 1;
            for open in w["open_episodes"].as_array().into_iter().flatten() {
                let committed = open["committed_steps"].as_u64().unwrap_or(0);
                let id = open["episode"].as_str().unwrap_or_default();
                if committed == 0 {
                    continue;
                }
                let Some(&first) = first_step.get(id) else {
                    continue;
                };
                r.resumed += 1;
                if first == committed {
                    r.from_committed += 1;
                    r.skipped += committed;
                } else if first < committed {
                    r.started_too_early
                        .push(format!("{id}: committed {committed}, resent from {first}"));
                }
            }
        }
    }
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agents_behind_a_faulty_network_lose_nothing_and_resume_from_the_committed_step() {
    let seed = support::seed("network faults");
    let mut rng = support::rng(seed);
    // The writer holds each group 20 ms before committing it, as a slower store would: the
    // server acknowledges within about 2 ms otherwise, so a reset would rarely find steps of
    // an episode still uncommitted, and the resume from the committed step would go untested.
    let server = Server::start(ServerOptions {
        failpoint: Some("writer-stall-ms=20".into()),
        ..ServerOptions::default()
    });
    let api = server.api();
    let (run, token) = api.quiet_run().await;
    let mut config = FaultConfig::new(rng.random());
    // Every connection is reset after its random time (or cut earlier), so the WebSocket
    // agent reconnects many times while it streams: an unhindered connection streams 300
    // episodes (about 21,000 steps) in well under a second.
    config.reset_probability = 1.0;
    config.reset_after_ms = 20..400;
    config.cut_probability = 0.5;
    config.cut_after_bytes = 1..80_000;
    config.fragment_probability = 0.6;
    config.record = true;
    let proxy = FaultProxy::start(server.addr, config)
        .await
        .expect("the fault proxy starts");
    let tmp = tempfile::tempdir().expect("a temporary directory");
    // The WebSocket agent records more episodes: each reconnect is a chance of a resume.
    let plan = [("net-ws", "ws", 600usize), ("net-http", "http", 300)];
    let mut agents: Vec<AgentProcess> = plan
        .iter()
        .map(|(name, transport, episodes)| {
            let agent_seed = rng.random::<u32>().to_string();
            let episodes = episodes.to_string();
            AgentProcess::new(
                tmp.path(),
                name,
                &proxy.base(),
                &run,
                &token,
                &[
                    "--transport",
                    transport,
                    "--episodes",
                    &episodes,
                    "--episodes-per-version",
                    "0",
                    "--drain-timeout",
                    "120",
                    "--seed",
                    &agent_seed,
                ],
            )
        })
        .collect();
    for a in &mut agents {
        a.start(&[]);
    }
    let mut seen: BTreeMap<String, Vec<u8>> = BTreeMap::new();
    let faulty_for = Duration::from_secs(25);
    let started = Instant::now();
    let mut exits: Vec<Option<bool>> = vec![None; agents.len()];
    while exits.iter().any(Option::is_none) {
        if started.elapsed() >= faulty_for {
            proxy.set_faults(false);
        }
        assert!(
            started.elapsed() < Duration::from_secs(150),
            "the agents did not finish within 150 s; logs:\n{}",
            agents.iter().map(AgentProcess::logs).collect::<String>()
        );
        for (a, exit) in agents.iter_mut().zip(exits.iter_mut()) {
            if exit.is_none() {
                for (id, bytes) in a.outbox_files().0 {
                    seen.entry(id).or_insert(bytes);
                }
                *exit = a.wait_exit(Duration::ZERO);
            }
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let faults = proxy.counts();
    for (a, exit) in agents.iter().zip(&exits) {
        assert_eq!(*exit, Some(true), "an agent failed; logs:\n{}", a.logs());
        assert!(a.outbox_files().0.is_empty(), "an outbox is not empty");
    }

    let mut written = BTreeSet::new();
    for (a, (name, _, episodes)) in agents.iter().zip(&plan) {
        let recorded = a.recorded_ids();
        assert_eq!(recorded.len(), *episodes, "{name} records its episodes");
        written.extend(recorded);
    }
    let support::Reconciliation {
        stored,
        duplicated,
        lost,
        unknown,
        mismatches,
    } = api.reconcile(&run, &written, &seen).await;
    let rows = support::rows(&server.db).await;
    let r = resumes(&proxy.records());
    let ws_stats = agents[0].read_stats();
    println!(
        "network faults: {} connections, {} resets, {} uploads cut, {} fragmented connections ({} fragments), \
         {} KiB up, {} KiB down; {} episodes written, {} stored, lost {}, duplicated {}, unknown {}, \
         content mismatches {} of {} compared, open episodes {}; WebSocket: {} connections, {} sessions (agent), \
         {} welcomes, {} resumes of a partly committed episode, {} from the committed step, {} steps sent, \
         {} steps not resent thanks to the resumes ({} would have been sent restarting from step 0)",
        faults.connections,
        faults.resets,
        faults.cuts,
        faults.fragmented_connections,
        faults.fragments,
        faults.bytes_up / 1024,
        faults.bytes_down / 1024,
        written.len(),
        stored.len(),
        lost.len(),
        duplicated,
        unknown.len(),
        mismatches.len(),
        seen.len(),
        rows.open_episodes,
        r.ws_connections,
        ws_stats["ws_sessions"],
        r.welcomes,
        r.resumed,
        r.from_committed,
        r.steps_sent,
        r.skipped,
        r.steps_sent + r.skipped,
    );
    assert!(lost.is_empty(), "episodes lost: {lost:?}");
    assert_eq!(duplicated, 0, "an episode is stored twice");
    assert!(
        unknown.is_empty(),
        "stored episodes no agent wrote: {unknown:?}"
    );
    assert!(
        mismatches.is_empty(),
        "stored content differs: {mismatches:?}"
    );
    assert_eq!(rows.open_episodes, 0, "a partial (open) episode is left");
    assert_eq!(rows.open_steps, 0, "partial steps are left");
    assert!(
        faults.resets > 0 && faults.cuts > 0 && faults.fragments > 0,
        "{faults:?}"
    );
    assert!(
        r.started_too_early.is_empty(),
        "a reconnecting agent resent committed steps: {:?}",
        r.started_too_early
    );
    assert!(
        r.from_committed > 0 && r.skipped > 0,
        "no reconnect resumed a partly committed episode: {r:?}"
    );
    assert_eq!(support::integrity_check(&server.db).await, "ok");
}
