//! What the command lines print when they fail.

use std::process::ExitCode;

/// Prints `error` for a person at a terminal and returns the failure exit code: one line,
/// `PROGRAM: what went wrong: why` (each cause joined with `: `, the first naming the fix where
/// one is known), or the full error with its backtrace when `RUST_BACKTRACE` is set.
pub fn fail(program: &str, error: &anyhow::Error) -> ExitCode {
    if std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v != "0") {
        eprintln!("{program}: {error:?}");
    } else {
        eprintln!("{program}: {}", one_line(error));
    }
    ExitCode::FAILURE
}

/// The error and its causes on one line.
pub fn one_line(error: &anyhow::Error) -> String {
    format!("{error:#}").replace('\n', " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn causes_join_on_one_line() {
        let e = anyhow::anyhow!("file missing\nsecond line").context("opening x");
        assert_eq!(one_line(&e), "opening x: file missing second line");
    }
}
