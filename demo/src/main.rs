//! `qbatch-demo`: the server, runs for the built-in tasks and simulated agents, in one command.

use clap::Parser;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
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
