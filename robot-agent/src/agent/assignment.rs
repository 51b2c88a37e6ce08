//! What the agent's next episode runs, decided once at its start from the local pin, the
//! run's deployment and the agent's own episode counter ([`plan`]), and the counter itself,
//! kept in the data directory so it continues after a restart ([`episodes_recorded`]).

use std::path::Path;

use qbatch_core::wire::{Purpose, Role, assign};

use super::deployment::KnownDeployment;

/// What chooses an episode's actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Runs {
    /// The newest verified version held (random actions before any).
    Newest,
    /// This version; the episode waits until it is verified.
    Version(u64),
    /// The robot's own controller.
    Baseline,
}

/// One episode's plan.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    /// What chooses the actions.
    pub runs: Runs,
    /// The episode's purpose (recorded with it).
    pub purpose: Purpose,
    /// The role it runs in (counted in the statistics).
    pub role: Role,
    /// Whether the assignment was a baseline episode this robot cannot run (it explores).
    pub baseline_unavailable: bool,
}

/// The plan of episode `episode` (the agent's counter): `--version N` runs N greedily; a
/// known deployment runs [`assign`]`(deployment, slot, episode)`, the baseline falling back to
/// exploring the newest version on a robot without one (`Assignment::for_robot`); without a
/// deployment the agent explores with the newest version it holds (the behaviour before
/// deployments).
pub fn plan(
    local_pin: Option<u64>,
    known: Option<KnownDeployment>,
    episode: u64,
    has_baseline: bool,
) -> Plan {
    let plan = |runs, purpose, role| Plan {
        runs,
        purpose,
        role,
        baseline_unavailable: false,
    };
    if let Some(v) = local_pin {
        return plan(Runs::Version(v), Purpose::Evaluate, Role::Pinned);
    }
    let Some(known) = known else {
        return plan(Runs::Newest, Purpose::Explore, Role::Explore);
    };
    let assigned = assign(&known.deployment, known.slot, episode);
    let a = assigned.for_robot(&known.deployment, has_baseline);
    let p = match (a.purpose, a.version) {
        (Purpose::Baseline, _) => plan(Runs::Baseline, a.purpose, a.role),
        (_, Some(v)) => plan(Runs::Version(v.get()), a.purpose, a.role),
        // No version published yet: explore with whatever the agent holds (random actions).
        (_, None) => plan(Runs::Newest, Purpose::Explore, a.role),
    };
    Plan {
        baseline_unavailable: a != assigned,
        ..p
    }
}

/// The episodes this agent recorded before, from its data directory: the complete lines of
/// `recorded.log` (one per episode written to the outbox). The agent's episode counter
/// starts here, so its assignments continue after a restart.
pub fn episodes_recorded(data_dir: &Path) -> std::io::Result<u64> {
    match std::fs::read(data_dir.join("recorded.log")) {
        Ok(bytes) => Ok(bytes.iter().filter(|&&b| b == b'\n').count() as u64),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use qbatch_core::wire::Version;
    use qbatch_core::wire::{Deployment, DeploymentConfig};

    fn known(slot: u32) -> KnownDeployment {
        KnownDeployment {
            slot,
            deployment: Deployment {
                revision: 0,
                champion: Some(Version::new(3)),
                challenger: Some(Version::new(5)),
                pinned: None,
                newest: Some(Version::new(6)),
                config: DeploymentConfig::default(),
            },
        }
    }

    #[test]
    fn the_plan_follows_the_assignment_of_the_agents_counter() {
        let k = known(1);
        for episode in 0..100 {
            let a = assign(&k.deployment, 1, episode);
            let p = plan(None, Some(k), episode, true);
            assert_eq!(
                (p.purpose, p.role),
                (a.purpose, a.role),
                "episode {episode}"
            );
            let want = match a.version {
                Some(v) => Runs::Version(v.get()),
                None => Runs::Baseline,
            };
            assert_eq!(p.runs, want, "episode {episode}");
        }
    }

    #[test]
    fn a_robot_without_a_baseline_explores_the_newest_version_instead() {
        let k = known(0);
        let baseline = (0..100)
            .find(|&e| assign(&k.deployment, 0, e).purpose == Purpose::Baseline)
            .expect("a baseline episode among 100");
        let p = plan(None, Some(k), baseline, false);
        assert_eq!(
            (p.runs, p.purpose, p.role, p.baseline_unavailable),
            (Runs::Version(6), Purpose::Explore, Role::Explore, true)
        );
    }

    #[test]
    fn a_local_pin_overrides_and_no_deployment_explores_the_newest() {
        let p = plan(Some(2), Some(known(0)), 7, true);
        assert_eq!(
            (p.runs, p.purpose, p.role),
            (Runs::Version(2), Purpose::Evaluate, Role::Pinned)
        );
        let p = plan(None, None, 7, true);
        assert_eq!(
            (p.runs, p.purpose, p.role),
            (Runs::Newest, Purpose::Explore, Role::Explore)
        );
    }

    #[test]
    fn the_counter_is_the_number_of_complete_lines() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(episodes_recorded(dir.path()).unwrap(), 0);
        std::fs::write(dir.path().join("recorded.log"), "a\nb\nhalf").unwrap();
        assert_eq!(episodes_recorded(dir.path()).unwrap(), 2);
    }
}
