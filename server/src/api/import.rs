//! `POST /api/runs/{id}/import`: episodes as an export writes them, one per line (admin).
//!
//! The body is read as a stream of lines, each at most `max_body_bytes` long, and stored a
//! batch at a time through the writer's upload path: each line is validated as an upload is,
//! each batch is one all-or-none store, so a big import is neither one transaction nor one per
//! line, and an import stopped at any point has stored a prefix of its lines. Episodes are
//! idempotent by id, so the same body sent again stores only what is missing.

use axum::body::{Body, BodyDataStream};
use axum::extract::State;
use axum::http::{HeaderMap, header};
use axum::routing::post;
use axum::{Json, Router};
use futures::StreamExt;
use qbatch_core::TaskSpec;

use crate::domain::NewEpisode;
use crate::error::{ApiError, ApiPath, ErrorBody, ErrorCode, parse_json};
use crate::state::AppState;
use crate::telemetry::Route;
use crate::validation::{self, Draft};
use crate::writer::WriteError;
use qbatch_core::wire::{EpisodeStatus, EpisodeUpload, ImportResult, Purpose, RunId, StoredAs};

use super::episodes::NDJSON;

/// Most episodes stored by one writer command.
pub const EPISODES_PER_BATCH: usize = 64;

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new().route("/runs/{id}/import", post(import))
}

/// Stores the episodes of an NDJSON body (each line an episode as the export writes it; its
/// `index` is ignored). Answered after the last commit; a bad line is refused naming it, with
/// every line before it stored.
#[utoipa::path(post, path = "/api/runs/{id}/import", tag = "episodes",
    params(("id" = String, Path, description = "run id")),
    request_body(content = EpisodeUpload, content_type = "application/x-ndjson",
        description = "one episode per line, as the export writes it"),
    security(("admin" = [])),
    responses((status = 200, body = ImportResult), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody),
        (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 503, body = ErrorBody),
        (status = 507, body = ErrorBody)))]
pub async fn import(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiPath(id): ApiPath<RunId>,
    body: Body,
) -> Result<Json<ImportResult>, ApiError> {
    state.admin(&headers).await?;
    if !is_ndjson(&headers) {
        return Err(ApiError::UnsupportedMediaType(format!(
            "an import is {NDJSON}: one episode per line"
        )));
    }
    let spec = state.spec(&id).await?;
    let max_line = state.settings.limits.max_body_bytes;
    let mut lines = Lines::new(body.into_data_stream(), max_line);
    let mut batch = Batch::default();
    let mut totals = ImportResult::default();
    loop {
        let (number, line) = match lines.next().await {
            Ok(Some(line)) => line,
            Ok(None) => break,
            // A line over the limit, or a body that broke: what came before it is stored.
            Err(e) => {
                store(&state, &id, &mut batch, &mut totals).await?;
                return Err(e);
            }
        };
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        match episode_on_line(&spec, number, &line) {
            Ok(episode) => {
                batch.push(number, episode, line.len());
                if batch.is_full(max_line) {
                    store(&state, &id, &mut batch, &mut totals).await?;
                }
            }
            Err(e) => {
                store(&state, &id, &mut batch, &mut totals).await?;
                return Err(e);
            }
        }
    }
    store(&state, &id, &mut batch, &mut totals).await?;
    Ok(Json(totals))
}

/// Whether the request says its body is NDJSON.
fn is_ndjson(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|essence| essence.trim().eq_ignore_ascii_case(NDJSON))
}

/// Line `number` parsed and validated as an upload is, named `line N` in its errors.
fn episode_on_line(spec: &TaskSpec, number: u64, line: &[u8]) -> Result<NewEpisode, ApiError> {
    let name = format!("line {number}");
    let upload: EpisodeUpload = parse_json(line).map_err(|e| e.on_line(&name))?;
    validation::validate(spec, imported(upload), &name)
        .map_err(|e| ApiError::field(ErrorCode::InvalidEpisode, e))
}

/// An episode as the destination run stores it. Its `policy_version` named a policy of the run
/// it was recorded in, which this run does not have, so it is dropped; an `evaluate` episode
/// measured that policy, so here it is learned from as exploration. The result depends on the
/// line alone, so a retried import computes the same content for every episode.
fn imported(upload: EpisodeUpload) -> Draft {
    let purpose = match upload.purpose {
        Purpose::Evaluate => Purpose::Explore,
        other => other,
    };
    Draft {
        policy_version: None,
        purpose,
        ..Draft::from(upload)
    }
}

/// Validated episodes waiting to be stored, with their lines.
#[derive(Default)]
struct Batch {
    episodes: Vec<NewEpisode>,
    lines: Vec<u64>,
    bytes: usize,
}

impl Batch {
    fn push(&mut self, line: u64, episode: NewEpisode, bytes: usize) {
        self.episodes.push(episode);
        self.lines.push(line);
        self.bytes += bytes;
    }

    /// Full at [`EPISODES_PER_BATCH`] episodes or `max_bytes` of lines, whichever comes first.
    fn is_full(&self, max_bytes: usize) -> bool {
        self.episodes.len() >= EPISODES_PER_BATCH || self.bytes >= max_bytes
    }
}

/// Stores the batch and adds it to the totals. A batch is all or none: when it is refused, its
/// episodes are stored one at a time up to the refused one, so that every line before it is
/// stored and the refusal names its line.
async fn store(
    state: &AppState,
    run: &RunId,
    batch: &mut Batch,
    totals: &mut ImportResult,
) -> Result<(), ApiError> {
    let Batch {
        episodes, lines, ..
    } = std::mem::take(batch);
    let Some(&first_line) = lines.first() else {
        return Ok(());
    };
    let retry_after = state.settings.limits.retry_after;
    let writer = &state.writer;
    match writer
        .import_episodes(run.clone(), episodes.clone(), first_line)
        .await
    {
        Ok(statuses) => {
            count(state, &statuses, &episodes, totals);
            return Ok(());
        }
        Err(WriteError::Conflict { .. } | WriteError::Invalid { .. }) => {}
        Err(e) => return Err(e.into_api(retry_after)),
    }
    for (episode, line) in episodes.into_iter().zip(lines) {
        let one = vec![episode];
        let statuses = writer
            .import_episodes(run.clone(), one.clone(), line)
            .await
            .map_err(|e| e.into_api(retry_after))?;
        count(state, &statuses, &one, totals);
    }
    // Each stored on its own: what refused the batch changed in between (another request
    // storing the same ids), and every line is stored.
    Ok(())
}

/// Adds stored episodes to the totals and the metrics.
fn count(
    state: &AppState,
    statuses: &[EpisodeStatus],
    episodes: &[NewEpisode],
    totals: &mut ImportResult,
) {
    let (mut stored, mut transitions) = (0, 0);
    for (status, episode) in statuses.iter().zip(episodes) {
        if status.status == StoredAs::Stored {
            stored += 1;
            transitions += episode.episode.len() as u64;
        } else {
            totals.already_stored += 1;
        }
    }
    totals.imported += stored;
    totals.transitions += transitions;
    state.telemetry.stored(Route::Http, stored, transitions);
}

/// The lines of a body as they arrive, numbered from 1, each at most `max` bytes (without its
/// `\n` or `\r\n`); the last needs no `\n`.
struct Lines {
    body: BodyDataStream,
    /// Received bytes; those before `start` are taken.
    buffer: Vec<u8>,
    /// Where the next line starts in `buffer`.
    start: usize,
    /// How much of the next line is known to hold no `\n`.
    scanned: usize,
    /// Lines taken so far.
    number: u64,
    /// Longest line, in bytes.
    max: usize,
    /// Whether the body has no more chunks.
    ended: bool,
}

impl Lines {
    fn new(body: BodyDataStream, max: usize) -> Self {
        Self {
            body,
            buffer: Vec::new(),
            start: 0,
            scanned: 0,
            number: 0,
            max,
            ended: false,
        }
    }

    async fn next(&mut self) -> Result<Option<(u64, Vec<u8>)>, ApiError> {
        loop {
            let unscanned = self.start + self.scanned;
            if let Some(at) = self.buffer[unscanned..].iter().position(|&b| b == b'\n') {
                let end = unscanned + at;
                let line = self.buffer[self.start..end].to_vec();
                self.start = end + 1;
                return self.take(line).map(Some);
            }
            self.scanned = self.buffer.len() - self.start;
            if self.scanned > self.max {
                return Err(self.too_long());
            }
            if self.ended {
                if self.scanned == 0 {
                    return Ok(None);
                }
                let line = self.buffer.split_off(self.start);
                self.start = self.buffer.len();
                return self.take(line).map(Some);
            }
            // The taken lines are dropped before more bytes come, so the buffer holds at most
            // one line and a chunk.
            self.buffer.drain(..self.start);
            self.start = 0;
            match self.body.next().await {
                Some(Ok(chunk)) => self.buffer.extend_from_slice(&chunk),
                Some(Err(e)) => {
                    return Err(ApiError::bad_request(format!(
                        "the body could not be read after line {}: {e}",
                        self.number
                    )));
                }
                None => self.ended = true,
            }
        }
    }

    fn take(&mut self, mut line: Vec<u8>) -> Result<(u64, Vec<u8>), ApiError> {
        self.scanned = 0;
        if line.last() == Some(&b'\r') {
            line.pop();
        }
        if line.len() > self.max {
            return Err(self.too_long());
        }
        self.number += 1;
        Ok((self.number, line))
    }

    fn too_long(&self) -> ApiError {
        ApiError::TooLarge(format!(
            "line {}: longer than {} bytes",
            self.number + 1,
            self.max
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lines of a body that arrives in `chunks`, or the error that stopped them.
    async fn lines_of(chunks: &[&str], max: usize) -> Result<Vec<(u64, String)>, ApiError> {
        let chunks: Vec<Result<String, std::io::Error>> =
            chunks.iter().map(|c| Ok(c.to_string())).collect();
        let body = Body::from_stream(futures::stream::iter(chunks));
        let mut lines = Lines::new(body.into_data_stream(), max);
        let mut got = Vec::new();
        while let Some((n, line)) = lines.next().await? {
            got.push((n, String::from_utf8(line).unwrap()));
        }
        Ok(got)
    }

    #[tokio::test]
    async fn lines_split_across_chunks_come_out_whole_and_numbered() {
        let got = lines_of(&["ab", "c\nde\r\n\nf", "g\nlast"], 8)
            .await
            .unwrap();
        let expected = [(1, "abc"), (2, "de"), (3, ""), (4, "fg"), (5, "last")];
        let expected: Vec<(u64, String)> = expected.iter().map(|&(n, l)| (n, l.into())).collect();
        assert_eq!(got, expected);
        assert!(lines_of(&[], 8).await.unwrap().is_empty());
    }

    #[tokio::test]
    async fn a_line_over_the_limit_is_named_whether_or_not_it_ended() {
        for chunks in [
            &["12345678\n", "123456789\n"][..],
            &["12345678\n1234", "56789"],
        ] {
            let e = lines_of(chunks, 8).await.unwrap_err();
            assert_eq!(e.to_string(), "line 2: longer than 8 bytes", "{chunks:?}");
        }
    }
}
