//! A cluster started by `PgCluster::start`, through sqlx and plain TCP.

use std::net::TcpStream;
use std::path::Path;

use qbatch_pgtest::{Options, PgCluster};
use sqlx::{Connection, PgConnection, Row};

async fn connect(url: &str) -> PgConnection {
    PgConnection::connect(url)
        .await
        .unwrap_or_else(|e| panic!("could not connect to {url}: {e}"))
}

async fn show(conn: &mut PgConnection, setting: &str) -> String {
    sqlx::query(&format!("SHOW {setting}"))
        .fetch_one(conn)
        .await
        .unwrap()
        .get(0)
}

fn accepts_tcp(port: u16) -> bool {
    TcpStream::connect(("127.0.0.1", port)).is_ok()
}

#[tokio::test]
async fn a_started_cluster_serves_sqlx_on_loopback_with_the_documented_settings() {
    let cluster = PgCluster::start().unwrap();

    let mut conn = connect(&cluster.url("postgres")).await;

    let user: String = sqlx::query_scalar("SELECT current_user::text")
        .fetch_one(&mut conn)
        .await
        .unwrap();
    assert_eq!(user, "qbatch");
    assert_ne!(cluster.port(), 5432);
    assert_eq!(show(&mut conn, "listen_addresses").await, "127.0.0.1");
    assert_eq!(
        show(&mut conn, "unix_socket_directories").await,
        cluster.dir().to_str().unwrap()
    );
    assert_eq!(show(&mut conn, "synchronous_commit").await, "on");
    assert_eq!(show(&mut conn, "fsync").await, "off");
    assert_eq!(show(&mut conn, "max_connections").await, "200");
    assert_eq!(show(&mut conn, "server_encoding").await, "UTF8");
}

#[tokio::test]
async fn a_cluster_started_with_fsync_on_flushes_its_commits() {
    let cluster = PgCluster::start_with(Options { fsync: true }).unwrap();
    let mut conn = connect(&cluster.url("postgres")).await;
    assert_eq!(show(&mut conn, "fsync").await, "on");
    assert_eq!(show(&mut conn, "synchronous_commit").await, "on");
}

#[tokio::test]
async fn create_database_gives_an_independent_empty_database() {
    let cluster = PgCluster::start().unwrap();
    let a = cluster.create_database("alpha").unwrap();
    let b = cluster.create_database("beta").unwrap();
    assert_eq!(
        a,
        format!("postgres://qbatch@127.0.0.1:{}/alpha", cluster.port())
    );

    let mut in_a = connect(&a).await;
    sqlx::query("CREATE TABLE runs (id int PRIMARY KEY)")
        .execute(&mut in_a)
        .await
        .unwrap();
    sqlx::query("INSERT INTO runs VALUES (1)")
        .execute(&mut in_a)
        .await
        .unwrap();
    let mut in_b = connect(&b).await;
    let tables: i64 =
        sqlx::query_scalar("SELECT count(*) FROM pg_tables WHERE schemaname = 'public'")
            .fetch_one(&mut in_b)
            .await
            .unwrap();

    assert_eq!(tables, 0, "beta sees alpha's table");
    let again = cluster.create_database("alpha").unwrap_err();
    assert!(format!("{again:#}").contains("already exists"), "{again:#}");
    let bad = cluster
        .create_database("x; DROP DATABASE alpha")
        .unwrap_err();
    assert!(bad.to_string().contains("lower-case letters"), "{bad}");
    let first = cluster.fresh_database().unwrap();
    let second = cluster.fresh_database().unwrap();
    assert_ne!(first, second);
    connect(&second).await;
}

async fn committed_rows(url: &str) -> Vec<i32> {
    let mut conn = connect(url).await;
    sqlx::query_scalar("SELECT id FROM kept ORDER BY id")
        .fetch_all(&mut conn)
        .await
        .unwrap()
}

#[tokio::test]
async fn restarts_and_immediate_kills_keep_committed_data_on_the_same_port() {
    let cluster = PgCluster::start().unwrap();
    let url = cluster.create_database("store").unwrap();
    let mut conn = connect(&url).await;
    sqlx::query("CREATE TABLE kept (id int PRIMARY KEY)")
        .execute(&mut conn)
        .await
        .unwrap();
    sqlx::query("INSERT INTO kept VALUES (1)")
        .execute(&mut conn)
        .await
        .unwrap();
    drop(conn);

    cluster.restart().unwrap();
    assert_eq!(committed_rows(&url).await, [1]);

    let mut conn = connect(&url).await;
    sqlx::query("INSERT INTO kept VALUES (2)")
        .execute(&mut conn)
        .await
        .unwrap();
    cluster.kill_immediate().unwrap();
    assert!(
        !accepts_tcp(cluster.port()),
        "still listening after the kill"
    );
    assert!(
        sqlx::query("SELECT 1").execute(&mut conn).await.is_err(),
        "a session survived the kill"
    );
    cluster.start_again().unwrap();
    assert_eq!(committed_rows(&url).await, [1, 2]);

    cluster.stop_fast().unwrap();
    assert!(
        !accepts_tcp(cluster.port()),
        "still listening after the stop"
    );
    assert!(cluster.stop_fast().is_err(), "stopping a stopped cluster");
    cluster.start_again().unwrap();
    assert_eq!(committed_rows(&url).await, [1, 2]);
}

#[tokio::test]
async fn clusters_started_at_once_get_their_own_ports_and_directories() {
    let (one, two) = std::thread::scope(|scope| {
        let one = scope.spawn(PgCluster::start);
        let two = scope.spawn(PgCluster::start);
        (one.join().unwrap().unwrap(), two.join().unwrap().unwrap())
    });

    assert_ne!(one.port(), two.port());
    assert_ne!(one.dir(), two.dir());
    for cluster in [&one, &two] {
        let mut conn = connect(&cluster.url("postgres")).await;
        assert_eq!(
            show(&mut conn, "port").await,
            cluster.port().to_string(),
            "a URL reached the other cluster"
        );
    }
}

#[test]
fn dropping_a_cluster_stops_it_and_removes_its_directory() {
    let cluster = PgCluster::start().unwrap();
    let (port, dir) = (cluster.port(), cluster.dir().to_path_buf());
    assert!(accepts_tcp(port));
    assert!(dir.join("data/PG_VERSION").is_file());

    drop(cluster);

    assert!(!accepts_tcp(port), "port {port} still accepts connections");
    assert!(
        !Path::new(&dir).exists(),
        "{} is still there",
        dir.display()
    );
}

#[test]
fn the_shared_cluster_is_one_cluster_for_the_whole_process() {
    let first = qbatch_pgtest::shared().unwrap();
    let second = qbatch_pgtest::shared().unwrap();

    assert!(std::ptr::eq(first, second));
    assert!(accepts_tcp(first.port()));
    assert_ne!(
        first.fresh_database().unwrap(),
        second.fresh_database().unwrap()
    );
}

#[tokio::test]
async fn start_again_fails_clearly_while_another_process_holds_the_port() {
    let cluster = PgCluster::start().unwrap();
    cluster.stop_fast().unwrap();
    let squatter = std::net::TcpListener::bind(("127.0.0.1", cluster.port())).unwrap();

    let error = format!("{:#}", cluster.start_again().unwrap_err());

    assert!(
        error.contains(&format!("did not start on 127.0.0.1:{}", cluster.port())),
        "{error}"
    );
    // The text `PgCluster::start` looks for to pick another port.
    assert!(error.contains("Address already in use"), "{error}");
    drop(squatter);
    cluster.start_again().unwrap();
    connect(&cluster.url("postgres")).await;
}
