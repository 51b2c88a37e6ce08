//! The instance's Prometheus metrics (`GET /metrics`): every name, its help text, and the one
//! method through which each is updated.
//!
//! Each built application has its own recorder ([`Telemetry`]), not the process-wide one the
//! `metrics` macros default to: the API tests run many servers in one process, and each
//! server's `/metrics` must count only its own traffic. Handles are registered once, through
//! `metrics::with_local_recorder`, and then updated from any thread (a handle holds its own
//! atomic); only the per-run and per-route series are looked up when they change.
//!
//! Histograms are true Prometheus histograms (`_bucket`, `_sum`, `_count`), so they add up
//! over instances. No series is labelled `instance`: Prometheus attaches that label (the
//! scraped address) itself; [`INSTANCE_INFO`] maps it to the instance's id.

use std::sync::Arc;
use std::time::Duration;

use metrics::{Counter, Gauge, Histogram};
use metrics_exporter_prometheus::{
    Matcher, PrometheusBuilder, PrometheusHandle, PrometheusRecorder,
};
use qbatch_core::wire::RunId;
use tokio_util::sync::CancellationToken;

use crate::readiness::Readiness;

/// Episodes newly stored (a retried duplicate is not counted), by `route`: `http` or `ws`.
pub const EPISODES_STORED: &str = "qbatch_episodes_stored_total";
/// Transitions newly committed, by `route`: an uploaded episode's transitions once it is
/// stored, a streamed step once it is committed (the episode's `end` adds none).
pub const TRANSITIONS_STORED: &str = "qbatch_transitions_stored_total";
/// Seconds from the writer taking a command off its queue to answering it after the commit.
pub const WRITE_ACK_SECONDS: &str = "qbatch_write_ack_seconds";
/// Write transactions that did not commit (nothing in them was acknowledged).
pub const WRITE_FAILURES: &str = "qbatch_write_commit_failures_total";
/// Commands waiting in the writer's bounded queue, at the scrape.
pub const WRITE_QUEUE_DEPTH: &str = "qbatch_write_queue_depth";
/// The writer queue's capacity (`--write-queue`): beyond it writes are refused with `503`.
pub const WRITE_QUEUE_CAPACITY: &str = "qbatch_write_queue_capacity";
/// Seconds per HTTP request, by `method`, `route` (the route's template) and `status`.
pub const HTTP_SECONDS: &str = "qbatch_http_request_duration_seconds";
/// Open WebSocket sessions.
pub const WS_SESSIONS: &str = "qbatch_ws_sessions";
/// Seconds per training phase that recorded an iteration (load, fit, publish).
pub const PHASE_SECONDS: &str = "qbatch_trainer_phase_duration_seconds";
/// Training phases run, by `outcome`: `published`, or `diverged` (a fit error: nothing published).
pub const PHASES: &str = "qbatch_trainer_phases_total";
/// Training steps that failed with an error (retried after a pause).
pub const TRAINER_ERRORS: &str = "qbatch_trainer_errors_total";
/// 1 while this instance trains (holds) the run `run`, 0 once it let it go.
pub const RUN_HELD: &str = "qbatch_trainer_run_held";
/// Always 1, labelled with this instance's `instance_id` and the server's `version`.
pub const INSTANCE_INFO: &str = "qbatch_instance_info";
/// 1 when `/readyz` answers ready, else 0 (at the scrape).
pub const READY: &str = "qbatch_ready";

/// Latency buckets (seconds) of acknowledgements and HTTP requests: 0.5 ms to 10 s.
const LATENCY_BUCKETS: [f64; 14] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// Phase buckets (seconds): 0.1 s to 30 min.
const PHASE_BUCKETS: [f64; 13] = [
    0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0,
];
/// How often histogram samples are folded into their buckets when nobody scrapes.
const UPKEEP_PERIOD: Duration = Duration::from_secs(5);

/// Where an episode came in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// `POST /api/runs/{id}/episodes` and `POST /api/runs/{id}/import`.
    Http,
    /// The WebSocket stream.
    WebSocket,
}

impl Route {
    fn label(self) -> &'static str {
        match self {
            Self::Http => "http",
            Self::WebSocket => "ws",
        }
    }
}

/// How a training phase ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PhaseEnd {
    /// A version was published.
    Published,
    /// The fit diverged or produced non-finite weights; nothing was published.
    Diverged,
}

/// A cheap handle to this instance's metrics and readiness.
#[derive(Clone)]
pub struct Telemetry {
    inner: Arc<Inner>,
}

struct Inner {
    recorder: PrometheusRecorder,
    handle: PrometheusHandle,
    readiness: Readiness,
    series: Series,
}

/// The series registered once, at start.
struct Series {
    episodes: [Counter; 2],
    transitions: [Counter; 2],
    write_ack: Histogram,
    write_failures: Counter,
    queue_depth: Gauge,
    queue_capacity: Gauge,
    ws_sessions: Gauge,
    phase_seconds: Histogram,
    phases: [Counter; 2],
    trainer_errors: Counter,
    ready: Gauge,
}

fn recorder() -> PrometheusRecorder {
    let latency = [WRITE_ACK_SECONDS, HTTP_SECONDS];
    latency
        .iter()
        .try_fold(PrometheusBuilder::new(), |b, name| {
            b.set_buckets_for_metric(Matcher::Full((*name).into()), &LATENCY_BUCKETS)
        })
        .and_then(|b| b.set_buckets_for_metric(Matcher::Full(PHASE_SECONDS.into()), &PHASE_BUCKETS))
        .expect("the bucket lists are not empty")
        .build_recorder()
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram};
    describe_counter!(
        EPISODES_STORED,
        "Episodes newly stored, by route (http, ws)."
    );
    describe_counter!(
        TRANSITIONS_STORED,
        "Transitions newly committed, by route (http: stored episodes, ws: committed steps)."
    );
    describe_histogram!(
        WRITE_ACK_SECONDS,
        "Seconds from the writer taking a command off its queue to answering it after the commit."
    );
    describe_counter!(WRITE_FAILURES, "Write transactions that did not commit.");
    describe_gauge!(WRITE_QUEUE_DEPTH, "Commands waiting in the writer's queue.");
    describe_gauge!(WRITE_QUEUE_CAPACITY, "The writer queue's capacity.");
    describe_histogram!(
        HTTP_SECONDS,
        "Seconds per HTTP request, by method, route and status."
    );
    describe_gauge!(WS_SESSIONS, "Open WebSocket sessions.");
    describe_histogram!(
        PHASE_SECONDS,
        "Seconds per training phase that recorded an iteration."
    );
    describe_counter!(
        PHASES,
        "Training phases run, by outcome (published, diverged)."
    );
    describe_counter!(TRAINER_ERRORS, "Training steps that failed with an error.");
    describe_gauge!(
        RUN_HELD,
        "1 while this instance holds the run's trainer lease, else 0."
    );
    describe_gauge!(INSTANCE_INFO, "This instance's id and version.");
    describe_gauge!(
        READY,
        "1 when this instance is ready (GET /readyz), else 0."
    );
}

impl Telemetry {
    /// A fresh recorder for the instance `instance_id`, its readiness starting as "migrating".
    pub fn new(instance_id: &str) -> Self {
        let recorder = recorder();
        let handle = recorder.handle();
        let version = env!("CARGO_PKG_VERSION");
        let series = metrics::with_local_recorder(&recorder, || {
            describe();
            let by_route = |name: &'static str| {
                [Route::Http, Route::WebSocket]
                    .map(|r| metrics::counter!(name, "route" => r.label()))
            };
            metrics::gauge!(INSTANCE_INFO, "instance_id" => instance_id.to_string(), "version" => version)
                .set(1.0);
            Series {
                episodes: by_route(EPISODES_STORED),
                transitions: by_route(TRANSITIONS_STORED),
                write_ack: metrics::histogram!(WRITE_ACK_SECONDS),
                write_failures: metrics::counter!(WRITE_FAILURES),
                queue_depth: metrics::gauge!(WRITE_QUEUE_DEPTH),
                queue_capacity: metrics::gauge!(WRITE_QUEUE_CAPACITY),
                ws_sessions: metrics::gauge!(WS_SESSIONS),
                phase_seconds: metrics::histogram!(PHASE_SECONDS),
                phases: ["published", "diverged"]
                    .map(|o| metrics::counter!(PHASES, "outcome" => o)),
                trainer_errors: metrics::counter!(TRAINER_ERRORS),
                ready: metrics::gauge!(READY),
            }
        });
        Self {
            inner: Arc::new(Inner {
                recorder,
                handle,
                readiness: Readiness::new(),
                series,
            }),
        }
    }

    /// Whether this instance can commit, and what feeds that answer.
    pub fn readiness(&self) -> &Readiness {
        &self.inner.readiness
    }

    /// Counts episodes newly stored through `route`, with their `transitions`.
    pub fn stored(&self, route: Route, episodes: u64, transitions: u64) {
        let i = route as usize;
        self.inner.series.episodes[i].increment(episodes);
        self.inner.series.transitions[i].increment(transitions);
    }

    /// Counts one streamed step newly committed.
    pub fn step_stored(&self) {
        self.inner.series.transitions[Route::WebSocket as usize].increment(1);
    }

    /// A group of `commands` the writer took off its queue `elapsed` ago has been answered:
    /// committed (`Ok`) or refused by a failed transaction (`Err`, its reason). Feeds the
    /// readiness too.
    pub fn write_group(&self, commands: usize, elapsed: Duration, outcome: Result<(), String>) {
        match outcome {
            Ok(()) => {
                self.inner
                    .series
                    .write_ack
                    .record_many(elapsed.as_secs_f64(), commands);
                self.inner.readiness.committed();
            }
            Err(reason) => {
                self.inner.series.write_failures.increment(1);
                self.inner.readiness.commit_failed(reason);
            }
        }
    }

    /// An open WebSocket session, counted until the returned guard drops.
    pub fn ws_session(&self) -> SessionGuard {
        self.inner.series.ws_sessions.increment(1.0);
        SessionGuard(self.inner.series.ws_sessions.clone())
    }

    /// Records a training phase that took `elapsed` and ended with `outcome`.
    pub fn phase(&self, elapsed: Duration, outcome: PhaseEnd) {
        self.inner
            .series
            .phase_seconds
            .record(elapsed.as_secs_f64());
        self.inner.series.phases[outcome as usize].increment(1);
    }

    /// Counts a training step that failed with an error.
    pub fn trainer_error(&self) {
        self.inner.series.trainer_errors.increment(1);
    }

    /// Says whether this instance holds (trains) the run `run_id`: 1 from `true`, 0 from `false`.
    pub fn run_held(&self, run_id: &RunId, held: bool) {
        metrics::with_local_recorder(
            &self.inner.recorder,
            || metrics::gauge!(RUN_HELD, "run" => run_id.to_string()),
        )
        .set(if held { 1.0 } else { 0.0 });
    }

    /// Records one HTTP request.
    pub fn http_request(&self, method: &str, route: &str, status: u16, elapsed: Duration) {
        metrics::with_local_recorder(&self.inner.recorder, || {
            metrics::histogram!(HTTP_SECONDS,
                "method" => method.to_string(), "route" => route.to_string(), "status" => status.to_string())
        })
        .record(elapsed.as_secs_f64());
    }

    /// The Prometheus text exposition, with the gauges read at the scrape: the writer queue's
    /// `depth` of `capacity`, and whether the instance is `ready`.
    pub fn render(&self, depth: usize, capacity: usize, ready: bool) -> String {
        self.inner.series.queue_depth.set(depth as f64);
        self.inner.series.queue_capacity.set(capacity as f64);
        self.inner.series.ready.set(if ready { 1.0 } else { 0.0 });
        self.inner.handle.render()
    }

    /// Folds histogram samples into their buckets every few seconds, so memory stays bounded
    /// when nobody scrapes; ends with `cancel`.
    pub async fn upkeep(self, cancel: CancellationToken) {
        let mut tick = tokio::time::interval(UPKEEP_PERIOD);
        loop {
            tokio::select! {
                _ = cancel.cancelled() => return,
                _ = tick.tick() => self.inner.handle.run_upkeep(),
            }
        }
    }
}

/// Counts an open WebSocket session until dropped.
pub struct SessionGuard(Gauge);

impl Drop for SessionGuard {
    fn drop(&mut self) {
        self.0.decrement(1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sample of `series` in `text`, if printed.
    fn sample(text: &str, series: &str) -> Option<f64> {
        text.lines()
            .filter_map(|l| l.rsplit_once(' '))
            .find(|(s, _)| *s == series)
            .and_then(|(_, v)| v.parse().ok())
    }

    #[test]
    fn each_instance_counts_only_its_own_traffic() {
        let (a, b) = (Telemetry::new("a"), Telemetry::new("b"));
        a.stored(Route::Http, 2, 40);
        a.stored(Route::WebSocket, 1, 0);
        let (a, b) = (a.render(3, 8, true), b.render(0, 8, false));
        let http = "qbatch_episodes_stored_total{route=\"http\"}";
        assert_eq!(sample(&a, http), Some(2.0));
        assert_eq!(
            sample(&a, "qbatch_transitions_stored_total{route=\"http\"}"),
            Some(40.0)
        );
        assert_eq!(
            sample(&a, "qbatch_episodes_stored_total{route=\"ws\"}"),
            Some(1.0)
        );
        assert_eq!(sample(&b, http), Some(0.0));
        assert_eq!(sample(&a, "qbatch_write_queue_depth"), Some(3.0));
        assert_eq!(sample(&a, "qbatch_ready"), Some(1.0));
        assert_eq!(sample(&b, "qbatch_ready"), Some(0.0));
        assert!(
            a.contains("# HELP qbatch_ws_sessions Open WebSocket sessions."),
            "{a}"
        );
        assert!(a.contains("qbatch_instance_info{instance_id=\"a\""), "{a}");
    }

    #[test]
    fn a_run_is_held_until_released_and_histograms_have_buckets() {
        let t = Telemetry::new("i");
        let held = "qbatch_trainer_run_held{run=\"r1\"}";
        t.run_held(&"r1".into(), true);
        assert_eq!(sample(&t.render(0, 1, true), held), Some(1.0));
        t.run_held(&"r1".into(), false);
        t.phase(Duration::from_millis(700), PhaseEnd::Diverged);
        let text = t.render(0, 1, true);
        assert_eq!(sample(&text, held), Some(0.0));
        let bucket = "qbatch_trainer_phase_duration_seconds_bucket";
        assert_eq!(sample(&text, &format!("{bucket}{{le=\"0.5\"}}")), Some(0.0));
        assert_eq!(sample(&text, &format!("{bucket}{{le=\"1\"}}")), Some(1.0));
        assert_eq!(
            sample(&text, "qbatch_trainer_phases_total{outcome=\"diverged\"}"),
            Some(1.0)
        );
    }
}
