//! Target `ws_stream`: one WebSocket connection's text frames (one per input line), decoded
//! as `AgentMessage`, checked as a session checks them (`hello` first, strictly increasing
//! `seq`, `server::validation::check_step` and `check_state`), and assembled into episodes by the
//! writer's rules (`begin` opens, a step is appended at the committed count, resent if equal,
//! refused if different or leaving a gap; `end` builds the episode with
//! `server::validation::validate`, the one check of a whole episode), with the session's ledger: an `end`
//! is refused while a step of its episode was refused on the connection since its last
//! `begin` (frames that do not decode are skipped here, where the session also counts them as
//! refused steps). An in-memory store stands in for the database.
//!
//! Properties:
//! - A decoded message with finite numbers re-encodes to JSON that decodes to the same message.
//! - Nothing is accepted before `hello`; accepted sequence numbers strictly increase; an
//!   accepted step has an index under the step limit, a state of the task's size, an action
//!   in the action set and finite numbers.
//! - A stored episode is exactly its accepted steps in index order and its final state, has
//!   finite numbers and the task's shape, and has the digest the HTTP upload of the same
//!   content gets (so the same episode sent either way is recognised as the same).

use std::collections::{HashMap, HashSet};

use qbatch_core::TaskSpec;
use qbatch_core::spec::limits::MAX_EPISODE_STEPS;
use qbatch_core::wire::{AgentMessage, AgentName, EpisodeUpload, Purpose, Version, WS_PROTOCOL};
use server::domain::NewEpisode;
use server::validation;
use uuid::Uuid;

use crate::{Verdict, all_finite, episode_specs};

/// Most frames read from one input, as a session reads a bounded number before acknowledging.
const MAX_FRAMES: usize = 4096;

/// One committed step: state, action, cost.
type Step = (Vec<f32>, u32, f32);

/// An episode begun and not yet ended.
struct Open {
    policy_version: Option<Version>,
    purpose: Purpose,
    steps: Vec<Step>,
}

/// One connection against one task: the session's checks and the writer's store.
struct Connection<'a> {
    spec: &'a TaskSpec,
    agent: Option<AgentName>,
    last_seq: u64,
    open: HashMap<Uuid, Open>,
    stored: HashMap<Uuid, NewEpisode>,
    /// Episodes with a refused step since their last `begin` (the session's ledgers).
    refused: HashSet<Uuid>,
    accepted: usize,
}

/// Runs one input's frames through decoding and episode assembly and asserts its properties.
pub fn ws_stream(data: &[u8]) -> Verdict {
    let messages: Vec<AgentMessage> = data
        .split(|&b| b == b'\n')
        .take(MAX_FRAMES)
        .filter_map(|frame| std::str::from_utf8(frame).ok())
        .filter_map(|text| serde_json::from_str::<AgentMessage>(text).ok())
        .collect();
    for msg in &messages {
        check_round_trip(msg);
    }
    let mut accepted = false;
    for spec in episode_specs() {
        let mut conn = Connection::new(&spec);
        for msg in &messages {
            conn.receive(msg.clone());
        }
        conn.check_stored();
        accepted |= conn.accepted > 0;
    }
    if accepted {
        Verdict::Accepted
    } else {
        Verdict::Refused
    }
}

fn check_round_trip(msg: &AgentMessage) {
    let finite = match msg {
        AgentMessage::Hello { .. } | AgentMessage::Begin { .. } | AgentMessage::Abandon { .. } => {
            true
        }
        AgentMessage::Step { state, cost, .. } => all_finite(state) && cost.is_finite(),
        AgentMessage::End {
            final_state, trace, ..
        } => {
            all_finite(final_state)
                && trace
                    .as_ref()
                    .is_none_or(|rows| rows.iter().all(all_finite))
        }
    };
    if finite {
        let text = serde_json::to_string(msg).expect("a message encodes");
        let back: AgentMessage = serde_json::from_str(&text).expect("a re-encoded message decodes");
        assert_eq!(&back, msg, "the re-encoded message differs: {text}");
    }
}

impl<'a> Connection<'a> {
    fn new(spec: &'a TaskSpec) -> Self {
        Self {
            spec,
            agent: None,
            last_seq: 0,
            open: HashMap::new(),
            stored: HashMap::new(),
            refused: HashSet::new(),
            accepted: 0,
        }
    }

    /// The session's checks, in the order the session makes them, then the store.
    fn receive(&mut self, msg: AgentMessage) {
        let seq = match &msg {
            AgentMessage::Hello {
                protocol, agent, ..
            } => {
                if self.agent.is_none()
                    && *protocol == WS_PROTOCOL
                    && validation::valid_agent_name(agent.as_str())
                {
                    let name = agent.as_str();
                    assert!(!name.is_empty() && name.chars().count() <= 64);
                    self.agent = Some(agent.clone());
                    self.accepted += 1;
                }
                return;
            }
            _ if self.agent.is_none() => return,
            AgentMessage::Begin { seq, .. } | AgentMessage::Abandon { seq, .. } => *seq,
            AgentMessage::Step {
                seq,
                episode,
                index,
                state,
                action,
                cost,
            } => {
                if validation::check_step(self.spec, *index, state, *action, *cost).is_err() {
                    self.refused.insert(*episode);
                    return;
                }
                assert!((*index as usize) < MAX_EPISODE_STEPS);
                assert_eq!(state.len(), self.spec.state_dim());
                assert!(
                    all_finite(state) && cost.is_finite(),
                    "a non-finite step passed"
                );
                assert!((*action as usize) < self.spec.actions.len());
                *seq
            }
            AgentMessage::End {
                seq, final_state, ..
            } => {
                if validation::check_state(self.spec, final_state, "final_state").is_err() {
                    return;
                }
                assert!(all_finite(final_state) && final_state.len() == self.spec.state_dim());
                *seq
            }
        };
        if seq <= self.last_seq {
            if let AgentMessage::Step { episode, .. } = msg {
                self.refused.insert(episode);
            }
            return;
        }
        assert!(seq > self.last_seq);
        self.last_seq = seq;
        match &msg {
            AgentMessage::Begin { episode, .. } => {
                self.refused.remove(episode);
            }
            AgentMessage::End { episode, .. } if self.refused.contains(episode) => return,
            _ => {}
        }
        let step_of = match &msg {
            AgentMessage::Step { episode, .. } => Some(*episode),
            _ => None,
        };
        if self.store(msg) {
            self.accepted += 1;
        } else if let Some(episode) = step_of {
            self.refused.insert(episode);
        }
    }

    /// The writer's rules for `begin`, `step` and `end`; whether the message was committed.
    fn store(&mut self, msg: AgentMessage) -> bool {
        match msg {
            AgentMessage::Hello { .. } => false,
            AgentMessage::Abandon { episode, .. } => {
                self.open.remove(&episode);
                true
            }
            AgentMessage::Begin {
                episode,
                policy_version,
                purpose,
                ..
            } => {
                if self.stored.contains_key(&episode) {
                    return true;
                }
                match self.open.get(&episode) {
                    Some(open) => open.policy_version == policy_version && open.purpose == purpose,
                    None => {
                        let steps = Vec::new();
                        let open = Open {
                            policy_version,
                            purpose,
                            steps,
                        };
                        self.open.insert(episode, open);
                        true
                    }
                }
            }
            AgentMessage::Step {
                episode,
                index,
                state,
                action,
                cost,
                ..
            } => {
                if self.stored.contains_key(&episode) {
                    return true;
                }
                let Some(open) = self.open.get_mut(&episode) else {
                    return false;
                };
                let index = index as usize;
                match index.cmp(&open.steps.len()) {
                    std::cmp::Ordering::Less => {
                        let (s, a, c) = &open.steps[index];
                        *s == state && *a == action && c.to_bits() == cost.to_bits()
                    }
                    std::cmp::Ordering::Greater => false,
                    std::cmp::Ordering::Equal => {
                        open.steps.push((state, action, cost));
                        true
                    }
                }
            }
            AgentMessage::End {
                episode,
                final_state,
                terminal,
                success,
                trace,
                ..
            } => {
                if self.stored.contains_key(&episode) {
                    return true;
                }
                let Some(open) = self.open.get(&episode) else {
                    return false;
                };
                let Some(new) = self.assemble(episode, open, final_state, terminal, success, trace)
                else {
                    return false;
                };
                let open = self.open.remove(&episode).expect("the episode is open");
                self.check_assembled(&new, &open);
                self.stored.insert(episode, new);
                true
            }
        }
    }

    /// What the writer does at `end`: flatten the committed steps, validate, digest.
    fn assemble(
        &self,
        episode: Uuid,
        open: &Open,
        final_state: Vec<f32>,
        terminal: bool,
        success: Option<bool>,
        trace: Option<Vec<Vec<f32>>>,
    ) -> Option<NewEpisode> {
        let mut states = Vec::with_capacity((open.steps.len() + 1) * self.spec.state_dim());
        let mut actions = Vec::with_capacity(open.steps.len());
        let mut costs = Vec::with_capacity(open.steps.len());
        for (state, action, cost) in &open.steps {
            states.extend(state);
            actions.push(*action);
            costs.push(*cost);
        }
        states.extend(final_state);
        let draft = validation::Draft {
            id: episode.into(),
            states: validation::States::Flat(states),
            actions,
            costs,
            terminal,
            policy_version: open.policy_version,
            success,
            trace,
            purpose: open.purpose,
        };
        validation::validate(self.spec, draft, "").ok()
    }

    /// A stored episode is its committed steps, and has the HTTP upload's digest.
    fn check_assembled(&self, new: &NewEpisode, open: &Open) {
        let e = &new.episode;
        let dim = self.spec.state_dim();
        assert_eq!(e.len(), open.steps.len());
        assert!(all_finite(e.states()) && all_finite(e.costs()));
        assert_eq!(e.states().len(), (e.len() + 1) * dim);
        for (j, (state, action, cost)) in open.steps.iter().enumerate() {
            assert_eq!(e.state(j), state.as_slice(), "state {j} changed");
            assert_eq!(e.actions()[j], *action);
            assert_eq!(e.costs()[j].to_bits(), cost.to_bits());
        }
        let upload = EpisodeUpload {
            id: new.id.as_str().parse().expect("the id is a UUID"),
            states: (0..=e.len()).map(|j| e.state(j)).collect(),
            actions: e.actions().to_vec(),
            costs: e.costs().to_vec(),
            terminal: e.terminal(),
            policy_version: new.policy_version,
            success: new.success,
            trace: new.trace.clone(),
            purpose: new.purpose,
        };
        let http = validation::validate_upload(self.spec, upload, "")
            .expect("a streamed episode is also a valid upload");
        assert_eq!(http.digest, new.digest, "the two paths digest differently");
    }

    /// Everything stored has the task's shape.
    fn check_stored(&self) {
        let n = self.spec.actions.len() as u32;
        for new in self.stored.values() {
            assert_eq!(new.episode.state_dim(), self.spec.state_dim());
            assert!(new.episode.actions().iter().all(|&a| a < n));
        }
    }
}
