//! The dashboard is part of the server binary: a `qbatch-server` copied to an empty temporary
//! directory and started there (no `web/` anywhere near it, no `--web-dir`) serves `/` and every
//! file of the repository's `web/` with its content type, an `ETag`, revalidation and the
//! security headers; a missing file is `404`; a path of a dashboard page redirects to its route.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use qbatch_e2e::{ChildGuard, binaries, repo_root};
use reqwest::header::{self, HeaderMap};

/// The files of `web/` the binary embeds (everything but the docs and the vendored licence).
fn web_files(dir: &Path, prefix: &str, out: &mut Vec<String>) {
    for entry in std::fs::read_dir(dir).expect("web/ is readable") {
        let entry = entry.expect("a directory entry");
        let name = format!("{prefix}{}", entry.file_name().to_string_lossy());
        if entry.file_type().expect("a file type").is_dir() {
            web_files(&entry.path(), &format!("{name}/"), out);
        } else if !name.ends_with(".md") && !name.ends_with("LICENSE") {
            out.push(name);
        }
    }
}

fn expected_type(name: &str) -> &'static str {
    match name.rsplit('.').next() {
        Some("html") => "text/html; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("js") => "text/javascript; charset=utf-8",
        Some("svg") => "image/svg+xml; charset=utf-8",
        other => panic!("a dashboard file of an unexpected kind: {other:?} ({name})"),
    }
}

fn assert_security_headers(what: &str, headers: &HeaderMap) {
    let get = |name: &str| {
        headers
            .get(name)
            .and_then(|v| v.to_str().ok())
            .unwrap_or_else(|| panic!("{what}: no {name} header"))
            .to_string()
    };
    let csp = get("content-security-policy");
    for directive in [
        "default-src 'none'",
        "script-src 'self'",
        "style-src 'self'",
        "frame-ancestors 'none'",
    ] {
        assert!(
            csp.contains(directive),
            "{what}: CSP {csp:?} lacks {directive}"
        );
    }
    assert!(!csp.contains("unsafe-inline"), "{what}: {csp}");
    assert_eq!(get("x-content-type-options"), "nosniff", "{what}");
    assert_eq!(get("referrer-policy"), "no-referrer", "{what}");
}

/// `listening on http://ADDR` from the server's stdout log.
fn wait_for_address(log: &Path, server: &mut ChildGuard) -> String {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        if let Some(addr) = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("listening on http://"))
        {
            return addr.trim().to_string();
        }
        assert!(
            server.is_running(),
            "qbatch-server exited before listening; its log:\n{text}"
        );
        assert!(
            Instant::now() < deadline,
            "qbatch-server did not listen within 60 s; its log:\n{text}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[tokio::test]
async fn a_copied_binary_serves_the_embedded_dashboard_with_its_headers() {
    let bins = binaries();
    let home = tempfile::tempdir().expect("a temporary directory");
    let binary: PathBuf = home.path().join("qbatch-server");
    std::fs::copy(bins.join("qbatch-server"), &binary).expect("the binary can be copied");
    let log = home.path().join("server.log");
    let mut server = ChildGuard::spawn(
        "qbatch-server (copied)",
        Command::new(&binary)
            .current_dir(home.path())
            .args(["--db", "copied.sqlite", "--bind", "127.0.0.1:0"])
            .args(["--admin-token", "qbatch_admin_embedded_test"])
            .env_remove("QBATCH_WEB_DIR"),
        Some(&log),
    );
    let addr = wait_for_address(&log, &mut server);
    let base = format!("http://{addr}");
    let http = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .timeout(Duration::from_secs(10))
        .build()
        .expect("an HTTP client");

    let mut files = Vec::new();
    web_files(&repo_root().join("web"), "", &mut files);
    assert!(files.len() >= 10, "the dashboard's files: {files:?}");
    let index = http.get(format!("{base}/")).send().await.expect("GET /");
    assert_eq!(index.status(), 200);
    assert_security_headers("/", index.headers());
    assert_eq!(
        index.headers()[header::CONTENT_TYPE],
        "text/html; charset=utf-8"
    );
    assert_eq!(index.headers()[header::CACHE_CONTROL], "no-cache");
    let page = index.text().await.expect("the page");
    assert_eq!(
        page,
        std::fs::read_to_string(repo_root().join("web/index.html")).unwrap(),
        "/ is the repository's web/index.html"
    );

    for name in &files {
        let url = format!("{base}/{name}");
        let response = http.get(&url).send().await.expect("GET a dashboard file");
        assert_eq!(response.status(), 200, "GET /{name}");
        assert_security_headers(name, response.headers());
        assert_eq!(
            response.headers()[header::CONTENT_TYPE],
            expected_type(name),
            "/{name}"
        );
        assert_eq!(
            response.headers()[header::CACHE_CONTROL],
            "no-cache",
            "/{name}"
        );
        let etag = response.headers()[header::ETAG].clone();
        let body = response.bytes().await.expect("the file's bytes");
        assert_eq!(
            body.as_ref(),
            std::fs::read(repo_root().join("web").join(name)).unwrap(),
            "/{name} is the repository's file"
        );
        let again = http
            .get(&url)
            .header(header::IF_NONE_MATCH, etag.clone())
            .send()
            .await
            .expect("a conditional GET");
        assert_eq!(again.status(), 304, "/{name} with If-None-Match {etag:?}");
    }

    for missing in ["/nope.css", "/js/nope.js", "/vendor/uplot/nope.map"] {
        let response = http.get(format!("{base}{missing}")).send().await.unwrap();
        assert_eq!(response.status(), 404, "GET {missing}");
        assert_security_headers(missing, response.headers());
        assert!(response.text().await.unwrap().contains("no dashboard file"));
    }
    // A page's path (as an old link would have it) leads to the page's route.
    let response = http
        .get(format!("{base}/runs/abc?x=1"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 303);
    assert_eq!(response.headers()[header::LOCATION], "/#/runs/abc?x=1");
    let api = http.get(format!("{base}/api/nope")).send().await.unwrap();
    assert_eq!(api.status(), 404, "the API's own 404 stays");
    assert_eq!(api.headers()[header::CONTENT_TYPE], "application/json");
    server.terminate();
    assert!(
        server.wait_timeout(Duration::from_secs(30)).is_some(),
        "qbatch-server stops on SIGTERM"
    );
}
