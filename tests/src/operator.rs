//! The operator's command line, `qbatch-server runs ...`, run as a process.

use std::process::Output;
use std::time::Duration;

use crate::binaries;

/// `qbatch-server runs ARGS` against `server` with `admin_token` in `QBATCH_ADMIN_TOKEN` (and
/// nothing else from this environment that changes its output), ended after 60 s.
pub async fn operator(server: &str, admin_token: Option<&str>, args: &[&str]) -> Output {
    let mut cmd = tokio::process::Command::new(binaries().join("qbatch-server"));
    cmd.arg("runs")
        .args(args)
        .env("QBATCH_SERVER", server)
        .env_remove("QBATCH_ADMIN_TOKEN")
        .env_remove("QBATCH_CA_CERT")
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .kill_on_drop(true);
    if let Some(token) = admin_token {
        cmd.env("QBATCH_ADMIN_TOKEN", token);
    }
    tokio::time::timeout(Duration::from_secs(60), cmd.output())
        .await
        .unwrap_or_else(|_| panic!("runs {args:?} did not exit within 60 s"))
        .expect("qbatch-server can be started")
}
