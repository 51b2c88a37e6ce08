use std::process::ExitCode;

/// One line per failure (the error and its causes), or the full error with its backtrace when
/// `RUST_BACKTRACE` is set.
fn main() -> ExitCode {
    match qbatch_lab::cli::main() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v != "0") {
                eprintln!("qbatch-lab: {e:?}");
            } else {
                eprintln!("qbatch-lab: {}", format!("{e:#}").replace('\n', " "));
            }
            ExitCode::FAILURE
        }
    }
}
