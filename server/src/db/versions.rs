//! Per-version measurements over every stored episode of a version, wherever it arrived.

use sqlx::{Row, SqliteExecutor};

use qbatch_core::wire::{Purpose, VersionPurposeStats, VersionStats};

/// Sums of one (version, purpose) group.
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    episodes: u64,
    cost: f64,
    cost_squared: f64,
    reported: u64,
    succeeded: u64,
}

impl Sums {
    fn stats(&self) -> VersionPurposeStats {
        let n = self.episodes as f64;
        let mean = (self.episodes > 0).then(|| self.cost / n);
        let sd = mean.filter(|_| self.episodes >= 2).map(|m| {
            // Sample variance from the sums; clamped at 0 against rounding.
            ((self.cost_squared - n * m * m) / (n - 1.0))
                .max(0.0)
                .sqrt()
        });
        VersionPurposeStats {
            episodes: self.episodes,
            mean_cost_per_cycle: mean,
            cost_sd: sd,
            success_rate: (self.reported > 0).then(|| self.succeeded as f64 / self.reported as f64),
            reported: self.reported,
        }
    }
}

/// Every version of the run with episodes or a published policy, oldest first (episodes run
/// without a version first), each measured per purpose over all its episodes.
pub async fn list(e: impl SqliteExecutor<'_>, run_id: &str) -> anyhow::Result<Vec<VersionStats>> {
    let rows = sqlx::query(
        "SELECT v.version, p.iteration, e.purpose,
                COUNT(e.id) AS n,
                COALESCE(SUM(e.cost_sum / e.steps), 0.0) AS cost,
                COALESCE(SUM((e.cost_sum / e.steps) * (e.cost_sum / e.steps)), 0.0) AS cost2,
                COUNT(e.success) AS reported, COALESCE(SUM(e.success), 0) AS succeeded
         FROM (SELECT DISTINCT policy_version AS version FROM episodes WHERE run_id = ?1
               UNION SELECT version FROM policies WHERE run_id = ?1) v
         LEFT JOIN policies p ON p.run_id = ?1 AND p.version = v.version
         LEFT JOIN episodes e ON e.run_id = ?1 AND e.policy_version IS v.version
         GROUP BY v.version, e.purpose
         ORDER BY v.version NULLS FIRST",
    )
    .bind(run_id)
    .fetch_all(e)
    .await?;
    let mut out: Vec<(Option<u64>, Option<u64>, [Sums; 3])> = Vec::new();
    for r in &rows {
        let version = r.try_get::<Option<i64>, _>("version")?.map(|v| v as u64);
        let iteration = r.try_get::<Option<i64>, _>("iteration")?.map(|v| v as u64);
        if out.last().is_none_or(|last| last.0 != version) {
            out.push((version, iteration, [Sums::default(); 3]));
        }
        let Some(purpose) = r.try_get::<Option<String>, _>("purpose")? else {
            continue; // a published version without episodes
        };
        let slot = match Purpose::parse(&purpose) {
            Some(Purpose::Explore) => 0,
            Some(Purpose::Evaluate) => 1,
            Some(Purpose::Baseline) => 2,
            None => anyhow::bail!("unknown stored purpose {purpose:?}"),
        };
        if let Some(last) = out.last_mut() {
            last.2[slot] = Sums {
                episodes: r.try_get::<i64, _>("n")? as u64,
                cost: r.try_get("cost")?,
                cost_squared: r.try_get("cost2")?,
                reported: r.try_get::<i64, _>("reported")? as u64,
                succeeded: r.try_get::<i64, _>("succeeded")? as u64,
            };
        }
    }
    Ok(out
        .into_iter()
        .map(
            |(version, iteration, [explore, evaluate, baseline])| VersionStats {
                version,
                iteration,
                explore: explore.stats(),
                evaluate: evaluate.stats(),
                baseline: baseline.stats(),
            },
        )
        .collect())
}
