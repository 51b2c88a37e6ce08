//! Bearer tokens: the admin token (creates runs) and one agent token per run (uploads).
//!
//! Tokens are random 256-bit strings, handed out once. Only their SHA-256 digests are kept
//! (in memory for the admin token, in the `runs` table for agent tokens), digests are compared
//! in constant time (`subtle`), and tokens are never logged nor accepted in a URL: only the
//! `Authorization: Bearer` header counts. Requests are rate-limited per token, not per address
//! (a whole team may share one venue NAT).

use std::num::NonZeroU32;
use std::time::Duration;

use axum::http::{HeaderMap, header};
use governor::clock::{Clock, DefaultClock};
use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter as GovernorLimiter};
use rand::RngCore;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::error::ApiError;

/// Most characters in a token.
const MAX_TOKEN_LEN: usize = 256;

/// SHA-256 of a token.
pub fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

/// Constant-time comparison of two digests.
pub fn same_digest(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && bool::from(a.ct_eq(b))
}

/// A new random token with a readable prefix (`qbatch_agent_`, `qbatch_admin_`).
pub fn generate(prefix: &str) -> String {
    let mut bytes = [0u8; 32];
    rand::rng().fill_bytes(&mut bytes);
    format!("{prefix}{}", hex::encode(bytes))
}

/// The bearer token of a request: `401` when missing or malformed.
pub fn bearer(headers: &HeaderMap) -> Result<&str, ApiError> {
    let value = headers
        .get(header::AUTHORIZATION)
        .ok_or_else(|| ApiError::Unauthorized("missing Authorization: Bearer token".into()))?;
    let text = value
        .to_str()
        .map_err(|_| ApiError::Unauthorized("malformed Authorization header".into()))?;
    let token = text
        .strip_prefix("Bearer ")
        .ok_or_else(|| ApiError::Unauthorized("expected Authorization: Bearer <token>".into()))?
        .trim();
    let well_formed = !token.is_empty()
        && token.len() <= MAX_TOKEN_LEN
        && token
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'));
    if !well_formed {
        return Err(ApiError::Unauthorized("malformed bearer token".into()));
    }
    Ok(token)
}

/// A rate limiter keyed by token digest (`governor`'s generic cell rate algorithm, which is a
/// token bucket without a timer): `rate` requests per second with bursts of `burst`.
pub struct RateLimiter {
    limiter: DefaultKeyedRateLimiter<[u8; 32]>,
}

/// Keys kept before the idle ones (whose bucket is full again) are dropped.
const MAX_KEYS: usize = 10_000;

impl RateLimiter {
    /// `rate` requests per second, bursts of `burst`.
    pub fn new(rate: f64, burst: f64) -> Self {
        let period = Duration::from_secs_f64(1.0 / rate.max(1e-9)).max(Duration::from_nanos(1));
        let burst = NonZeroU32::new(burst.max(1.0).min(f64::from(u32::MAX)) as u32)
            .unwrap_or(NonZeroU32::MIN);
        let quota = Quota::with_period(period)
            .unwrap_or_else(|| Quota::per_second(NonZeroU32::MAX))
            .allow_burst(burst);
        Self {
            limiter: GovernorLimiter::keyed(quota),
        }
    }

    /// Takes one request from the token's allowance; `429` with the wait (at least 1 s) when
    /// it is used up.
    pub fn check(&self, key: &[u8; 32]) -> Result<(), ApiError> {
        if self.limiter.len() >= MAX_KEYS {
            self.limiter.retain_recent();
        }
        self.limiter.check_key(key).map_err(|not_until| {
            let wait = not_until.wait_time_from(DefaultClock::default().now());
            ApiError::RateLimited(wait.max(Duration::from_secs(1)))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn headers(v: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, HeaderValue::from_str(v).unwrap());
        h
    }

    #[test]
    fn only_a_well_formed_bearer_header_yields_a_token() {
        assert_eq!(bearer(&headers("Bearer abc_123")).unwrap(), "abc_123");
        assert!(bearer(&HeaderMap::new()).is_err());
        assert!(bearer(&headers("Basic abc")).is_err());
        assert!(bearer(&headers("Bearer a b")).is_err());
        assert!(bearer(&headers("Bearer ")).is_err());
    }

    #[test]
    fn digests_compare_equal_only_for_the_same_token() {
        let t = generate("qbatch_agent_");
        assert!(same_digest(&digest(&t), &digest(&t)));
        assert!(!same_digest(&digest(&t), &digest("other")));
        assert!(!same_digest(&digest(&t), &digest(&t)[..31]));
    }

    #[test]
    fn a_bucket_refuses_past_its_burst_and_refills() {
        let limiter = RateLimiter::new(1000.0, 3.0);
        let key = digest("t");
        for _ in 0..3 {
            limiter.check(&key).unwrap();
        }
        assert!(matches!(limiter.check(&key), Err(ApiError::RateLimited(_))));
        limiter.check(&digest("other")).unwrap();
        std::thread::sleep(Duration::from_millis(5));
        limiter.check(&key).unwrap();
    }
}
