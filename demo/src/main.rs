//! `qbatch-demo`: the server, runs for the built-in tasks and simulated agents, in one command.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let result = tokio::runtime::Runtime::new()
        .map_err(anyhow::Error::from)
        .and_then(|runtime| runtime.block_on(demo()));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => server::cli::fail("qbatch-demo", &e),
    }
}

async fn demo() -> anyhow::Result<()> {
    let args = qbatch_demo::DemoArgs::parse();
    qbatch_logs::init(
        args.log_format,
        qbatch_logs::Stream::Stderr,
        "warn,qbatch_demo=info",
    );
    qbatch_demo::run(args, server::shutdown_signal()).await
}
