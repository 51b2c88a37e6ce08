//! However the process holding a cluster ends, the cluster stops and its directory goes: the
//! `qbatch-pgtest` binary holds the never-dropped shared cluster, and is ended here.

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The holder's process, the port of its cluster and the cluster's directory.
fn hold_a_cluster() -> (Child, u16, PathBuf) {
    let mut holder = Command::new(env!("CARGO_BIN_EXE_qbatch-pgtest"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(holder.stdout.take().unwrap()).lines();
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
    assert!(dir.is_dir());
    (holder, port, dir)
}

/// Waits up to 15 s for the cluster to stop listening and its directory to go.
fn assert_cleaned_up(port: u16, dir: &Path) {
    let deadline = Instant::now() + Duration::from_secs(15);
    while TcpStream::connect(("127.0.0.1", port)).is_ok() || dir.exists() {
        assert!(
            Instant::now() < deadline,
            "15 s on, port {port} listening: {}, {} exists: {}",
            TcpStream::connect(("127.0.0.1", port)).is_ok(),
            dir.display(),
            dir.exists()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_killed_process_leaves_no_cluster_running() {
    let (mut holder, port, dir) = hold_a_cluster();

    holder.kill().unwrap();
    holder.wait().unwrap();

    assert_cleaned_up(port, &dir);
}

#[test]
fn a_process_that_exits_leaves_no_cluster_running() {
    let (mut holder, port, dir) = hold_a_cluster();

    drop(holder.stdin.take());
    let status = holder.wait().unwrap();

    assert!(status.success(), "{status}");
    assert_cleaned_up(port, &dir);
}
