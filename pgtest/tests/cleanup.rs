//! However the process holding a cluster ends, the cluster stops and its directories go: the
//! `qbatch-pgtest` binary holds the never-dropped shared cluster, and is ended here.

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tempfile::TempDir;

/// A holder process, the port of its cluster, and the directory it keeps every temporary
/// directory in (the cluster's and the template's).
struct Holder {
    process: Child,
    port: u16,
    temp: TempDir,
}

fn hold_a_cluster() -> Holder {
    let temp = tempfile::tempdir().unwrap();
    // Run as root, the holder's clusters belong to the `postgres` user, who must reach them.
    std::fs::set_permissions(temp.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let mut process = Command::new(env!("CARGO_BIN_EXE_qbatch-pgtest"))
        .env("TMPDIR", temp.path())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(process.stdout.take().unwrap()).lines();
    let url = lines.next().expect("no URL printed").unwrap();
    let dir = lines.next().expect("no directory printed").unwrap();
    let port = url
        .strip_prefix("postgres://qbatch@127.0.0.1:")
        .and_then(|rest| rest.strip_suffix("/qbatch"))
        .unwrap_or_else(|| panic!("unexpected URL {url}"))
        .parse()
        .unwrap();
    let dir = PathBuf::from(dir.strip_prefix("directory: ").unwrap());
    assert!(TcpStream::connect(("127.0.0.1", port)).is_ok());
    assert!(
        dir.starts_with(temp.path()) && dir.is_dir(),
        "{}",
        dir.display()
    );
    Holder {
        process,
        port,
        temp,
    }
}

fn listening(port: u16) -> bool {
    TcpStream::connect(("127.0.0.1", port)).is_ok()
}

fn leftovers(holder: &Holder) -> Vec<PathBuf> {
    std::fs::read_dir(holder.temp.path())
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .collect()
}

/// Waits up to 15 s for the cluster to stop listening and every directory to go.
fn assert_cleaned_up(holder: &Holder) {
    let deadline = Instant::now() + Duration::from_secs(15);
    while listening(holder.port) || !leftovers(holder).is_empty() {
        assert!(
            Instant::now() < deadline,
            "15 s on, port {} listening: {}, left: {:?}",
            holder.port,
            listening(holder.port),
            leftovers(holder)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_killed_process_leaves_no_cluster_running() {
    let mut holder = hold_a_cluster();

    holder.process.kill().unwrap();
    holder.process.wait().unwrap();

    assert_cleaned_up(&holder);
}

#[test]
fn a_process_that_exits_leaves_no_cluster_running() {
    let mut holder = hold_a_cluster();

    drop(holder.process.stdin.take());
    let status = holder.process.wait().unwrap();

    assert!(status.success(), "{status}");
    assert_cleaned_up(&holder);
}
