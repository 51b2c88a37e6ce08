//! `qbatch-bench scale-out` at its smallest size: every configuration (SQLite, one and two
//! instances on one PostgreSQL database of a throwaway cluster) measured, with acknowledged work,
//! published iterations and no errors.

use clap::Parser;
use qbatch_bench::{Cli, Command};
use serde_json::Value;

fn only<'a>(figures: &'a [Value], bench: &str) -> Vec<&'a Value> {
    figures.iter().filter(|f| f["bench"] == bench).collect()
}

fn setups(figures: &[&Value]) -> Vec<String> {
    figures
        .iter()
        .map(|f| f["setup"].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn the_scale_out_subcommand_measures_every_configuration() {
    let args = [
        "qbatch-bench",
        "scale-out",
        "--repeats",
        "1",
        "--ingest-seconds",
        "0.5",
        "--clients",
        "4",
        "--episodes-per-request",
        "2",
        "--training-runs",
        "3",
        "--training-seconds",
        "1.5",
        "--episodes-per-phase",
        "1",
        "--loops",
        "1",
        "--epochs",
        "5",
        "--prefill-episodes",
        "2",
        "--agents",
        "4",
        "--steps-per-second",
        "20",
        "--stream-seconds",
        "1",
        "--client-threads",
        "1",
    ];
    let Command::ScaleOut(a) = Cli::parse_from(args).command else {
        panic!("not the scale-out command");
    };
    let f = qbatch_bench::scale_out::run(&a).expect("the workload runs");

    let ingest = only(&f, "scale_out_ingest");
    assert_eq!(
        setups(&ingest),
        ["sqlite_1", "postgres_1", "postgres_2"],
        "{f:?}"
    );
    for i in &ingest {
        assert!(
            i["transitions_per_s"]["median"].as_f64().unwrap() > 0.0,
            "{i}"
        );
        assert!(i["ack_p99_ms"]["median"].as_f64().unwrap() > 0.0, "{i}");
        assert!(i["acked_requests"].as_u64().unwrap() > 0, "{i}");
        assert_eq!(i["errors"], 0, "{i}");
    }

    let training = only(&f, "scale_out_training");
    assert_eq!(setups(&training), ["postgres_1", "postgres_2"]);
    for t in &training {
        assert!(
            t["phases_per_minute"]["median"].as_f64().unwrap() > 0.0,
            "{t}"
        );
        // Every run trains on one instance at a time: the leases name at most `runs` runs.
        let holders = t["runs_by_lease_holder"][0].as_object().unwrap();
        let held: u64 = holders.values().map(|n| n.as_u64().unwrap()).sum();
        assert!((1..=3).contains(&held), "{t}");
        assert!(
            holders.len() <= t["instances"].as_u64().unwrap() as usize,
            "{t}"
        );
    }

    let stream = only(&f, "scale_out_stream");
    assert_eq!(setups(&stream), ["postgres_1", "postgres_2"]);
    for s in &stream {
        // 4 agents × 20 steps/s × 1 s, give or take the last period.
        let acked = s["acked_steps"].as_u64().unwrap();
        assert!((70..=84).contains(&acked), "{s}");
        assert!(s["ack_p50_ms"]["median"].as_f64().unwrap() > 0.0, "{s}");
        assert_eq!(s["errors"], 0, "{s}");
    }

    let ratios = only(&f, "scale_out_ratios");
    assert_eq!(ratios.len(), 1);
    assert!(
        ratios[0]["ingest_postgres_2_to_postgres_1"]["median"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    let sitting = only(&f, "scale_out_sitting");
    assert_eq!(sitting[0]["postgres_fsync"], true);
}
