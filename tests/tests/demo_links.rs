//! The URLs `qbatch-demo` prints open the pages they name, in headless Chromium.
//!
//! Starts the real `qbatch-demo` (a free loopback port, a temporary database and agent folder,
//! one real-time agent per task so the machine stays free for the browser), reads the dashboard
//! URL and the run URLs from its output, and runs `node tests/browser/printed-links.test.mjs` on
//! them. Screenshots land in `<target dir>/browser-artifacts/printed-link-*.png`.
//!
//! Needs what the dashboard's browser test needs (`scripts/test` installs it); skipped only with
//! `QBATCH_SKIP_BROWSER_TESTS=1`.

use std::io::Write as _;
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use qbatch_e2e::{ChildGuard, binaries, profile_dir, repo_root};
use serde_json::{Value, json};

const TASKS: [&str; 3] = ["rotate", "dribble", "pass"];

/// The links in the demo's output so far: the dashboard line, then one line per run.
fn printed_links(output: &str) -> Vec<Value> {
    let mut links = Vec::new();
    for line in output.lines() {
        if let Some(url) = line.strip_prefix("dashboard: ") {
            links.push(json!({"kind": "overview", "url": url.trim()}));
        } else if let Some(rest) = line.strip_prefix("run ")
            && let Some((head, url)) = rest.split_once("): ")
            && let Some((id, task)) = head.split_once(" (")
        {
            links.push(json!({"kind": "run", "id": id, "task": task, "url": url.trim()}));
        }
    }
    links
}

#[test]
fn every_url_the_demo_prints_opens_its_page_in_a_browser() {
    if std::env::var("QBATCH_SKIP_BROWSER_TESTS").as_deref() == Ok("1") {
        let _ = writeln!(
            std::io::stderr(),
            "\n!!!!!!!! QBATCH_SKIP_BROWSER_TESTS=1: the demo links' browser test was SKIPPED !!!!!!!!\n"
        );
        return;
    }
    let root = repo_root();
    let chromium = PathBuf::from(
        std::env::var("QBATCH_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into()),
    );
    assert!(
        chromium.exists()
            && root
                .join("tests/browser/node_modules/playwright-core")
                .exists(),
        "the browser test needs Chromium at {} and the npm packages of tests/browser: run scripts/test, which installs them",
        chromium.display()
    );
    let bins = binaries();
    let data = tempfile::tempdir().expect("a temporary directory");
    let artifacts = profile_dir()
        .parent()
        .expect("the profile folder is inside the target folder")
        .join("browser-artifacts");
    std::fs::create_dir_all(&artifacts).expect("the artifacts folder");
    let demo_log = artifacts.join("printed-links-demo.log");
    let mut demo = ChildGuard::spawn(
        "qbatch-demo",
        Command::new(bins.join("qbatch-demo"))
            .current_dir(data.path())
            .args([
                "--bind",
                "127.0.0.1:0",
                "--agents-per-run",
                "1",
                "--realtime",
            ])
            .args(["--max-concurrent-fits", "1", "--duration", "600"])
            .arg("--tasks")
            .arg(TASKS.join(",")),
        Some(&demo_log),
    );
    let deadline = Instant::now() + Duration::from_secs(120);
    let links = loop {
        let output = std::fs::read_to_string(&demo_log).unwrap_or_default();
        let links = printed_links(&output);
        if links.len() == 1 + TASKS.len() {
            break links;
        }
        assert!(demo.is_running(), "qbatch-demo stopped early:\n{output}");
        assert!(
            Instant::now() < deadline,
            "qbatch-demo printed no links within 120 s:\n{output}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    for link in &links {
        let url = link["url"].as_str().unwrap();
        assert!(
            url.starts_with("http://127.0.0.1:"),
            "a loopback URL: {url}"
        );
    }

    let report_path = artifacts.join("printed-links-test.log");
    let mut browser = ChildGuard::spawn(
        "node printed-links.test.mjs",
        Command::new("node")
            .arg("--test-reporter=spec")
            .arg(root.join("tests/browser/printed-links.test.mjs"))
            .current_dir(root.join("tests/browser"))
            .env("QBATCH_LINKS", serde_json::to_string(&links).unwrap())
            .env("QBATCH_ARTIFACTS", &artifacts)
            .env("QBATCH_CHROMIUM", &chromium),
        Some(&report_path),
    );
    let status = browser.wait_timeout(Duration::from_secs(180));
    let report = std::fs::read_to_string(&report_path).unwrap_or_default();
    match status {
        Some(s) => assert!(
            s.success(),
            "the printed links' browser test failed ({s}); screenshots in {}; its report:\n{report}",
            artifacts.display()
        ),
        None => panic!("the printed links' browser test did not finish within 180 s:\n{report}"),
    }
    demo.terminate();
    assert!(
        demo.wait_timeout(Duration::from_secs(60)).is_some(),
        "qbatch-demo stops on SIGTERM"
    );
}
