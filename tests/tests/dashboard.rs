//! The dashboard in headless Chromium against the real server binary.
//!
//! Starts the end-to-end harness's server (built once, a no-op when it is up to date) on a free
//! loopback port with a fresh SQLite file, private reads and the repository's `web/`, then runs
//! `node tests/browser/dashboard.test.mjs`, which creates runs through the API and checks the
//! pages (see that file). Screenshots land in `<target dir>/browser-artifacts/`.
//!
//! Needs Debian's Chromium and the npm packages of `tests/browser`: `scripts/setup-browser-tests`
//! installs both. Without them this test fails, unless `QBATCH_SKIP_BROWSER_TESTS=1` is set.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use qbatch_e2e::{ADMIN, ChildGuard, Server, ServerOptions, http_status, profile_dir, repo_root};

/// How long the whole browser test may take.
const BROWSER_TEST: Duration = Duration::from_secs(240);
const SETUP_HINT: &str = "run scripts/test, which installs them (or scripts/setup-browser-tests alone; or set QBATCH_SKIP_BROWSER_TESTS=1 to skip the browser tests on purpose)";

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
    // Arrange: prerequisites, then the server on a fresh database.
    let root = repo_root();
    let chromium = match browser_prerequisites(&root) {
        Ok(path) => path,
        Err(missing) => panic!("the dashboard's browser test cannot run: {missing}; {SETUP_HINT}"),
    };
    let artifacts = profile_dir()
        .parent()
        .expect("the profile folder is inside the target folder")
        .join("browser-artifacts");
    let quiet = std::env::var_os("TEST_LOG").is_none();
    std::fs::create_dir_all(&artifacts).expect("the artifacts folder can be created");
    let web = root.join("web");
    let server = Server::start(ServerOptions {
        // Reads need the admin token, so every page is also a test of the dashboard's token.
        args: vec![
            "--web-dir".into(),
            web.display().to_string(),
            "--private-reads".into(),
        ],
        ..ServerOptions::default()
    });
    let addr = server.addr;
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
    let mut browser = ChildGuard::spawn(
        "node dashboard.test.mjs",
        Command::new("node")
            .arg("--test-reporter=spec")
            .arg(root.join("tests/browser/dashboard.test.mjs"))
            .current_dir(root.join("tests/browser"))
            .env("QBATCH_URL", server.base())
            .env("QBATCH_ADMIN_TOKEN", ADMIN)
            .env("QBATCH_ARTIFACTS", &artifacts)
            .env("QBATCH_CHROMIUM", &chromium),
        Some(&log_path),
    );
    let status = browser.wait_timeout(BROWSER_TEST);

    // Assert. The server's log is kept beside the screenshots.
    let report = std::fs::read_to_string(&log_path).unwrap_or_default();
    let server_log = server.logs();
    std::fs::write(artifacts.join("server.log"), &server_log).expect("the server log is kept");
    if !quiet {
        eprintln!("{report}\n--- server log ---\n{server_log}");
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
