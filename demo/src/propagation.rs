//! How long a published policy takes to reach every agent: from the server's publication time
//! to the moment the last agent received (verified) it and to the moment the last agent started
//! an episode with it.

use robot_agent::agent::stats::PolicySwap;

/// Milliseconds since the Unix epoch of a UTC time written as `YYYY-MM-DDTHH:MM:SS[.fff]Z`.
pub fn parse_utc_ms(s: &str) -> Option<u64> {
    let s = s.strip_suffix('Z')?;
    let (date, time) = s.split_once('T')?;
    let mut d = date.split('-').map(|p| p.parse::<i64>().ok());
    let (y, m, day) = (d.next()??, d.next()??, d.next()??);
    let mut t = time.split(':');
    let (h, min) = (
        t.next()?.parse::<i64>().ok()?,
        t.next()?.parse::<i64>().ok()?,
    );
    let sec: f64 = t.next()?.parse().ok()?;
    if !(1..=12).contains(&m) || !(1..=31).contains(&day) || !(0.0..61.0).contains(&sec) {
        return None;
    }
    // Days from the civil date (H. Hinnant's algorithm).
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    let ms = ((days * 86_400 + h * 3600 + min * 60) as f64 + sec) * 1000.0;
    (ms >= 0.0).then_some(ms.round() as u64)
}

/// Per policy version used by every agent: (version, ms until the last agent received it,
/// ms until the last agent used it).
pub fn latencies(published: &[(u64, u64)], agents: &[Vec<PolicySwap>]) -> Vec<(u64, u64, u64)> {
    published
        .iter()
        .filter_map(|&(version, at)| {
            let swaps: Vec<&PolicySwap> = agents
                .iter()
                .map(|a| a.iter().find(|s| s.version == version))
                .collect::<Option<_>>()?;
            let received = swaps.iter().map(|s| s.received_unix_ms).max()?;
            let used = swaps.iter().map(|s| s.used_unix_ms).max()?;
            Some((
                version,
                received.saturating_sub(at),
                used.saturating_sub(at),
            ))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sqlite_timestamps_parse_to_unix_milliseconds() {
        assert_eq!(parse_utc_ms("1970-01-01T00:00:00.000Z"), Some(0));
        assert_eq!(
            parse_utc_ms("2000-03-01T00:00:01.5Z"),
            Some(951_868_801_500)
        );
        assert_eq!(
            parse_utc_ms("2026-12-13T06:40:26.123Z"),
            Some(1_797_144_026_123)
        );
        assert_eq!(parse_utc_ms("2026-13-01T00:00:00Z"), None);
        assert_eq!(parse_utc_ms("yesterday"), None);
    }

    #[test]
    fn a_version_counts_only_once_every_agent_used_it() {
        let swap = |version, received_unix_ms, used_unix_ms| PolicySwap {
            version,
            received_unix_ms,
            used_unix_ms,
        };
        let agents = vec![
            vec![swap(1, 110, 150), swap(2, 210, 260)],
            vec![swap(1, 120, 130)],
        ];
        assert_eq!(latencies(&[(1, 100), (2, 200)], &agents), vec![(1, 20, 50)]);
    }
}
