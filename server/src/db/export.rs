//! A run's stored episodes as NDJSON, one [`EpisodeDetail`] per line in storage order, read a
//! page at a time ([`super::episodes::page_after`]), so an export holds one page in memory
//! whatever the size of the run. `after` resumes it: only episodes with a higher index.

use axum::body::Bytes;
use futures::Stream;
use sqlx::AnyPool;

use super::episodes::page_after;
use qbatch_core::wire::{EpisodeDetail, RunId};

/// Episodes read per query.
pub const PAGE: u32 = 64;

/// The run's episodes with an index above `after` (all, without it), as NDJSON chunks of one
/// page each.
pub fn ndjson(
    readers: AnyPool,
    run_id: RunId,
    after: Option<u64>,
) -> impl Stream<Item = anyhow::Result<Bytes>> + Send + 'static {
    futures::stream::try_unfold(Some(after), move |cursor| {
        let (readers, run_id) = (readers.clone(), run_id.clone());
        async move {
            let Some(after) = cursor else {
                return Ok(None);
            };
            let page = page_after(&readers, &run_id, after, PAGE).await?;
            let Some(last) = page.last().map(|e| e.index) else {
                return Ok(None);
            };
            let next = (page.len() == PAGE as usize).then_some(Some(last));
            Ok(Some((lines(&page)?, next)))
        }
    })
}

/// The page as NDJSON: each episode's JSON and a newline.
fn lines(page: &[EpisodeDetail]) -> anyhow::Result<Bytes> {
    let mut out = Vec::new();
    for episode in page {
        serde_json::to_writer(&mut out, episode)?;
        out.push(b'\n');
    }
    Ok(Bytes::from(out))
}

/// Writes the export to `out` (`qbatch-server export`); the episodes and transitions written.
pub async fn write_to(
    readers: AnyPool,
    run_id: RunId,
    after: Option<u64>,
    out: &mut impl std::io::Write,
) -> anyhow::Result<(u64, u64)> {
    let mut cursor = after;
    let (mut episodes, mut transitions) = (0, 0);
    loop {
        let page = page_after(&readers, &run_id, cursor, PAGE).await?;
        out.write_all(&lines(&page)?)?;
        episodes += page.len() as u64;
        transitions += page.iter().map(|e| e.actions.len() as u64).sum::<u64>();
        match page.last() {
            Some(last) if page.len() == PAGE as usize => cursor = Some(last.index),
            _ => break,
        }
    }
    out.flush()?;
    Ok((episodes, transitions))
}
