//! Bearer tokens: the admin token (creates runs) and one agent token per run (uploads).
//!
//! Tokens are random 256-bit strings, handed out once. Only their SHA-256 digests are kept
//! (in memory for the admin token, in the `runs` table for agent tokens), digests are compared
//! in constant time (`subtle`), and tokens are never logged nor accepted in a URL: only the
//! `Authorization: Bearer` header counts. Requests are rate-limited per token, not per address
//! (a whole team may share one venue NAT).

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::http::{HeaderMap, header};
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

/// A token-bucket limiter keyed by token digest.
pub struct RateLimiter {
    rate: f64,
    burst: f64,
    // std Mutex: the critical section is a few arithmetic operations, never an await.
    buckets: Mutex<HashMap<[u8; 32], Bucket>>,
}

struct Bucket {
    tokens: f64,
    at: Instant,
}

/// Buckets kept before idle ones are dropped.
const MAX_BUCKETS: usize = 10_000;

impl RateLimiter {
    /// `rate` requests per second, bursts of `burst`.
    pub fn new(rate: f64, burst: f64) -> Self {
        Self {
            rate: rate.max(f64::MIN_POSITIVE),
            burst: burst.max(1.0),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes one request from the token's bucket; `429` with the wait when empty.
    pub fn check(&self, key: &[u8; 32]) -> Result<(), ApiError> {
        let now = Instant::now();
        let mut buckets = self.buckets.lock().unwrap_or_else(|p| p.into_inner());
        if buckets.len() >= MAX_BUCKETS && !buckets.contains_key(key) {
            let full = Duration::from_secs_f64(self.burst / self.rate);
            buckets.retain(|_, b| now.duration_since(b.at) < full);
        }
        let b = buckets.entry(*key).or_insert(Bucket {
            tokens: self.burst,
            at: now,
        });
        b.tokens = (b.tokens + now.duration_since(b.at).as_secs_f64() * self.rate).min(self.burst);
        b.at = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else {
            let wait = (1.0 - b.tokens) / self.rate;
            Err(ApiError::RateLimited(Duration::from_secs_f64(
                wait.max(1.0),
            )))
        }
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
