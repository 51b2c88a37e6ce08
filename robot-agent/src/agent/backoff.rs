//! Retry delays: exponential backoff with full jitter, reset after a success.

use std::time::Duration;

use rand::Rng;

/// Exponential backoff with full jitter: the n-th retry waits a uniform time in
/// `[0, min(max, base · 2^n)]`, so many agents reconnecting after a server restart spread out.
#[derive(Clone, Debug)]
pub struct Backoff {
    base: Duration,
    max: Duration,
    attempt: u32,
}

impl Backoff {
    /// Backoff from `base` doubling up to `max`.
    pub fn new(base: Duration, max: Duration) -> Self {
        Self {
            base,
            max,
            attempt: 0,
        }
    }

    /// The delay before the next retry (and counts the attempt).
    pub fn next_delay(&mut self, rng: &mut impl Rng) -> Duration {
        let cap = self
            .base
            .saturating_mul(1u32 << self.attempt.min(16))
            .min(self.max);
        self.attempt = self.attempt.saturating_add(1);
        cap.mul_f64(rng.random::<f64>())
    }

    /// The delay cap of the next retry, without jitter.
    pub fn current_cap(&self) -> Duration {
        self.base
            .saturating_mul(1u32 << self.attempt.min(16))
            .min(self.max)
    }

    /// Starts over after a success.
    pub fn reset(&mut self) {
        self.attempt = 0;
    }
}

impl Default for Backoff {
    fn default() -> Self {
        Self::new(Duration::from_millis(100), Duration::from_secs(5))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn delays_stay_under_a_doubling_cap_and_reset_after_success() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_secs(1));
        for cap_ms in [100, 200, 400, 800, 1000, 1000] {
            assert_eq!(b.current_cap(), Duration::from_millis(cap_ms));
            assert!(b.next_delay(&mut rng) <= Duration::from_millis(cap_ms));
        }
        b.reset();
        assert_eq!(b.current_cap(), Duration::from_millis(100));
    }

    #[test]
    fn jitter_spreads_the_delays() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let delays: Vec<Duration> = (0..20)
            .map(|_| {
                Backoff::new(Duration::from_secs(1), Duration::from_secs(1)).next_delay(&mut rng)
            })
            .collect();
        let distinct: std::collections::HashSet<_> = delays.iter().collect();
        assert!(distinct.len() > 15, "{delays:?}");
    }
}
