//! One `initdb` per process: every cluster starts from a copy of its data directory.
//!
//! `initdb` costs about a second of CPU; copying its result costs a tenth of that. The copies
//! share pg_control's system identifier, which only replication between them would notice.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use anyhow::{Context, anyhow};

use crate::owner::Owner;
use crate::run::run;
use crate::watchdog::Watchdog;

/// The cluster's superuser, the user of every URL (trust authentication: no password).
pub const SUPERUSER: &str = "qbatch";

/// A data directory fresh from `initdb`, removed by its watchdog when the process ends.
struct Template {
    data: PathBuf,
    _watchdog: Watchdog,
}

/// Copies the process's template data directory (made on first use with the `initdb` of
/// `bindir`, run as `owner`) to `data`, which must not exist yet.
pub fn copy_to(data: &Path, bindir: &Path, owner: Owner) -> anyhow::Result<()> {
    static TEMPLATE: OnceLock<Result<Template, String>> = OnceLock::new();
    let template = TEMPLATE
        .get_or_init(|| init(bindir, owner).map_err(|e| format!("{e:#}")))
        .as_ref()
        .map_err(|e| anyhow!("{e}"))?;
    let mut cp = Command::new("cp");
    // -a keeps the owner (root copies for the postgres user) and the 0700 mode postgres wants.
    cp.arg("-a").arg(&template.data).arg(data);
    run(cp).context("could not copy the template data directory")
}

fn init(bindir: &Path, owner: Owner) -> anyhow::Result<Template> {
    let temp = tempfile::Builder::new()
        .prefix("qbatch-pg-template-")
        .tempdir()
        .context("could not create the template's temporary directory")?;
    let watchdog = Watchdog::spawn(temp.path())?;
    let dir = temp.keep();
    owner.give(&dir)?;
    let data = dir.join("data");
    let mut initdb = owner.command(&bindir.join("initdb"));
    initdb
        .arg("--pgdata")
        .arg(&data)
        .args(["--username", SUPERUSER, "--auth=trust"])
        .args(["--encoding=UTF8", "--locale=C"])
        // Nothing here outlives the machine: initdb need not wait for its files to reach the disk.
        .args(["--no-sync", "--no-instructions"])
        .current_dir(&dir);
    run(initdb).context("initdb failed")?;
    Ok(Template {
        data,
        _watchdog: watchdog,
    })
}
