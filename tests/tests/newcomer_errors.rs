//! The mistakes a newcomer makes first, each answered by the real binary with a failure exit
//! code and one line on stderr that names the fix (no backtrace unless `RUST_BACKTRACE` is set):
//! a port already in use (server and demo), a database written by a newer qbatch, a file that is
//! not a qbatch database (not SQLite at all, or another program's SQLite database, which is left
//! unchanged), and an agent data directory that cannot be used.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};
use std::time::{Duration, Instant};

use qbatch_e2e::{ChildGuard, assert_one_line, binaries, wait_ready};

const ADMIN: &str = "qbatch_admin_newcomer_errors";

/// Runs `cmd` to its end (at most 60 s) and returns its exit status and stderr.
fn run_to_exit(name: &str, cmd: &mut Command, dir: &Path) -> (ExitStatus, String) {
    let stderr = dir.join(format!("{name}.stderr"));
    let file = std::fs::File::create(&stderr).expect("a log file");
    cmd.stdout(std::process::Stdio::null())
        .stderr(file)
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE");
    let mut child = cmd
        .spawn()
        .unwrap_or_else(|e| panic!("starting {name}: {e}"));
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(status) = child.try_wait().expect("waiting for the child") {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{name} did not exit within 60 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    (status, std::fs::read_to_string(stderr).unwrap_or_default())
}

fn server(bins: &Path, db: &Path, bind: &str) -> Command {
    let mut cmd = Command::new(bins.join("qbatch-server"));
    cmd.arg("--db")
        .arg(db)
        .args(["--bind", bind, "--admin-token", ADMIN]);
    cmd
}

#[test]
fn a_port_in_use_is_refused_with_the_bind_flag_to_use() {
    let bins = binaries();
    let dir = tempfile::tempdir().unwrap();
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let (status, stderr) = run_to_exit(
        "qbatch-server",
        &mut server(bins, &dir.path().join("a.sqlite"), &addr),
        dir.path(),
    );
    assert_one_line(
        "server, port in use",
        status,
        &stderr,
        &[
            "qbatch-server: ",
            &addr,
            "already in use",
            "--bind 127.0.0.1:0",
        ],
    );
    let mut demo = Command::new(bins.join("qbatch-demo"));
    demo.arg("--db")
        .arg(dir.path().join("demo.sqlite"))
        .arg("--agents-dir")
        .arg(dir.path().join("agents"))
        .args(["--bind", &addr]);
    let (status, stderr) = run_to_exit("qbatch-demo", &mut demo, dir.path());
    assert_one_line(
        "demo, port in use",
        status,
        &stderr,
        &[
            "qbatch-demo: ",
            &addr,
            "already in use",
            "--bind 127.0.0.1:0",
        ],
    );
}

#[test]
fn files_that_are_not_a_qbatch_database_are_refused_and_left_alone() {
    let bins = binaries();
    let dir = tempfile::tempdir().unwrap();

    let text: PathBuf = dir.path().join("notes.sqlite");
    let bytes: Vec<u8> = b"these are my notes, not a database\n".repeat(200);
    std::fs::write(&text, &bytes).unwrap();
    let (status, stderr) = run_to_exit(
        "server-text",
        &mut server(bins, &text, "127.0.0.1:0"),
        dir.path(),
    );
    assert_one_line(
        "a text file",
        status,
        &stderr,
        &[
            "notes.sqlite is not a qbatch database",
            "not an SQLite file",
            "--db",
        ],
    );
    assert_eq!(
        std::fs::read(&text).unwrap(),
        bytes,
        "the file is unchanged"
    );

    let other = dir.path().join("other.sqlite");
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        use sqlx::{ConnectOptions, Connection};
        let mut c = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&other)
            .create_if_missing(true)
            .connect()
            .await
            .unwrap();
        sqlx::query("CREATE TABLE recipes (name TEXT)")
            .execute(&mut c)
            .await
            .unwrap();
        c.close().await.unwrap();
    });
    let before = std::fs::read(&other).unwrap();
    let (status, stderr) = run_to_exit(
        "server-other",
        &mut server(bins, &other, "127.0.0.1:0"),
        dir.path(),
    );
    assert_one_line(
        "another program's database",
        status,
        &stderr,
        &[
            "other.sqlite is an SQLite database of another program",
            "--db",
        ],
    );
    assert_eq!(
        std::fs::read(&other).unwrap(),
        before,
        "the database is unchanged"
    );
}

#[test]
fn a_database_from_a_newer_qbatch_is_refused() {
    let bins = binaries();
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("newer.sqlite");
    // A real qbatch database, made by the server, then given a migration this build lacks.
    let port = qbatch_e2e::free_port();
    let addr = format!("127.0.0.1:{port}");
    let mut first = ChildGuard::spawn("qbatch-server", &mut server(bins, &db, &addr), None);
    wait_ready(addr.parse().unwrap(), Duration::from_secs(60));
    first.terminate();
    assert!(
        first.wait_timeout(Duration::from_secs(30)).is_some(),
        "the server stops"
    );
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        use sqlx::{ConnectOptions, Connection};
        let mut c = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&db)
            .connect()
            .await
            .unwrap();
        sqlx::query(
            "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time) \
             VALUES (99991231000000, 'from the future', 1, X'00', 0)",
        )
        .execute(&mut c)
        .await
        .unwrap();
        c.close().await.unwrap();
    });
    let (status, stderr) = run_to_exit(
        "server-newer",
        &mut server(bins, &db, "127.0.0.1:0"),
        dir.path(),
    );
    assert_one_line(
        "a newer database",
        status,
        &stderr,
        &[
            "newer.sqlite was written by a newer qbatch",
            "99991231000000",
            "run a newer qbatch-server",
        ],
    );
}

#[test]
fn an_agent_data_directory_that_cannot_be_used_is_refused_with_the_flag() {
    let bins = binaries();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "not a directory").unwrap();
    for (what, data_dir) in [
        ("a file", file.clone()),
        ("below a file", file.join("agent-1")),
    ] {
        let mut agent = Command::new(bins.join("robot-agent"));
        agent
            .args([
                "run",
                "--server",
                "http://127.0.0.1:9",
                "--run",
                "r",
                "--token",
                "t",
            ])
            .arg("--data-dir")
            .arg(&data_dir);
        let (status, stderr) = run_to_exit("robot-agent", &mut agent, dir.path());
        assert_one_line(
            what,
            status,
            &stderr,
            &[
                "robot-agent: cannot use",
                "as the agent's data directory",
                "--data-dir",
            ],
        );
    }
    // An unwritable directory (only meaningful for a user whom permissions bind, not root).
    let locked = dir.path().join("locked");
    std::fs::create_dir(&locked).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o555)).unwrap();
    if std::fs::write(locked.join("probe"), "").is_err() {
        let mut agent = Command::new(bins.join("robot-agent"));
        agent
            .args([
                "run",
                "--server",
                "http://127.0.0.1:9",
                "--run",
                "r",
                "--token",
                "t",
            ])
            .arg("--data-dir")
            .arg(&locked);
        let (status, stderr) = run_to_exit("robot-agent", &mut agent, dir.path());
        assert_one_line("unwritable", status, &stderr, &["cannot use", "--data-dir"]);
    }
    std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o755)).unwrap();
}
