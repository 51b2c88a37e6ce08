//! `qbatch-server replay`: a short run trained by the real trainer replays with every hash
//! matching; a changed stored episode is named by the first version that no longer matches;
//! a what-if under the other rule writes both learning curves.

use std::process::Output;

use qbatch_core::kernel::Isa;
use qbatch_core::wire::Version;
use server::db::Target;
use server::trainer::PhaseAttempt;
use sqlx::AnyPool;

use crate::helpers::{Run, TestApp, episode, json_of, tiny_run};

/// Phases of the short run, two new episodes each.
const PHASES: u64 = 3;

/// A run trained by the server's trainer (two kernel threads) for [`PHASES`] phases, the
/// server then stopped.
async fn trained_run() -> (TestApp, Run) {
    let mut app = TestApp::spawn_with(|s| {
        s.trainer_enabled = false;
        s.fit_threads = 2;
    })
    .await;
    let run = app.new_run(&tiny_run()).await;
    for phase in 1..=PHASES {
        let salt = 10 * phase as u32;
        let batch = [episode(12, salt), episode(15, salt + 1)];
        json_of(app.upload(&run.id, &run.token, &batch).await, 200).await;
        assert_eq!(
            app.trainer.run_once(&run.id).await.unwrap(),
            PhaseAttempt::Published {
                iteration: phase,
                version: Version::new(phase)
            }
        );
    }
    app.stop().await;
    (app, run)
}

fn database(app: &TestApp) -> String {
    match &app.target {
        Target::Sqlite(path) => path.display().to_string(),
        Target::Postgres(url) => url.clone(),
    }
}

/// Runs `qbatch-server replay` on the app's database and the run, with `args`.
fn replay(app: &TestApp, run: &Run, args: &[&str]) -> Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_qbatch-server"))
        .arg("replay")
        .args(["--db", &database(app), "--run", run.id.as_str()])
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .env_remove("QBATCH_ISA")
        .output()
        .expect("qbatch-server runs")
}

/// Runs one statement on the app's database.
async fn execute(app: &TestApp, statement: &str) {
    sqlx::any::install_default_drivers();
    let url = match &app.target {
        Target::Sqlite(path) => format!("sqlite://{}", path.display()),
        Target::Postgres(url) => url.clone(),
    };
    let pool = AnyPool::connect(&url).await.expect("the database opens");
    sqlx::query(statement)
        .execute(&pool)
        .await
        .expect("the statement runs");
    pool.close().await;
}

fn said(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[tokio::test]
async fn a_replay_reproduces_every_hash_of_a_short_run_on_the_recorded_kernel() {
    let (app, run) = trained_run().await;
    let done = replay(&app, &run, &[]);
    let (out, err) = said(&done);
    assert!(done.status.success(), "{out}{err}");
    let phases: Vec<&str> = out
        .lines()
        .filter(|l| l.starts_with("iteration "))
        .collect();
    assert_eq!(phases.len(), PHASES as usize, "{out}");
    for (k, line) in phases.iter().enumerate() {
        let v = k + 1;
        assert!(
            line.contains(&format!("version {v} matches (sha256:")),
            "{line}"
        );
        assert!(
            line.contains("on 2 threads"),
            "the recorded threads: {line}"
        );
    }
    assert!(
        out.contains("every iteration matches: 3 of 3 replayed"),
        "{out}"
    );

    // Iterations recorded before the kernel was: the machine's settings, said so.
    execute(
        &app,
        "UPDATE metrics SET fit_threads = NULL, fit_isa = NULL WHERE iteration = 1",
    )
    .await;
    let done = replay(&app, &run, &["--fit-threads", "2"]);
    let (out, err) = said(&done);
    assert!(done.status.success(), "{out}{err}");
    assert!(out.contains("(not recorded: this machine's)"), "{out}");
    assert!(out.contains("iterations 1 recorded no kernel"), "{out}");

    // A recorded instruction set this CPU lacks stops the replay, naming it.
    let lacking = [Isa::Avx512, Isa::Avx2]
        .into_iter()
        .find(|i| !i.is_supported());
    if let Some(isa) = lacking {
        let name = isa.name();
        execute(
            &app,
            &format!("UPDATE metrics SET fit_threads = 1, fit_isa = '{name}'"),
        )
        .await;
        let refused = replay(&app, &run, &[]);
        let (out, err) = said(&refused);
        assert!(!refused.status.success(), "{out}");
        assert_eq!(
            err.trim(),
            format!(
                "qbatch-server: replaying iteration 1: this CPU lacks the {name} instruction set"
            )
        );
    }
}

#[tokio::test]
async fn a_changed_stored_episode_makes_the_replay_name_the_first_version_that_no_longer_matches() {
    let (app, run) = trained_run().await;
    // Episode 3 is first read by the second phase (episodes 2..4): its costs change.
    let costs: String = (0..15).map(|_| "0000803f").collect(); // 1.0f32, little-endian
    let hex_blob = match app.target {
        Target::Sqlite(_) => format!("X'{costs}'"),
        Target::Postgres(_) => format!("'\\x{costs}'::bytea"),
    };
    execute(
        &app,
        &format!(
            "UPDATE episodes SET costs = {hex_blob} WHERE run_id = '{}' AND idx = 3",
            run.id
        ),
    )
    .await;
    let done = replay(&app, &run, &[]);
    let (out, err) = said(&done);
    assert!(!done.status.success(), "a mismatch fails: {out}");
    assert!(
        out.contains("iteration 1: ") && out.contains("version 1 matches"),
        "{out}"
    );
    assert!(out.contains("version 2 DIFFERS"), "{out}");
    assert!(
        !out.contains("iteration 3: "),
        "the replay stops at the first mismatch: {out}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("version 2 (iteration 2) does not match")
            && err.contains("stored episode 3, which it read, changed since it was stored"),
        "{err}"
    );
}

#[tokio::test]
async fn a_what_if_under_the_other_rule_writes_both_curves_with_one_row_per_phase() {
    let (app, run) = trained_run().await;
    let dir = app.dir.path().join("curves");
    let done = replay(
        &app,
        &run,
        &[
            "--rule",
            "q-learning",
            "--out",
            dir.to_str().unwrap(),
            "--eval-episodes",
            "3",
        ],
    );
    let (out, err) = said(&done);
    assert!(done.status.success(), "{out}{err}");
    assert!(out.contains("original (q-batch): phase 3"), "{out}");
    assert!(out.contains("alternative (q-learning): phase 3"), "{out}");
    assert!(out.contains("greedy success"), "rotate is simulated: {out}");
    for name in ["original", "alternative"] {
        let csv = std::fs::read_to_string(dir.join(format!("{name}.csv"))).expect("a CSV");
        let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
        assert_eq!(
            rows[0],
            [
                "phase",
                "episodes",
                "fit_loss",
                "success_rate",
                "mean_cost_per_cycle"
            ]
        );
        assert_eq!(rows.len() as u64, PHASES + 1, "{name}: {csv}");
        for (k, row) in rows[1..].iter().enumerate() {
            assert_eq!(row[0], (k + 1).to_string(), "{name}: {csv}");
            assert_eq!(row[1], (2 * (k + 1)).to_string(), "{name}: {csv}");
            for field in &row[2..] {
                field
                    .parse::<f64>()
                    .unwrap_or_else(|_| panic!("{name}: {csv}"));
            }
        }
    }
    let svg = std::fs::read_to_string(dir.join("curves.svg")).expect("an SVG");
    assert!(
        svg.contains("<svg") && svg.contains("alternative: q-learning"),
        "{svg:.200}"
    );

    let refused = replay(&app, &run, &["--out", dir.to_str().unwrap()]);
    assert!(!refused.status.success());
    assert!(said(&refused).1.contains("--out writes a what-if's curves"));
}
