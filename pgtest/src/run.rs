//! Running the cluster's binaries to their end.

use std::process::{Command, Stdio};

use anyhow::{Context, bail};

/// Runs `command` to its end; an error carries its status and what it printed on stderr.
pub fn run(mut command: Command) -> anyhow::Result<()> {
    let output = command
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("could not run {}", command.get_program().display()))?;
    if !output.status.success() {
        bail!(
            "{} exited with {}: {}",
            command.get_program().display(),
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        );
    }
    Ok(())
}
