//! The `qbatch-bench` binary: parses the command line and runs one workload.

use clap::Parser;

fn main() -> anyhow::Result<()> {
    qbatch_bench::run(qbatch_bench::Cli::parse())
}
