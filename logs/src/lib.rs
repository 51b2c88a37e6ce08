//! The log output of the qbatch binaries (`qbatch-server`, `robot-agent`, `qbatch-demo`): one
//! subscriber set up the same way everywhere, so what a tool reads from any of them is alike.
//!
//! - `--log-format text` (the default) writes tracing's human-readable lines, with colour only
//!   when the stream is a terminal: piped into a file or another program, no escape codes.
//! - `--log-format json` writes one JSON object per event (`timestamp`, `level`, `target`,
//!   `fields` with the message, and the current spans), for log collectors.
//!
//! `RUST_LOG` chooses what is logged; each binary gives its own default filter.

use std::io::{self, IsTerminal};

use tracing::Dispatch;
use tracing_subscriber::EnvFilter;
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::util::SubscriberInitExt;

/// How log events are written (`--log-format`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines; coloured on a terminal only.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// The stream a binary logs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// Standard output (the server, whose standard error is kept for its one-line start error).
    Stdout,
    /// Standard error (the agent and the demo, whose standard output is their report).
    Stderr,
}

/// Installs the process's log subscriber writing to `stream` in `format`, filtered by
/// `RUST_LOG` or else by `default_filter` (e.g. `"info,sqlx=warn"`). A second call in the same
/// process (tests that start several components) leaves the first subscriber in place.
pub fn init(format: LogFormat, stream: Stream, default_filter: &str) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| default_filter.into());
    let dispatch = match stream {
        Stream::Stdout => dispatch(format, io::stdout, io::stdout().is_terminal(), filter),
        Stream::Stderr => dispatch(format, io::stderr, io::stderr().is_terminal(), filter),
    };
    let _ = dispatch.try_init();
}

/// The subscriber: `format` written by `writer`, colour only for text on a `terminal`.
fn dispatch<W>(format: LogFormat, writer: W, terminal: bool, filter: EnvFilter) -> Dispatch
where
    W: for<'w> MakeWriter<'w> + Send + Sync + 'static,
{
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(writer);
    match format {
        LogFormat::Text => Dispatch::new(builder.with_ansi(terminal).finish()),
        LogFormat::Json => Dispatch::new(builder.json().with_ansi(false).finish()),
    }
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::*;

    /// A writer that keeps what is written, for checking the output.
    #[derive(Clone, Default)]
    struct Captured(Arc<Mutex<Vec<u8>>>);

    impl io::Write for Captured {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    impl<'w> MakeWriter<'w> for Captured {
        type Writer = Captured;
        fn make_writer(&'w self) -> Self::Writer {
            self.clone()
        }
    }

    fn logged(format: LogFormat, terminal: bool) -> String {
        let out = Captured::default();
        let dispatch = dispatch(format, out.clone(), terminal, EnvFilter::new("info"));
        tracing::dispatcher::with_default(&dispatch, || {
            tracing::info!(run = "r1", "episode stored");
        });
        String::from_utf8(out.0.lock().unwrap().clone()).unwrap()
    }

    #[test]
    fn text_off_a_terminal_has_no_escape_codes_and_on_one_it_has_colour() {
        let piped = logged(LogFormat::Text, false);
        assert!(
            piped.contains("episode stored") && piped.contains("run=\"r1\""),
            "{piped}"
        );
        assert!(
            !piped.contains('\u{1b}'),
            "escape codes in piped text: {piped:?}"
        );
        assert!(logged(LogFormat::Text, true).contains('\u{1b}'));
    }

    #[test]
    fn json_is_one_parseable_object_per_event() {
        let out = logged(LogFormat::Json, false);
        let lines: Vec<&str> = out.lines().collect();
        assert_eq!(lines.len(), 1, "{out}");
        let event: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
        assert_eq!(event["level"], "INFO");
        assert_eq!(event["fields"]["message"], "episode stored");
        assert_eq!(event["fields"]["run"], "r1");
        assert!(!out.contains('\u{1b}'));
    }
}
