//! A full disk: uploads refused with a JSON `507` and `Retry-After`, nothing refused is stored,
//! nothing acknowledged is lost, the server keeps serving, and once space is back writes
//! succeed again without a restart.
//!
//! Two ways to fill it: SQLite's `max_page_count` (`--max-db-pages`), and a real small tmpfs
//! (needs permission to mount; the test says plainly when it cannot and then checks only the
//! page cap).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use rand::Rng;
use serde_json::Value;

use crate::support::{self, Api, Server, ServerOptions};

/// Uploads one episode at a time until the server refuses with `507`; returns the ids it
/// acknowledged, and asserts the refusal's shape.
async fn fill(api: &Api, run: &str, token: &str, rng: &mut impl Rng, limit: usize) -> Vec<Value> {
    let mut acked = Vec::new();
    for _ in 0..limit {
        let ep = support::episode(rng, 400);
        let a = api
            .upload(run, token, std::slice::from_ref(&ep))
            .await
            .expect("upload");
        match a.status {
            200 => acked.push(ep),
            507 => {
                a.assert_envelope("storage full", None);
                assert_eq!(a.body["error"], "storage_full", "{}", a.body);
                assert!(a.retry_after.is_some(), "a 507 carries Retry-After");
                let id = ep["id"].as_str().unwrap();
                let back = api.get(&format!("/api/runs/{run}/episodes/{id}")).await;
                assert_eq!(back.status, 404, "the refused episode was stored");
                return acked;
            }
            s => panic!("filling the store: unexpected {s}: {}", a.body),
        }
    }
    panic!("the store never filled up after {limit} uploads");
}

async fn assert_all_stored(api: &Api, run: &str, acked: &[Value]) {
    for ep in acked {
        let id = ep["id"].as_str().unwrap();
        let back = api.get(&format!("/api/runs/{run}/episodes/{id}")).await;
        assert_eq!(back.status, 200, "an acknowledged episode is missing");
        assert!(
            support::same_content(ep, &back.body),
            "an acknowledged episode changed"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_capped_database_refuses_with_507_and_loses_nothing() {
    let seed = support::seed("disk full (max_page_count)");
    let mut rng = support::rng(seed);
    let mut server = Server::start(ServerOptions {
        args: vec!["--max-db-pages".into(), "400".into()],
        ..Default::default()
    });
    let api = server.api();
    let (run, token) = api.quiet_run().await;
    let acked = fill(&api, &run, &token, &mut rng, 500).await;
    // Refused again, the server still serves reads and health.
    let again = api
        .upload(&run, &token, &[support::episode(&mut rng, 400)])
        .await
        .expect("upload");
    assert_eq!(again.status, 507, "{}", again.body);
    api.assert_healthy("with a full store").await;
    assert!(server.is_running(), "the server crashed on a full store");
    assert_all_stored(&api, &run, &acked).await;
    assert_eq!(api.episode_count(&run).await as usize, acked.len());
    println!(
        "disk full (max_page_count 400): {} episodes acknowledged, then 507 with Retry-After; none lost",
        acked.len()
    );
    server.stop();
    assert_eq!(support::integrity_check(&server.db).await, "ok");
}

/// A tmpfs mounted for the test, unmounted on drop.
struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    fn mount(bytes: usize) -> Option<Self> {
        let dir = tempfile::tempdir().ok()?;
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir.path())
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then_some(Self { dir })
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.dir.path()).status();
    }
}

/// Fills the file system at `dir` with a filler file, leaving about `leave` bytes free.
fn filler(dir: &Path, leave: u64) -> PathBuf {
    let path = dir.join("filler");
    let free = free_bytes(dir);
    let size = free.saturating_sub(leave);
    std::fs::write(&path, vec![0u8; size as usize]).expect("writing the filler");
    path
}

fn free_bytes(dir: &Path) -> u64 {
    let out = Command::new("df")
        .args(["--output=avail", "-B1"])
        .arg(dir)
        .output()
        .expect("df runs");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .nth(1)
        .and_then(|l| l.trim().parse().ok())
        .expect("df prints the free bytes")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_file_system_refuses_with_507_and_recovers_without_a_restart() {
    let seed = support::seed("disk full (tmpfs)");
    let mut rng = support::rng(seed);
    let Some(fs) = Tmpfs::mount(24 << 20) else {
        println!("disk full (tmpfs): NOT RUN, this machine does not allow mounting a tmpfs");
        return;
    };
    let mut server =
        Server::start_with_db(ServerOptions::default(), fs.path().join("server.sqlite"));
    let api = server.api();
    let (run, token) = api.quiet_run().await;
    // Warm the WAL up, then leave about 1 MiB free.
    let first = support::episode(&mut rng, 100);
    assert_eq!(
        api.upload(&run, &token, std::slice::from_ref(&first))
            .await
            .expect("upload")
            .status,
        200
    );
    let fill_file = filler(fs.path(), 1 << 20);
    let mut acked = vec![first];
    acked.extend(fill(&api, &run, &token, &mut rng, 1000).await);
    api.assert_healthy("with a full disk").await;
    assert!(server.is_running(), "the server crashed on a full disk");
    assert_all_stored(&api, &run, &acked).await;
    // Space comes back: writes succeed again, same process.
    std::fs::remove_file(&fill_file).expect("removing the filler");
    let mut recovered = None;
    for attempt in 0..20 {
        let ep = support::episode(&mut rng, 400);
        let a = api
            .upload(&run, &token, std::slice::from_ref(&ep))
            .await
            .expect("upload");
        if a.status == 200 {
            acked.push(ep);
            recovered = Some(attempt);
            break;
        }
        assert_eq!(a.status, 507, "{}", a.body);
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert!(
        recovered.is_some(),
        "writes did not succeed again once space was back"
    );
    assert!(server.is_running());
    assert_all_stored(&api, &run, &acked).await;
    assert_eq!(api.episode_count(&run).await as usize, acked.len());
    println!(
        "disk full (tmpfs 24 MiB): {} episodes acknowledged, 507 with Retry-After, recovered without a restart",
        acked.len()
    );
    server.stop();
    assert_eq!(support::integrity_check(&server.db).await, "ok");
    drop(server);
}
