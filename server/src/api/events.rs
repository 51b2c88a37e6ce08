//! `/api/events`: Server-Sent Events for the dashboard (`run`, `metric`, `policy`).

use std::convert::Infallible;
use std::time::Duration;

use axum::Router;
use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::routing::get;
use futures::{Stream, StreamExt};
use tokio::sync::broadcast::error::RecvError;

use crate::error::ApiError;
use crate::state::AppState;

/// The routes of this module.
pub fn router() -> Router<AppState> {
    Router::new().route("/events", get(events))
}

/// The event stream; ends when the server shuts down. A client that falls behind by more than
/// the buffer skips the missed events (run summaries are resent on the next change).
#[utoipa::path(get, path = "/api/events", tag = "events",
    responses((status = 200, description = "text/event-stream of `run`, `metric` and `policy` events")))]
pub async fn events(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    state.reader(&headers).await?;
    let rx = state.hub.subscribe();
    let stream = futures::stream::unfold(rx, |mut rx| async move {
        loop {
            match rx.recv().await {
                Ok(ev) => {
                    let event = Event::default().event(ev.name()).data(ev.data());
                    return Some((Ok(event), rx));
                }
                Err(RecvError::Lagged(n)) => {
                    tracing::debug!(skipped = n, "an event subscriber fell behind");
                }
                Err(RecvError::Closed) => return None,
            }
        }
    })
    .take_until(state.cancel.clone().cancelled_owned());
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}
