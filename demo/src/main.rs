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
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "warn,qbatch_demo=info".into()),
        )
        .init();
    let args = qbatch_demo::DemoArgs::parse();
    qbatch_demo::run(args, server::shutdown_signal()).await
}
