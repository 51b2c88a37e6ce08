//! The process that stops a cluster and removes its directory, however its owner ends.
//!
//! A `Drop` does not run when a test process is killed, nor for a `static`; a watchdog does not
//! need it. It is a small shell process in its own process group (so a Ctrl-C to the tests does
//! not reach it) whose standard input is a pipe that only this process holds: when the pipe
//! closes, because [`Watchdog`] is dropped or because this process ended in any way (a normal
//! exit, a panic, SIGKILL), it stops the cluster as `pg_ctl stop -m immediate` does (SIGQUIT to
//! the postmaster, then waiting for its lock file to go) and removes the directory.

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};

use anyhow::Context;

/// Run by `sh -c` with the cluster's directory as `$1`. The postmaster's pid is checked against
/// `/proc/PID/comm` so that a stale lock file never gets another process signalled.
const SCRIPT: &str = r#"
cat >/dev/null
dir=$1
lock="$dir/data/postmaster.pid"
pid=$(head -n 1 "$lock" 2>/dev/null)
if [ -n "$pid" ] && [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = postgres ]; then
    kill -QUIT "$pid" 2>/dev/null
    i=0
    while [ -e "$lock" ] && [ "$i" -lt 500 ]; do
        sleep 0.02
        i=$((i + 1))
    done
fi
rm -rf "$dir"
"#;

/// The watchdog of one cluster directory; dropping it stops the cluster and removes the
/// directory before `drop` returns.
#[derive(Debug)]
pub struct Watchdog {
    child: Child,
}

impl Watchdog {
    /// Starts the watchdog of `dir`, which then owns its removal.
    pub fn spawn(dir: &Path) -> anyhow::Result<Watchdog> {
        let child = Command::new("/bin/sh")
            .arg("-c")
            .arg(SCRIPT)
            .arg("qbatch-pgtest-watchdog")
            .arg(dir)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .process_group(0)
            .spawn()
            .context("could not start the cluster's watchdog (/bin/sh)")?;
        Ok(Watchdog { child })
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let _ = self.child.wait();
    }
}
