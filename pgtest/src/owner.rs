//! Which user runs a cluster: initdb and postgres refuse to run as root, so a root process
//! (this machine, CI) runs them as the `postgres` system user; anyone else runs them directly.

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::Command;

use anyhow::{Context, anyhow};
use nix::unistd::{Gid, Uid, User, chown};

/// The user that owns a cluster's directory and runs its server binaries.
#[derive(Debug, Clone, Copy)]
pub enum Owner {
    /// This process's own user (not root).
    Current,
    /// Another user, switched to in each child before it executes.
    Other { uid: Uid, gid: Gid },
}

impl Owner {
    /// This process's user, or the `postgres` system user when this process is root.
    pub fn detect() -> anyhow::Result<Owner> {
        if !Uid::effective().is_root() {
            return Ok(Owner::Current);
        }
        let user = User::from_name("postgres")
            .context("could not look up the `postgres` user")?
            .ok_or_else(|| {
                anyhow!(
                    "running as root, and there is no `postgres` system user to run PostgreSQL \
                     as (initdb refuses root); install Debian's `postgresql` package \
                     (scripts/setup-postgres does)"
                )
            })?;
        Ok(Owner::Other {
            uid: user.uid,
            gid: user.gid,
        })
    }

    /// A command that runs `program` as this owner (the child drops root's groups, uid and gid
    /// before it executes).
    pub fn command(&self, program: &Path) -> Command {
        let mut command = Command::new(program);
        if let Owner::Other { uid, gid } = *self {
            command.uid(uid.as_raw()).gid(gid.as_raw());
        }
        command
    }

    /// Hands `path` to this owner.
    pub fn give(&self, path: &Path) -> anyhow::Result<()> {
        if let Owner::Other { uid, gid } = *self {
            chown(path, Some(uid), Some(gid))
                .with_context(|| format!("could not hand {} to uid {uid}", path.display()))?;
        }
        Ok(())
    }
}
