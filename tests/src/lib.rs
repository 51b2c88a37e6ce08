//! Helpers for the end-to-end tests in `tests/`: locating and building the real binaries,
//! child processes that are killed when dropped, free loopback ports, and waiting for a
//! server to answer `/readyz`; the one restartable harness every test starts from
//! ([`server::Server`], [`api::Api`], [`agent::AgentProcess`]); [`fault_proxy`], a TCP proxy
//! that injects network faults; [`tls`], throwaway certificates.

pub mod agent;
pub mod api;
pub mod fault_proxy;
pub mod operator;
pub mod server;
pub mod tls;

pub use agent::AgentProcess;
pub use api::{Answer, Api, Reconciliation, same_content};
pub use operator::operator;
pub use server::{ADMIN, Server, ServerOptions};
pub use tls::TestPki;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, OnceLock};
use std::thread::sleep;
use std::time::{Duration, Instant};

/// The repository's root directory.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the e2e package lives one level below the workspace root")
        .to_path_buf()
}

/// The profile directory the running test binary was built into (`<target>/debug` or
/// `<target>/release`): test binaries sit in its `deps/` folder.
pub fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test binary knows its own path");
    exe.parent()
        .and_then(Path::parent)
        .expect("the test binary is in <profile>/deps")
        .to_path_buf()
}

/// The directory holding the workspace binaries the end-to-end tests run (`qbatch-server`,
/// `robot-agent`, `qbatch-demo`).
///
/// `scripts/test` names it in `QBATCH_E2E_BIN_DIR`: its build step built these binaries together
/// with the test binaries, in one build, so no test builds anything. Without the variable (say
/// `cargo test -p qbatch-e2e`) they are built here, once per test process, into the test's own
/// target directory and profile, always as the same package set: a different set would unify
/// the dependencies' features differently and rebuild them (a no-op when they are up to date).
pub fn binaries() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| match std::env::var_os(BIN_DIR_VAR) {
        Some(dir) => {
            let dir = PathBuf::from(dir);
            for (_, bin) in BINARIES {
                assert!(
                    dir.join(bin).is_file(),
                    "{BIN_DIR_VAR} is {} but holds no {bin}: build the workspace's tests first",
                    dir.display()
                );
            }
            dir
        }
        None => build_binaries(),
    })
}

/// The variable naming a directory of prebuilt binaries (see [`binaries`]).
const BIN_DIR_VAR: &str = "QBATCH_E2E_BIN_DIR";

/// The binaries [`binaries`] provides, each with the package it comes from.
const BINARIES: [(&str, &str); 3] = [
    ("server", "qbatch-server"),
    ("robot-agent", "robot-agent"),
    ("qbatch-demo", "qbatch-demo"),
];

fn build_binaries() -> PathBuf {
    let profile = profile_dir();
    let target = profile.parent().expect("a profile dir has a parent");
    let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    cmd.arg("build")
        .arg("--bins")
        .arg("--target-dir")
        .arg(target);
    if profile.file_name().is_some_and(|n| n == "release") {
        cmd.arg("--release");
    }
    for (package, _) in BINARIES {
        cmd.arg("-p").arg(package);
    }
    let status = cmd
        .current_dir(repo_root())
        .status()
        .expect("cargo can be started");
    assert!(
        status.success(),
        "building the e2e binaries failed: {status}"
    );
    profile
}

/// A free loopback port (bound then released; good enough on a test machine).
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// The HTTP status of `GET path` on `addr`, or `None` when nothing answers.
pub fn http_status(addr: SocketAddr, path: &str) -> Option<u16> {
    status_over(addr, path, None)
}

/// [`http_status`] over TLS with `tls` when given (the server's name: its IP address).
fn status_over(
    addr: SocketAddr,
    path: &str,
    tls: Option<&Arc<rustls::ClientConfig>>,
) -> Option<u16> {
    let stream = TcpStream::connect_timeout(&addr, Duration::from_millis(500)).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    match tls {
        None => get_status(stream, addr, path),
        Some(config) => {
            let name = rustls::pki_types::ServerName::IpAddress(addr.ip().into());
            let connection = rustls::ClientConnection::new(config.clone(), name).ok()?;
            get_status(rustls::StreamOwned::new(connection, stream), addr, path)
        }
    }
}

fn get_status(mut stream: impl Read + Write, addr: SocketAddr, path: &str) -> Option<u16> {
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut head = [0u8; 64];
    let n = stream.read(&mut head).ok()?;
    let line = std::str::from_utf8(&head[..n]).ok()?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Waits until something accepts connections and answers `GET /readyz` with 200 (a server
/// answers `/healthz` already while its store opens, `/readyz` only once it can commit).
pub fn wait_ready(addr: SocketAddr, limit: Duration) {
    wait_ready_over(addr, limit, None);
}

/// [`wait_ready`] over TLS with `tls` when given.
pub fn wait_ready_over(addr: SocketAddr, limit: Duration, tls: Option<&Arc<rustls::ClientConfig>>) {
    let deadline = Instant::now() + limit;
    while status_over(addr, "/readyz", tls) != Some(200) {
        assert!(
            Instant::now() < deadline,
            "the server at {addr} did not answer /readyz with 200 within {limit:?}"
        );
        sleep(Duration::from_millis(100));
    }
}

/// A child process that is killed and reaped when dropped, so a failing test leaves nothing behind.
pub struct ChildGuard {
    name: String,
    child: Option<Child>,
}

impl ChildGuard {
    /// Spawns `cmd` (stdout and stderr go to `log` when given, else are dropped unless
    /// `TEST_LOG` is set).
    pub fn spawn(name: &str, cmd: &mut Command, log: Option<&Path>) -> Self {
        let verbose = std::env::var_os("TEST_LOG").is_some();
        match log {
            Some(path) => {
                let f = std::fs::File::create(path).expect("a log file");
                cmd.stdout(Stdio::from(f.try_clone().expect("a log file handle")));
                cmd.stderr(Stdio::from(f));
            }
            None if verbose => {}
            None => {
                cmd.stdout(Stdio::null()).stderr(Stdio::null());
            }
        }
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Self {
            name: name.into(),
            child: Some(child),
        }
    }

    /// The process id.
    pub fn id(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// Sends SIGKILL and reaps the process.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Sends SIGTERM (a clean stop request).
    pub fn terminate(&self) {
        if let Some(c) = &self.child {
            let _ = Command::new("kill")
                .arg("-TERM")
                .arg(c.id().to_string())
                .status();
        }
    }

    /// Waits for the process to exit, at most `limit`; `None` if it is still running.
    pub fn wait_timeout(&mut self, limit: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + limit;
        let child = self.child.as_mut()?;
        loop {
            match child.try_wait() {
                Ok(Some(status)) => {
                    self.child = None;
                    return Some(status);
                }
                Ok(None) if Instant::now() < deadline => sleep(Duration::from_millis(50)),
                Ok(None) => return None,
                Err(err) => panic!("waiting for {}: {err}", self.name),
            }
        }
    }

    /// Whether the process is still running.
    pub fn is_running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Asserts how a command line fails: exit status 1 and one line on `stderr` holding every one of
/// `needles`, with no backtrace and no panic.
pub fn assert_one_line(what: &str, status: ExitStatus, stderr: &str, needles: &[&str]) {
    assert_eq!(
        status.code(),
        Some(1),
        "{what}: exit status; stderr:\n{stderr}"
    );
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{what}: one line on stderr, got:\n{stderr}");
    for needle in needles {
        assert!(
            lines[0].contains(needle),
            "{what}: {needle:?} in {:?}",
            lines[0]
        );
    }
    assert!(
        !stderr.contains("Stack backtrace") && !stderr.contains("panicked"),
        "{what}: {stderr}"
    );
}
