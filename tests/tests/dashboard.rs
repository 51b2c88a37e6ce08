//! The dashboard in headless Chromium against the real server binary.
//!
//! Builds `qbatch-server` (a no-op when it is up to date), starts it on a free loopback port with
//! a fresh SQLite file, private reads and the repository's `web/`, then runs
//! `node tests/browser/dashboard.test.mjs`, which creates runs through the API and checks the
//! pages (see that file). Screenshots land in `<target dir>/browser-artifacts/`.
//!
//! Needs Debian's Chromium and the npm packages of `tests/browser`: `scripts/setup-browser-tests`
//! installs both. Without them this test fails, unless `QBATCH_SKIP_BROWSER_TESTS=1` is set.

use std::io::{Read, Write as _};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::thread::sleep;
use std::time::{Duration, Instant, SystemTime};

/// How long the server may take to answer after it starts.
const SERVER_START: Duration = Duration::from_secs(60);
/// How long the whole browser test may take.
const BROWSER_TEST: Duration = Duration::from_secs(240);
const SETUP_HINT: &str = "run scripts/test, which installs them (or scripts/setup-browser-tests alone; or set QBATCH_SKIP_BROWSER_TESTS=1 to skip the browser tests on purpose)";

/// The repository's root directory.
fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the e2e package lives one level below the workspace root")
        .to_path_buf()
}

/// The profile directory this test binary was built into (`<target>/debug` or `<target>/release`):
/// the test binary sits in its `deps/` folder.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test binary knows its own path");
    let deps = exe.parent().expect("the test binary is in a folder");
    deps.parent()
        .expect("the test binary's folder has a parent")
        .to_path_buf()
}

/// A child process that is killed and reaped when dropped, so a failing test leaves nothing behind.
struct ChildGuard {
    name: &'static str,
    child: Child,
}

impl ChildGuard {
    fn wait_timeout(&mut self, limit: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + limit;
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => return Some(status),
                Ok(None) if Instant::now() < deadline => sleep(Duration::from_millis(100)),
                Ok(None) => return None,
                Err(err) => panic!("waiting for {}: {err}", self.name),
            }
        }
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

/// Checks that Chromium, Node and the npm packages are installed; returns the Chromium path.
fn browser_prerequisites(root: &Path) -> Result<PathBuf, String> {
    let chromium = PathBuf::from(
        std::env::var("QBATCH_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into()),
    );
    if !chromium.exists() {
        return Err(format!(
            "Chromium is not installed at {}",
            chromium.display()
        ));
    }
    let node = Command::new("node").arg("--version").output();
    if !matches!(&node, Ok(out) if out.status.success()) {
        return Err("`node` is not on PATH".into());
    }
    let playwright = root.join("tests/browser/node_modules/playwright-core/package.json");
    if !playwright.exists() {
        return Err(format!("{} is missing", playwright.display()));
    }
    Ok(chromium)
}

/// The newest modification time of any file under `path` (or of `path` itself).
fn newest_mtime(path: &Path) -> Option<SystemTime> {
    let meta = std::fs::metadata(path).ok()?;
    if meta.is_file() {
        return meta.modified().ok();
    }
    std::fs::read_dir(path)
        .ok()?
        .filter_map(Result::ok)
        .filter_map(|entry| newest_mtime(&entry.path()))
        .max()
}

/// Whether `binary` is newer than every source it is built from.
fn up_to_date(binary: &Path, root: &Path) -> bool {
    let Some(built) = std::fs::metadata(binary).and_then(|m| m.modified()).ok() else {
        return false;
    };
    ["server", "core", "migrations", "Cargo.toml", "Cargo.lock"]
        .iter()
        .filter_map(|source| newest_mtime(&root.join(source)))
        .all(|changed| changed <= built)
}

/// The server binary in this test's target directory, built first unless it is up to date.
///
/// `cargo test --workspace` usually has built it already (for the server's own integration
/// tests); building it again from here could resolve features differently and rebuild every
/// dependency, so an up-to-date binary is used as it is.
fn build_server(root: &Path) -> PathBuf {
    let profile = profile_dir();
    let binary = profile.join(format!("qbatch-server{}", std::env::consts::EXE_SUFFIX));
    if up_to_date(&binary, root) {
        return binary;
    }
    let target_dir = profile
        .parent()
        .expect("the profile folder is inside the target folder");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut build = Command::new(cargo);
    build
        .current_dir(root)
        .args(["build", "-p", "server", "--bin", "qbatch-server"])
        .env("CARGO_TARGET_DIR", target_dir);
    if profile.file_name().is_some_and(|name| name == "release") {
        build.arg("--release");
    }
    let status = build.status().expect("cargo runs");
    assert!(status.success(), "building qbatch-server failed: {status}");
    assert!(
        binary.exists(),
        "qbatch-server was built but is not at {}",
        binary.display()
    );
    binary
}

/// The address in the server's `listening on http://ADDR` line, once it has printed it.
fn listening_address(log: &str) -> Option<SocketAddr> {
    log.lines()
        .find_map(|line| line.trim().strip_prefix("listening on http://"))
        .and_then(|addr| addr.trim().parse().ok())
}

/// The HTTP status of `GET path`, or None when nothing answers.
fn http_status(addr: SocketAddr, path: &str) -> Option<u16> {
    let mut stream = TcpStream::connect_timeout(&addr, Duration::from_secs(2)).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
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

#[test]
fn dashboard_pages_show_the_stored_runs_in_a_real_browser() {
    if std::env::var("QBATCH_SKIP_BROWSER_TESTS").as_deref() == Ok("1") {
        // Straight to stderr, past the test harness's capture, so the skip is seen.
        let _ = writeln!(
            std::io::stderr(),
            "\n!!!!!!!! QBATCH_SKIP_BROWSER_TESTS=1: the dashboard's browser test was SKIPPED !!!!!!!!\n"
        );
        return;
    }
    // Arrange: prerequisites, the server binary, a fresh database, a port the server picks.
    let root = repo_root();
    let chromium = match browser_prerequisites(&root) {
        Ok(path) => path,
        Err(missing) => panic!("the dashboard's browser test cannot run: {missing}; {SETUP_HINT}"),
    };
    let server_bin = build_server(&root);
    let data = tempfile::tempdir().expect("a temporary directory");
    let db = data.path().join("dashboard.sqlite");
    let admin_token = format!("dashboard-test-{}", std::process::id());
    let artifacts = profile_dir()
        .parent()
        .expect("the profile folder is inside the target folder")
        .join("browser-artifacts");

    let quiet = std::env::var_os("TEST_LOG").is_none();
    std::fs::create_dir_all(&artifacts).expect("the artifacts folder can be created");
    // The server logs to stdout; its log is kept beside the screenshots.
    let server_log_path = artifacts.join("server.log");
    let server_log =
        std::fs::File::create(&server_log_path).expect("the server log can be created");
    let mut server = ChildGuard {
        name: "qbatch-server",
        child: Command::new(&server_bin)
            .arg("--db")
            .arg(&db)
            .arg("--bind")
            .arg("127.0.0.1:0")
            .arg("--web-dir")
            .arg(root.join("web"))
            .arg("--admin-token")
            .arg(&admin_token)
            // Reads need the admin token, so every page is also a test of the dashboard's token.
            .arg("--private-reads")
            .stdout(Stdio::from(
                server_log.try_clone().expect("a second handle on the log"),
            ))
            .stderr(Stdio::from(server_log))
            .spawn()
            .unwrap_or_else(|err| panic!("starting {}: {err}", server_bin.display())),
    };
    let server_log = || std::fs::read_to_string(&server_log_path).unwrap_or_default();
    let deadline = Instant::now() + SERVER_START;
    let addr = loop {
        if let Some(addr) = listening_address(&server_log()) {
            break addr;
        }
        if let Some(status) = server.wait_timeout(Duration::ZERO) {
            panic!(
                "qbatch-server exited before listening ({status}); its log:\n{}",
                server_log()
            );
        }
        assert!(
            Instant::now() < deadline,
            "qbatch-server did not say where it listens within {SERVER_START:?}; its log:\n{}",
            server_log()
        );
        sleep(Duration::from_millis(50));
    };
    while http_status(addr, "/healthz") != Some(200) {
        assert!(
            Instant::now() < deadline,
            "qbatch-server did not answer GET /healthz on {addr} within {SERVER_START:?}; its log:\n{}",
            server_log()
        );
        sleep(Duration::from_millis(100));
    }
    assert_eq!(
        http_status(addr, "/api/runs"),
        Some(401),
        "reads are private: the run list needs the admin token"
    );
    assert_eq!(
        http_status(addr, "/"),
        Some(200),
        "the server serves the dashboard at /"
    );

    // Act: the browser test drives the pages; its report goes to a log shown on failure.
    let log_path = artifacts.join("dashboard-test.log");
    let log = std::fs::File::create(&log_path).expect("the browser test's log can be created");
    let mut browser = ChildGuard {
        name: "node dashboard.test.mjs",
        child: Command::new("node")
            .arg("--test-reporter=spec")
            .arg(root.join("tests/browser/dashboard.test.mjs"))
            .current_dir(root.join("tests/browser"))
            .env("QBATCH_URL", format!("http://{addr}"))
            .env("QBATCH_ADMIN_TOKEN", &admin_token)
            .env("QBATCH_ARTIFACTS", &artifacts)
            .env("QBATCH_CHROMIUM", &chromium)
            .stdout(Stdio::from(
                log.try_clone().expect("a second handle on the log"),
            ))
            .stderr(Stdio::from(log))
            .spawn()
            .expect("node runs"),
    };
    let status = browser.wait_timeout(BROWSER_TEST);

    // Assert.
    let report = std::fs::read_to_string(&log_path).unwrap_or_default();
    if !quiet {
        eprintln!("{report}\n--- server log ---\n{}", server_log());
    }
    match status {
        Some(status) => assert!(
            status.success(),
            "the browser test failed ({status}); screenshots in {}; its report:\n{report}",
            artifacts.display()
        ),
        None => panic!(
            "the browser test did not finish within {BROWSER_TEST:?}; its report so far:\n{report}"
        ),
    }
    drop(browser);
    drop(server);
}
